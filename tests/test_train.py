"""The training stages end to end on a tiny fake 7-Scenes scene (tiny backbone, few steps)."""

import json
import logging
import shutil
from types import SimpleNamespace

import pytest
import torch
from hydra.errors import ConfigCompositionException
from omegaconf import OmegaConf

from conftest import TINY_BUDGET, compose_train
from fakedata import write_posenet_txt, write_seven_scenes
from reloc.experiment.checkpoints import CheckpointError, load_weights
from reloc.experiment.callbacks import FinalCheckpoint
from reloc.experiment.checkpoints import staged
from reloc.experiment.runner import Runner, train


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("scene")
    return write_seven_scenes(root, sequences={"seq-01": 12, "seq-02": 6, "seq-03": 6}, train=(1,), test=(2, 3),
                              size=(64, 48), conditions={"seq-03": "night"})


def cfg_for(scene, out, *extra):
    return compose_train(["data=sevenscenes", f"data.root={scene}", *extra], out)


@pytest.fixture(scope="module")
def stage_two(scene, module_dir):
    """Stages one and two trained once for the module, in two invocations (``+stage=separate``, then
    ``+stage=finetune_fc``), with the experiment's default budget; what stage one's folder held before stage two
    ran. Tests only read it; one that trains on copies it first (:func:`copy_run`)."""
    out = module_dir / "stage-two"
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("RELOC_CACHE", str(module_dir / "cache"))
        train(cfg_for(scene, out, "+stage=separate"))
        after_stage_one = {p.name for p in (out / "smoke" / "separate").iterdir()}
        train(cfg_for(scene, out, "+stage=finetune_fc"))
    return SimpleNamespace(out=out, exp=out / "smoke", after_stage_one=after_stage_one)


def copy_run(run, out):
    """A copy of the shared run's output folder at ``out`` (its experiment folder ``out / "smoke"``)."""
    shutil.copytree(run.out, out, dirs_exist_ok=True)
    return out / "smoke"


#: a few steps per stage, each stage evaluated on the test split, for tests whose assertions do not depend on the budget
FEW_STEPS = [b for b in TINY_BUDGET if b != "evaluate_at_end=false"]


def model_state(path):
    return torch.load(path, map_location="cpu", weights_only=False)["state_dict"]


def test_stages_chain_across_invocations(scene, stage_two, tmp_path):
    # stage_two: +stage=separate, then +stage=finetune_fc
    assert "final.ckpt" in stage_two.after_stage_one
    assert "last.ckpt" not in stage_two.after_stage_one  # removed: final.ckpt holds the same state, newer
    exp = copy_run(stage_two, tmp_path)
    s1 = model_state(exp / "separate" / "final.ckpt")
    s2 = model_state(exp / "finetune_fc" / "final.ckpt")
    streams = [k for k in s1 if k.startswith(("model.color_stream.", "model.depth_stream."))]
    assert any("running_mean" in k for k in streams)  # batch-norm buffers are among the compared tensors
    for k in streams:
        assert torch.equal(s1[k], s2[k]), f"stage two changed the frozen stream tensor {k}"
    fusion = [k for k in s2 if k.startswith("model.fusion.") and k.endswith("weight")]
    assert fusion and any(not torch.equal(s1[k], s2[k]) for k in fusion), "stage two did not train the fusion layers"

    train(cfg_for(scene, tmp_path, "+stage=finetune_all", "stages.finetune_all.keep_better_start=false"))
    ckpt = torch.load(exp / "finetune_all" / "final.ckpt", map_location="cpu", weights_only=False)
    cfg = cfg_for(scene, tmp_path)
    base_lr, scale = cfg.optimizer.lr, cfg.stages.finetune_all.lr_scale
    assert scale < 1 and ckpt["optimizer_states"][0]["param_groups"][0]["initial_lr"] == pytest.approx(scale * base_lr)
    s3 = ckpt["state_dict"]
    assert any(not torch.equal(s2[k], s3[k]) for k in streams), "stage three must train the streams again"
    metrics = json.loads((exp / "finetune_all" / "metrics.json").read_text())
    assert set(metrics["test"]) == {"color", "depth", "fused", "fused/refined"}  # the fused pose refined on the map
    assert set(metrics["test"]["fused"]) == {"all", "normal", "night"}
    assert metrics["test"]["fused"]["all"]["n"] == 12


def test_stage_three_starts_from_stage_two_weights(scene, stage_two, tmp_path):
    runner = Runner(cfg_for(scene, tmp_path, "+stage=finetune_all"))
    module = runner.build_module("finetune_all")
    load_weights(module, stage_two.exp / "finetune_fc" / "final.ckpt", from_stages=("finetune_fc",))
    s2 = model_state(stage_two.exp / "finetune_fc" / "final.ckpt")
    for k, v in module.state_dict().items():
        if k.startswith("model."):
            assert torch.equal(v, s2[k]), k
    module.trainer = runner.build_trainer("finetune_all", tmp_path / "s3")  # the schedule spans the stage's steps
    opt = module.configure_optimizers()
    opt = opt["optimizer"] if isinstance(opt, dict) else opt
    cfg = runner.cfg
    assert opt.param_groups[0]["initial_lr"] == pytest.approx(cfg.stages.finetune_all.lr_scale * cfg.optimizer.lr)


def test_stage_three_keeps_stage_two_weights_when_it_ends_worse_on_validation(scene, tmp_path, capsys):
    """keep_better_start: stage three's last validation against stage two's (its metrics.json, here rewritten to
    a start no training can beat, then to one any training beats) decides which weights final.ckpt holds. The scene
    has a validation sequence of its own: where the validation frames are the test frames, the guard is off."""
    scene = write_seven_scenes(tmp_path / "with-val", sequences={"seq-01": 12, "seq-02": 6, "seq-03": 6}, train=(1,),
                               test=(2,), val=(3,), size=(64, 48))
    train(cfg_for(scene, tmp_path, "+stage=finetune_fc", *FEW_STEPS))
    exp = tmp_path / "smoke"
    m2_path = exp / "finetune_fc" / "metrics.json"
    m2 = json.loads(m2_path.read_text())
    s2 = model_state(exp / "finetune_fc" / "final.ckpt")
    weights = [k for k in s2 if k.startswith("model.")]
    # (start position, start orientation, stage two kept, the terms stage three ended worse in): one term worse is
    # enough, although the objective (1e6 m + 0.02 x 0 degrees) says stage three is far better
    cases = ((0.0, 0.0, True, ["val/median_position_m", "val/median_orientation_deg"]), (1e6, 1e6, False, []),
             (1e6, 0.0, True, ["val/median_orientation_deg"]))
    for pos, ori, kept, worse in cases:
        m2["val"].update({"val/median_position_m": pos, "val/median_orientation_deg": ori})
        m2_path.write_text(json.dumps(m2))
        capsys.readouterr()
        train(cfg_for(scene, tmp_path, "+stage=finetune_all", *FEW_STEPS))
        m3 = json.loads((exp / "finetune_all" / "metrics.json").read_text())
        s3 = model_state(exp / "finetune_all" / "final.ckpt")
        assert m3["kept_start"]["kept"] is kept and m3["kept_start"]["previous"] == "finetune_fc"
        assert list(m3["kept_start"]["worse_in"]) == worse
        assert m3["kept_start"]["start_objective"] == pytest.approx(pos + 0.02 * ori)  # 1 x metres + 0.02 x degrees
        assert all(torch.equal(s2[k], s3[k]) for k in weights) is kept
        out = capsys.readouterr().out
        if kept:  # stage two's weights, evaluated again by stage three: stage two's test medians exactly
            assert m3["val"] == m2["val"] and m3["test"]["fused"] == m2["test"]["fused"]
            assert "stage 3: ended worse on validation than it started" in out and "keeps the stage 2 weights" in out
        else:
            assert m3["val"] == m3["kept_start"]["trained_val"] and "ended worse" not in out


def test_standardize_orientation_scales_every_quaternion_output_and_stage_two_keeps_it(scene, tmp_path):
    import numpy as np
    from reloc.models import PoseRegressor, set_pose_prior

    cfg = cfg_for(scene, tmp_path, "+stage=finetune_fc", "standardize_orientation=true", *TINY_BUDGET)
    train(cfg)
    poses = np.stack([f.pose for f in Runner(cfg).dm.dataset("train").frames])
    reference = PoseRegressor(1)
    expected = torch.tensor(set_pose_prior(reference, torch.from_numpy(poses), orientation=True)["quaternion_scale"])
    assert not torch.allclose(expected, torch.ones(4))
    s1 = model_state(tmp_path / "smoke" / "separate" / "final.ckpt")
    s2 = model_state(tmp_path / "smoke" / "finetune_fc" / "final.ckpt")
    heads = [k for k in s1 if k.endswith("wpqr_scale") and not k.startswith("model.fusion.")]
    assert len(heads) >= 2  # both streams' heads (and their auxiliary heads)
    for k in heads:  # stage one: every regressor at the training quaternions' spread, buffers stay as set
        torch.testing.assert_close(s1[k].float(), expected.float())
    torch.testing.assert_close(s2["model.fusion.pose.wpqr_scale"].float(), expected.float())  # the fusion head too


def test_missing_previous_stage_is_trained_first(scene, tmp_path, caplog):
    with caplog.at_level(logging.WARNING, logger="reloc.train"):
        train(cfg_for(scene, tmp_path, "+stage=finetune_fc", *TINY_BUDGET))
    assert "training stage separate first" in caplog.text
    assert (tmp_path / "smoke" / "separate" / "final.ckpt").is_file()


def test_explicit_missing_checkpoint_names_the_command(scene, tmp_path):
    with pytest.raises(FileNotFoundError, match=r"\+stage=separate"):
        train(cfg_for(scene, tmp_path, "+stage=finetune_fc", f"stage.init_from={tmp_path}/nope.ckpt"))


def write_stage_checkpoint(cfg, stage: str, path):
    """A checkpoint of an untrained ``stage`` module of ``cfg``, with the metadata reloc.train writes
    (the stage module's ``on_save_checkpoint``): for tests of the metadata checks."""
    module = Runner(cfg).build_module(stage)
    ckpt = {"state_dict": module.state_dict()}
    module.on_save_checkpoint(ckpt)
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(ckpt, path)
    return path


def test_wrong_encoding_checkpoint_is_refused(scene, tmp_path):
    ckpt = write_stage_checkpoint(cfg_for(scene, tmp_path, "+stage=separate", "encoding=mnd"), "separate",
                                  tmp_path / "smoke" / "separate" / "final.ckpt")
    with pytest.raises(CheckpointError, match="encoding 'mnd'"):
        train(cfg_for(scene, tmp_path, "+stage=finetune_fc", "encoding=single", f"stage.init_from={ckpt}"))


def test_foreign_checkpoint_is_refused(scene, tmp_path):
    bad = tmp_path / "foreign.ckpt"
    torch.save({"state_dict": {"w": torch.zeros(1)}}, bad)
    with pytest.raises(CheckpointError, match="not a reloc checkpoint"):
        train(cfg_for(scene, tmp_path, "+stage=finetune_fc", f"stage.init_from={bad}"))


def test_same_seed_same_metrics(scene, tmp_path):
    a = cfg_for(scene, tmp_path / "a", "+stage=single", "model=posenet_rgb", "model.backbone=tiny", *FEW_STEPS)
    b = cfg_for(scene, tmp_path / "b", "+stage=single", "model=posenet_rgb", "model.backbone=tiny", *FEW_STEPS)
    train(a)
    train(b)
    ma = json.loads((tmp_path / "a" / "smoke" / "single" / "metrics.json").read_text())
    mb = json.loads((tmp_path / "b" / "smoke" / "single" / "metrics.json").read_text())
    assert ma["test"] == mb["test"] and ma["val"] == mb["val"]


def test_resume_after_interruption(scene, tmp_path, caplog):
    over = ["+stage=single", "model=posenet_rgb", "model.backbone=tiny", "stages.single.val_every=8"]
    stage = tmp_path / "smoke" / "single"

    def killed(self, trainer, pl_module):  # the job dies after step 8's last.ckpt, before final.ckpt
        raise RuntimeError("killed")

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(FinalCheckpoint, "on_fit_end", killed)
        with pytest.raises(RuntimeError, match="killed"):
            train(cfg_for(scene, tmp_path, *over, "stages.single.max_steps=8"))
    assert (stage / "last.ckpt").is_file() and not (stage / "final.ckpt").exists()
    assert not (stage / "metrics.json").exists()
    with pytest.raises(ValueError, match=r"stage single: .*last.ckpt is an interrupted run of another configuration "
                                         r"\(stages.single.max_steps: trained with 8, now 16\)"):
        train(cfg_for(scene, tmp_path, *over, "stages.single.max_steps=16"))
    with caplog.at_level(logging.INFO, logger="reloc.train"):
        train(cfg_for(scene, tmp_path, *over, "stages.single.max_steps=16", "resume=force"))
    assert "resume=force: continuing" in caplog.text
    result = json.loads((stage / "metrics.json").read_text())
    assert result["steps"] == 16
    assert result["resumed"] == {"step": 8, "changed": ["stages.single.max_steps: trained with 8, now 16"]}


def test_nonfinite_loss_stops_or_skips(scene, tmp_path, monkeypatch):
    from reloc.models import losses

    real = losses.PoseLoss.forward

    def nan_loss(self, out, gt):
        total, parts = real(self, out, gt)
        return total * float("nan"), parts

    monkeypatch.setattr(losses.PoseLoss, "forward", nan_loss)
    over = ["+stage=single", "model=posenet_rgb", "model.backbone=tiny"]
    with pytest.raises(FloatingPointError, match=r"step 0, batch 0 \(first frame: .*frame-0000"):
        train(cfg_for(scene, tmp_path, *over))
    train(cfg_for(scene, tmp_path / "skip", *over, "fail_on_nonfinite=false"))
    result = json.loads((tmp_path / "skip" / "smoke" / "single" / "metrics.json").read_text())
    assert result["skipped_nonfinite_batches"] == 16


def test_unwritable_output_folder(scene, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(PermissionError, match="not writable.*paths.output_root"):
        train(cfg_for(scene, blocker, "+stage=separate"))


def test_unknown_config_key():
    with pytest.raises(ConfigCompositionException, match="model.nonsense"):
        compose_train(["model.nonsense=1"], "/tmp")


def test_depth_model_on_rgb_only_dataset(tmp_path):
    root = write_posenet_txt(tmp_path / "cam", train={"seq1": 4}, test={"seq2": 2}, size=(64, 48))
    with pytest.raises(ValueError, match="needs depth images.*RGB only"):
        train(compose_train(["data=posenet", f"data.root={root}", "+stage=separate"], tmp_path))


def test_stage_and_model_must_agree(scene, tmp_path):
    with pytest.raises(ValueError, match=r"\+stage=single"):
        train(cfg_for(scene, tmp_path, "+stage=separate", "model=posenet_rgb"))


def test_tensorboard_and_offline_wandb_loggers(scene, tmp_path):
    cfg = cfg_for(scene, tmp_path, "+stage=single", "model=posenet_rgb", "model.backbone=tiny", "logger=many",
                  "stages.single.max_steps=8")
    train(cfg)
    exp = tmp_path / "smoke"
    events = list((exp / "tensorboard" / "single").glob("events.out.tfevents.*"))
    assert events, "TensorBoard wrote no event file"
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    tags = set()
    for ev in events:
        acc = EventAccumulator(str(ev))
        acc.Reload()
        tags |= set(acc.Tags()["scalars"])
    assert {"val/median_position_m", "train/loss", "test/pose/all/median_position_m"} <= tags
    runs = list((exp / "wandb").glob("offline-run-*"))
    assert runs, "wandb did not write an offline run"
    assert list(runs[0].glob("*.wandb"))
    # CSV is always written
    assert "val/median_position_m" in (exp / "single" / "metrics.csv").read_text().splitlines()[0]


def test_smoke_renders_a_small_benchmark(tmp_path):
    """experiment=smoke without data.root renders its small benchmark and runs the three stages."""
    pytest.importorskip("moderngl")
    cfg = compose_train(["+stage=all", *FEW_STEPS], tmp_path)
    train(cfg)
    m = json.loads((tmp_path / "smoke" / "finetune_all" / "metrics.json").read_text())
    assert set(m["test"]["fused"]) == {"all", "normal", "night", "fast", "dynamic"}
    assert m["test"]["fused"]["all"]["n"] == 4 * 16


def test_depth_faults_only_in_the_stages_listed(scene, tmp_path):
    runner = Runner(cfg_for(scene, tmp_path))
    assert staged(runner.cfg, "depth_augment", "separate") is None  # stage one trains the depth stream on measured depth
    for stage in ("finetune_fc", "finetune_all"):
        da = staged(runner.cfg, "depth_augment", stage)
        assert da is not None and "stages" not in da and da["hole_p"] > 0
        assert runner.build_module(stage).preprocess.depth_aug is not None
    assert runner.build_module("separate").preprocess.depth_aug is None
    off = Runner(cfg_for(scene, tmp_path, "depth_augment=null"))
    assert staged(off.cfg, "depth_augment", "finetune_fc") is None


def test_occluders_off_by_default_and_only_in_the_stages_listed(scene, tmp_path):
    """occlude (colour and depth at once) is off by default (no stage); listed stages, the PoseNet baseline's
    included, get the settings of the config in their preprocessors; experiment=paper (the paper's crops only)
    has none."""
    default = Runner(cfg_for(scene, tmp_path))
    for stage in ("separate", "finetune_fc", "finetune_all", "single"):
        assert staged(default.cfg, "occlude", stage) is None
    assert default.build_module("finetune_fc").preprocess.occlude is None
    runner = Runner(cfg_for(scene, tmp_path, "occlude.stages=[separate,finetune_fc,finetune_all,single]"))
    want = {k: v for k, v in OmegaConf.to_container(runner.cfg.occlude).items() if k != "stages"}
    for stage in ("separate", "finetune_fc", "finetune_all", "single"):
        assert staged(runner.cfg, "occlude", stage) == want
    occ = runner.build_module("separate").preprocess.occlude
    assert occ == {"p": want["p"], **{k: tuple(want[k]) for k in ("scale", "aspect", "depth")}}
    narrow = Runner(cfg_for(scene, tmp_path, "occlude.stages=[single]"))
    assert narrow.build_module("separate").preprocess.occlude is None and staged(narrow.cfg, "occlude", "single")
    paper = compose_train(["experiment=paper"], tmp_path)
    assert paper.occlude is None and paper.depth_augment is None


def test_same_budget_posenet_baseline(scene, tmp_path, capsys):
    """baseline=posenet_rgb after the dual-stream stages: a PoseNet RGB on the same backbone for the steps of
    stages one and three, in its own folder, printed as the table's last row."""
    cfg = cfg_for(scene, tmp_path, "baseline=posenet_rgb", "stages.separate.max_steps=4", "stages.separate.val_every=4",
                  "stages.finetune_fc.max_steps=2", "stages.finetune_fc.val_every=2",
                  "stages.finetune_all.max_steps=2", "stages.finetune_all.val_every=2")
    train(cfg)
    base = tmp_path / "smoke" / "baseline-posenet_rgb" / "single"
    metrics = json.loads((base / "metrics.json").read_text())
    assert metrics["steps"] == 4 + 2 and set(metrics["test"]) == {"pose", "pose/refined"}
    ckpt = torch.load(base / "final.ckpt", map_location="cpu", weights_only=False)
    assert ckpt["reloc"]["model"]["backbone"] == cfg.model.backbone and ckpt["reloc"]["model"]["input"] == "rgb"
    out = capsys.readouterr().out
    lines = out.splitlines()
    frames = max(i for i, line in enumerate(lines) if line.startswith("frames:"))
    # the last network row, followed by its pose refined against the scene map, above the frame counts
    assert "PoseNet RGB, same budget" in lines[frames - 2] and lines[frames - 1].startswith("  refined")


@pytest.mark.parametrize("val_blocks", [None, "{size:3,period:2,gap:0}"])
def test_stage_three_guard_is_off_where_validation_is_the_test_split(scene, stage_two, tmp_path, caplog, val_blocks):
    """Without a validation split (val_split auto: the test frames), keep_better_start would choose by the test split:
    it stays off, says so, and final.ckpt holds what stage three trained. data.val_blocks cuts validation frames out
    of the training sequence (frames 3-5 and 9-11 of seq-01 here), and the guard is on again."""
    blocks = [] if val_blocks is None else [f"data.val_blocks={val_blocks}"]
    if val_blocks is None:  # stages one and two as +stage=finetune_fc trains them
        copy_run(stage_two, tmp_path)
    else:
        train(cfg_for(scene, tmp_path, "+stage=finetune_fc", *blocks, *FEW_STEPS))
    exp = tmp_path / "smoke"
    m2_path = exp / "finetune_fc" / "metrics.json"
    m2 = json.loads(m2_path.read_text())
    m2["val"].update({"val/median_position_m": 0.0, "val/median_orientation_deg": 0.0})  # no training beats it
    m2_path.write_text(json.dumps(m2))
    with caplog.at_level(logging.WARNING, logger="reloc.train"):
        train(cfg_for(scene, tmp_path, "+stage=finetune_all", *blocks, *(FEW_STEPS if val_blocks else [])))
    m3 = json.loads((exp / "finetune_all" / "metrics.json").read_text())
    s2, s3 = model_state(exp / "finetune_fc" / "final.ckpt"), model_state(exp / "finetune_all" / "final.ckpt")
    if val_blocks is not None:
        assert "the validation frames are the test frames" not in caplog.text
        assert m3["kept_start"]["kept"] is True
        assert all(torch.equal(s2[k], s3[k]) for k in s2 if k.startswith("model."))
        return
    assert "the validation frames are the test frames" in caplog.text
    assert "kept_start" not in m3
    assert not all(torch.equal(s2[k], s3[k]) for k in s2 if k.startswith("model."))


def test_channels_last_auto_is_on_for_the_cpu_and_cuda_only():
    """channels_last=auto trains in channels-last memory format on CUDA and on the CPU (oneDNN's convolutions: a
    quarter faster there, docs/benchmarks.md), not elsewhere; a value other than auto/true/false is refused."""
    from reloc.experiment.runner import use_channels_last

    assert use_channels_last("auto", torch.device("cpu")) is True
    assert use_channels_last("auto", torch.device("cuda", 0)) is True
    assert use_channels_last("auto", torch.device("mps")) is False
    assert use_channels_last(False, torch.device("cpu")) is False
    with pytest.raises(ValueError, match="channels_last='yes'"):
        use_channels_last("yes", torch.device("cpu"))


def test_a_stage_trains_in_channels_last_and_is_evaluated_in_the_default_layout(scene, tmp_path, monkeypatch):
    """The default (auto) on the CPU: the network's convolution weights are channels-last while fit runs, and back
    in the default layout when the stage evaluates its test split (so its digits are reloc.evaluate's)."""
    import reloc.experiment.runner as runner_mod

    seen = {}
    real_fit, real_eval = runner_mod.L.Trainer.fit, runner_mod.evaluate_stage

    def conv_layout(module):
        conv = next(m for m in module.model.modules() if isinstance(m, torch.nn.Conv2d) and m.kernel_size[0] > 1)
        return conv.weight.is_contiguous(memory_format=torch.channels_last), conv.weight.is_contiguous()

    def fit(self, module, *args, **kwargs):
        seen["fit"] = conv_layout(module)
        return real_fit(self, module, *args, **kwargs)

    def evaluate(module, *args, **kwargs):
        seen["evaluate"] = conv_layout(module)
        return real_eval(module, *args, **kwargs)

    monkeypatch.setattr(runner_mod.L.Trainer, "fit", fit)
    monkeypatch.setattr(runner_mod, "evaluate_stage", evaluate)
    train(cfg_for(scene, tmp_path, "+stage=separate", "stages.separate.max_steps=2"))
    assert seen == {"fit": (True, False), "evaluate": (False, True)}
