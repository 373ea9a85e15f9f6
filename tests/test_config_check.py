"""reloc.experiment.config_check: bad values of every kind named by their full key, for reloc.train, reloc.evaluate,
reloc.predict and reloc.export; keys added with '+' that nothing reads; an unwritable output folder."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from hydra.errors import ConfigCompositionException
from omegaconf import OmegaConf

from reloc.experiment.config_check import ConfigError, check_added_keys, check_config
from reloc.common.paths import CONF_DIR

REPO = Path(__file__).resolve().parents[1]


def cfg_of(app: str, *overrides: str):
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return compose(app, overrides=list(overrides))


#: (override, the message part that names the key, the value and what was expected)
BAD = [
    ("crop='48'", r"crop='48' \(a string\): expected a positive integer or \[height, width\] of positive integers"),
    ("crop=abc", r"crop='abc' \(a string\): expected a positive integer or \[height, width\]"),
    ("crop=[96]", r"crop=\[96\]: expected a positive integer or \[height, width\]"),
    ("crop=0", r"crop=0: expected a positive integer"),
    ("crop=500", r"crop=500: larger than the frames' short side data.short_side=112"),
    ("stages.separate.max_steps=0", r"stages.separate.max_steps=0: expected an integer >= 1"),
    ("stages.finetune_all.val_every=0", r"stages.finetune_all.val_every=0: expected an integer >= 1"),
    ("stages.finetune_all.lr_scale=-0.1", r"stages.finetune_all.lr_scale=-0.1: expected a number > 0"),
    ("optimizer.lr=abc", r"optimizer.lr='abc' \(a string\): expected a number > 0"),
    ("optimizer.lr=0", r"optimizer.lr=0: expected a number > 0"),
    ("data.batch_size=-4", r"data.batch_size=-4: expected an integer >= 1"),
    ("data.num_workers=-1", r"data.num_workers=-1: expected an integer >= 0"),
    ("data.short_side='112'", r"data.short_side='112' \(a string\): expected an integer >= 1 or null"),
    ("encoding.method=depth", r"encoding.method='depth' \(a string\): expected one of single, triple, normals, jet, mnd"),
    ("encoding.max_depth=0", r"encoding.max_depth=0: expected a number > 0"),
    ("model.backbone=vgg", r"model.backbone='vgg' \(a string\): expected one of .*efficientnet_lite0.*googlenet"),
    ("model.fusion=middle", r"model.fusion='middle' \(a string\): expected one of final, regression1, regression2"),
    ("model.dropout=1.5", r"model.dropout=1.5: expected a number >= 0 <= 1"),
    ("loss.depth.beta=-3", r"loss.depth.beta=-3: expected a number >= 0"),
    ("resume=maybe", r"resume='maybe' \(a string\): expected one of auto, force, never"),
    ("seed=-1", r"seed=-1: expected an integer >= 0"),
    ("trainer.precision=8", r"trainer.precision=8: expected one of 32-true"),
]


@pytest.mark.parametrize("app", ["train", "evaluate", "predict", "export"])
@pytest.mark.parametrize("override, message", BAD, ids=[b[0] for b in BAD])
def test_bad_value_names_its_key(app, override, message):
    with pytest.raises(ConfigError, match=message):
        check_config(cfg_of(app, override), f"reloc.{app}")


def test_every_problem_at_once_and_good_configs_pass():
    with pytest.raises(ConfigError) as e:
        check_config(cfg_of("train", "crop=abc", "optimizer.lr=abc", "data.batch_size=0"), "reloc.train")
    text = str(e.value)
    assert text.startswith("reloc.train: 3 invalid values:") and text.count("\n  ") == 3
    for overrides in ([], ["experiment=paper"], ["experiment=smoke"], ["model=posenet_rgb"], ["data=tum_blocks"],
                      ["crop=[112,112]", "data.short_side=128"], ["trainer=gpu"]):
        check_config(cfg_of("train", *overrides))
    for app in ("evaluate", "predict", "export"):
        check_config(cfg_of(app))
    with pytest.raises(ConfigError, match=r"min_valid_depth=2.0: expected a number >= 0 <= 1"):  # typed: a float
        check_config(cfg_of("predict", "min_valid_depth=2"))
    with pytest.raises(ConfigError, match=r"backend='tensorrt' \(a string\): expected one of auto, eager"):
        check_config(cfg_of("predict", "backend=tensorrt"))


@pytest.mark.parametrize("app, override, key", [
    ("train", "stages.separate.max_steps=abc", "stages.separate.max_steps"),
    ("train", "stages.separate.max_steps=1.5", "stages.separate.max_steps"),
    ("train", "seed=1.5", "seed"),
    ("train", "evaluate_at_end=maybe", "evaluate_at_end"),
    ("evaluate", "stages.single.max_steps=1.5", "stages.single.max_steps"),
    ("evaluate", "bayesian.samples=abc", "bayesian.samples"),
    ("predict", "max_dt=soon", "max_dt"),
    ("export", "formats=onnx", "formats"),
    ("export", "onnx.opset=1.5", "onnx.opset"),
])  # fmt: skip
def test_app_options_are_typed(app, override, key):
    """conf/train.yaml's own keys and the options of reloc.evaluate/predict/export are dataclasses
    (reloc.common.options): a value of the wrong type stops at composition, naming the key; the apps' defaults come
    from the dataclass."""
    with pytest.raises(ConfigCompositionException) as e:
        cfg_of(app, override)
    assert key in str(e.value) + str(e.value.__cause__)
    cfg = cfg_of(app)
    assert OmegaConf.get_type(cfg).__name__ == ("TrainConfig" if app == "train" else f"{app.capitalize()}Options")
    assert app == "train" or (cfg.ckpt_path is None and (app == "export" or cfg.bayesian.samples == 0))


def test_added_keys_must_be_known():
    with pytest.raises(ConfigError, match=r"unknown key '\+lr=0.1': no config of conf/ defines it"):
        check_added_keys(["+lr=0.1"])
    with pytest.raises(ConfigError, match=r"unknown keys '\+model.fushion=final', '\+\+optimizer.learning_rate=1'"):
        check_added_keys(["+model.fushion=final", "++optimizer.learning_rate=1", "crop=64"])
    # config groups, keys some option of a group defines, and the free-form mappings are fine
    check_added_keys(["+stage=separate", "+model.feat_dim=128", "++objective.metrics={val/depth/median_position_m:1}",
                      "+data.reader_kwargs.max_dt=0.05", "+augment.noise_p=0.2", "+experiment=smoke", "lr=3"])


def run_app(module: str, *args: str, env_extra: dict | None = None) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "HYDRA_FULL_ERROR"}
    env.update({"OMP_NUM_THREADS": "1", **(env_extra or {})})
    return subprocess.run([sys.executable, "-m", module, *args], cwd=REPO, env=env, capture_output=True, text=True,
                          timeout=300)


@pytest.mark.parametrize("module, args, message", [
    ("reloc.train", ["experiment=smoke", "crop='48'"], "crop='48' (a string): expected a positive integer"),
    ("reloc.train", ["experiment=smoke", "+lr=0.1"], "unknown key '+lr=0.1'"),
    ("reloc.evaluate", ["experiment=smoke", "stages.single.max_steps=0"],
     "stages.single.max_steps=0: expected an integer >= 1"),
    ("reloc.predict", ["experiment=smoke", "data.batch_size=-4"], "data.batch_size=-4: expected an integer >= 1"),
    ("reloc.export", ["experiment=smoke", "optimizer.lr=abc"], "optimizer.lr='abc' (a string): expected a number > 0"),
])  # fmt: skip
def test_apps_exit_1_with_the_message_and_no_traceback(tmp_path, module, args, message):
    res = run_app(module, *args, f"paths.output_root={tmp_path / 'out'}")
    assert res.returncode == 1, res.stderr[-2000:]
    text = res.stdout + res.stderr
    assert message in text and "Traceback" not in text
    full = run_app(module, *args, f"paths.output_root={tmp_path / 'out'}", env_extra={"HYDRA_FULL_ERROR": "1"})
    assert full.returncode == 1 and "Traceback" in full.stderr and message in full.stderr


def test_unwritable_output_root_names_the_key(tmp_path):
    """An output root that cannot be created (under a regular file; a read-only folder is writable for root, who
    may run the suite): one line naming paths.output_root, before Hydra makes its run folder, no traceback."""
    blocker = tmp_path / "file"
    blocker.write_text("")
    res = run_app("reloc.train", "experiment=smoke", f"paths.output_root={blocker / 'out'}")
    assert res.returncode == 1
    assert f"paths.output_root={blocker / 'out'}: cannot write there" in res.stderr, res.stderr[-2000:]
    assert "Traceback" not in res.stderr


def test_output_root_check_exits_1(tmp_path):
    """The callback in process: an output root under a regular file cannot be created."""
    from reloc.common.cli import OutputRootCheck

    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(SystemExit) as e:
        OutputRootCheck().on_run_start(cfg_of("train", f"paths.output_root={blocker / 'out'}"))
    assert e.value.code == 1
    OutputRootCheck().on_run_start(cfg_of("train", f"paths.output_root={tmp_path / 'fine'}"))
    OutputRootCheck().on_job_start(config=None, task_function=None)  # Hydra's other hooks do nothing
