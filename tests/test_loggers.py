"""Dashboards (logger=tensorboard|wandb|many) end to end on a tiny fake 7-Scenes scene, read back from disk.

TensorBoard event files are read with TensorBoard's EventAccumulator; offline W&B runs with a reader of
the ``run-<id>.wandb`` record log (wandb 0.31 writes no summary/config files offline and no longer ships
a Python reader): LevelDB-log framing with CRC32, records decoded with ``wandb.proto``.
"""

from __future__ import annotations

import base64
import hashlib
import io
import json
import logging
import struct
import sys
import time
import zlib
from pathlib import Path

import numpy as np
import pytest
from omegaconf import OmegaConf
from PIL import Image

from conftest import compose_train
from fakedata import write_seven_scenes
from reloc.experiment.loggers import (StageTensorBoardLogger, StageWandbLogger, build_loggers, finish_loggers, plain,
                           tensorboard_version)
from reloc.experiment.runner import train


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("scene")
    return write_seven_scenes(root, sequences={"seq-01": 10, "seq-02": 5, "seq-03": 5}, train=(1,), test=(2, 3),
                              size=(64, 48), conditions={"seq-03": "night"})


@pytest.fixture(autouse=True)
def _wandb_data_dir(tmp_path, monkeypatch):
    """W&B stages artifact files under WANDB_DATA_DIR (default ~/.local/share/wandb): keep it per test."""
    monkeypatch.setenv("WANDB_DATA_DIR", str(tmp_path / "wandb-data"))
    monkeypatch.setenv("WANDB_SILENT", "true")


# ------------------------------------------------------------------------------ readers


def wandb_records(path: Path):
    """The protobuf records of an offline ``run-<id>.wandb`` file (LevelDB log format, 32 KiB blocks)."""
    from wandb.proto import wandb_internal_pb2 as pb

    data = path.read_bytes()
    ident, magic, version = struct.unpack("<4sHB", data[:7])
    assert (ident, magic, version) == (b":W&B", 0xBEE1, 0), f"{path}: not a W&B record log"
    pos, block, pending = 7, 32768, b""
    while pos + 7 <= len(data):
        left = block - pos % block
        if left < 7:  # block trailer
            pos += left
            continue
        crc, n, kind = struct.unpack("<IHB", data[pos:pos + 7])
        if (crc, n, kind) == (0, 0, 0):  # zero padding to the end of the block
            pos += left
            continue
        chunk = data[pos + 7:pos + 7 + n]
        assert zlib.crc32(chunk, zlib.crc32(bytes([kind]))) == crc, f"{path}: CRC mismatch at byte {pos}"
        pos += 7 + n
        if kind == 1:  # FULL
            yield pb.Record.FromString(chunk)
        elif kind == 2:  # FIRST
            pending = chunk
        elif kind == 3:  # MIDDLE
            pending += chunk
        elif kind == 4:  # LAST
            yield pb.Record.FromString(pending + chunk)
            pending = b""


def _put(tree: dict, item) -> None:
    keys = list(item.nested_key) or [item.key]
    for k in keys[:-1]:
        tree = tree.setdefault(k, {})
    tree[keys[-1]] = json.loads(item.value_json)


def read_wandb_run(run_dir: Path, timeout: float = 30.0) -> dict:
    """An offline run folder as ``{"run", "config", "summary", "history", "artifacts", "exit_code"}``.

    ``run.finish()`` can return a few milliseconds before wandb's service has written the last records:
    wait (up to ``timeout`` s) for the run's exit record."""
    deadline = time.monotonic() + timeout
    while True:
        out = _read_wandb_run(run_dir)
        if out["exit_code"] is not None or time.monotonic() > deadline:
            return out
        time.sleep(0.05)


def _read_wandb_run(run_dir: Path) -> dict:
    (log_file,) = run_dir.glob("run-*.wandb")
    out = {"run": None, "config": {}, "summary": {}, "history": [], "artifacts": [], "exit_code": None}
    for rec in wandb_records(log_file):
        kind = rec.WhichOneof("record_type")
        if kind == "run":
            out["run"] = rec.run
            for item in rec.run.config.update:
                _put(out["config"], item)
        elif kind == "config":
            for item in rec.config.update:
                _put(out["config"], item)
        elif kind == "summary":
            for item in rec.summary.update:
                _put(out["summary"], item)
        elif kind == "history":
            row: dict = {}
            for item in rec.history.item:
                _put(row, item)
            out["history"].append(row)
        elif kind == "artifact":
            out["artifacts"].append(rec.artifact)
        elif kind == "exit":
            out["exit_code"] = rec.exit.exit_code
    return out


def offline_runs(wandb_dir: Path) -> dict[str, dict]:
    """``{display name: run}`` of the offline runs under a ``wandb/`` folder (each name once)."""
    runs = [read_wandb_run(d) for d in sorted(wandb_dir.glob("offline-run-*"))]
    names = [r["run"].display_name for r in runs]
    assert len(set(names)) == len(names), f"runs merged or duplicated: {names}"
    return {r["run"].display_name: r for r in runs}


def tb_run(folder: Path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(folder), size_guidance={"images": 0, "scalars": 0, "tensors": 0})
    acc.Reload()
    return acc


def png_pixels(data: bytes | Path) -> np.ndarray:
    img = Image.open(io.BytesIO(data) if isinstance(data, bytes) else data)
    return np.asarray(img.convert("RGB"))


def expected_metrics(stage_dir: Path) -> dict[str, float]:
    """``val/...`` and ``test/<head>/<condition>/median_*`` of a stage's metrics.json."""
    m = json.loads((stage_dir / "metrics.json").read_text())
    out = dict(m["val"])
    for head, per_cond in m["test"].items():
        for cond, s in per_cond.items():
            out[f"test/{head}/{cond}/median_position_m"] = s["median_position_m"]
            out[f"test/{head}/{cond}/median_orientation_deg"] = s["median_orientation_deg"]
    return out


def stage_config(stage_dir: Path) -> dict:
    """The resolved config a stage was trained with (its config.yaml)."""
    return OmegaConf.to_container(OmegaConf.load(stage_dir / "config.yaml"))


FIGURES = ("cumulative", "cumulative-conditions", "trajectory")


def check_tensorboard(folder: Path, stage_dir: Path, figures=FIGURES) -> None:
    acc = tb_run(folder)
    expected = expected_metrics(stage_dir)
    tags = set(acc.Tags()["scalars"])
    assert "train/loss" in tags
    for tag, value in expected.items():
        assert tag in tags, f"{folder}: no scalar {tag}"
        assert acc.Scalars(tag)[-1].value == pytest.approx(value, rel=1e-6), tag  # float32 in the event file
    assert not any(t.startswith("test/") for t in tags - set(expected))
    for fig in figures:
        (img,) = acc.Images(f"eval-test/{fig}")
        assert np.array_equal(png_pixels(img.encoded_image_string), png_pixels(stage_dir / "eval-test" / f"{fig}.png"))
    # the resolved config as text: the stage's config.yaml, indented
    from tensorboard.util import tensor_util

    text = tensor_util.make_ndarray(acc.Tensors("config/text_summary")[0].tensor_proto).item().decode()
    assert OmegaConf.to_container(OmegaConf.create("\n".join(line[4:] for line in text.splitlines()))) == \
        stage_config(stage_dir)
    # HParams: the flattened config, the stage's metrics named
    from tensorboard.plugins.hparams import plugin_data_pb2

    content = acc.PluginTagToContent("hparams")
    ssi = plugin_data_pb2.HParamsPluginData.FromString(content["_hparams_/session_start_info"]).session_start_info
    exp = plugin_data_pb2.HParamsPluginData.FromString(content["_hparams_/experiment"]).experiment
    assert ssi.hparams["model/backbone"].string_value == "tiny"
    assert ssi.hparams[f"stages/{stage_dir.name}/max_steps"].number_value == \
        stage_config(stage_dir)["stages"][stage_dir.name]["max_steps"]
    assert {m.name.tag for m in exp.metric_infos} == set(expected)


def check_wandb_run(run: dict, run_dir: Path, stage_dir: Path, figures=FIGURES) -> None:
    expected = expected_metrics(stage_dir)
    assert run["exit_code"] == 0
    for tag, value in expected.items():
        assert run["summary"][tag] == pytest.approx(value, rel=1e-12), tag
    stage_result = json.loads((stage_dir / "metrics.json").read_text())
    assert run["summary"]["steps"] == stage_result["steps"]
    assert not {k for k in run["summary"] if k.startswith("test/")} - set(expected)  # only this stage's metrics
    # the full resolved training config, the module's hyperparameters apart under "hparams"
    config = {k: v for k, v in run["config"].items() if k not in ("_wandb", "hparams", "hydra")}
    assert config == stage_config(stage_dir)
    assert run["config"]["hparams"]["crop"] == config["crop"]
    stage = stage_dir.name
    assert run["config"]["hparams"]["stage"] == stage
    assert run["config"]["hparams"]["lr_scale"] == config["stages"][stage]["lr_scale"]
    for fig in figures:
        entry = run["summary"][f"eval-test/{fig}"]
        assert entry["_type"] == "image-file"
        media = run_dir / "files" / entry["path"]
        assert np.array_equal(png_pixels(media), png_pixels(stage_dir / "eval-test" / f"{fig}.png"))


# -------------------------------------------------------------------------------- tests


def test_two_stages_are_two_runs_on_both_dashboards(scene, tmp_path):
    """+stage=finetune_fc trains stage one first: one TensorBoard run and one W&B run per stage, with its
    own metrics (equal to metrics.json), the full config, and the evaluation figures as images."""
    cfg = compose_train(["data=sevenscenes", f"data.root={scene}", "+stage=finetune_fc", "logger=many",
                         "stages.separate.max_steps=2", "stages.separate.val_every=2",
                         "stages.finetune_fc.max_steps=2", "stages.finetune_fc.val_every=2",
                         "trainer.log_every_n_steps=1"],
                        tmp_path)
    train(cfg)
    exp = tmp_path / "smoke"
    figures = (*FIGURES, "activations")
    for stage in ("separate", "finetune_fc"):
        check_tensorboard(exp / "tensorboard" / stage, exp / stage, figures)
    runs = offline_runs(exp / "wandb")
    assert set(runs) == {"smoke/separate", "smoke/finetune_fc"}
    assert len({r["run"].run_id for r in runs.values()}) == 2
    for stage in ("separate", "finetune_fc"):
        run = runs[f"smoke/{stage}"]
        (run_dir,) = exp.glob(f"wandb/offline-run-*-{run['run'].run_id}")
        assert (run["run"].run_group, run["run"].job_type, run["run"].project) == ("smoke", stage, "reloc")
        check_wandb_run(run, run_dir, exp / stage, figures)
        assert run["artifacts"] == []  # log_model is off by default
    assert "test/fused/all/median_position_m" in runs["smoke/finetune_fc"]["summary"]
    assert "test/fused/all/median_position_m" not in runs["smoke/separate"]["summary"]


def test_multirun_jobs_are_separate_runs_with_checkpoint_artifacts(scene, tmp_path, monkeypatch):
    """A Hydra multirun in one process (two jobs): a W&B run per job tagged with the sweep, a TensorBoard run per
    job, and with log_model=true each run's final.ckpt and best.ckpt as a model artifact (referenced in place)."""
    from hydra.core.global_hydra import GlobalHydra

    from reloc.train import main

    monkeypatch.setattr(sys, "argv", [
        "reloc.train", "-m", "experiment=smoke", f"paths.output_root={tmp_path}", "data=sevenscenes",
        f"data.root={scene}", "model=posenet_rgb", "model.backbone=tiny", "+stage=single", "logger=many",
        "logger.wandb.log_model=true", "logger.wandb.add_file_policy=immutable", "stages.single.max_steps=4",
        "stages.single.val_every=2", "trainer.log_every_n_steps=2", "trainer.enable_progress_bar=false",
        "trainer.enable_model_summary=false", "seed=0,1",
    ])
    root = logging.getLogger()
    saved = root.handlers[:], root.level
    try:
        main()
    finally:
        for h in root.handlers:
            if h not in saved[0]:
                h.close()
        root.handlers[:], root.level = saved
        GlobalHydra.instance().clear()
    run_dirs = sorted(tmp_path.glob("**/wandb/offline-run-*"))
    runs = {}
    for d in run_dirs:
        run = read_wandb_run(d)
        runs[run["config"]["hydra"]["job_num"]] = (run, d)
    assert sorted(runs) == [0, 1] and len(run_dirs) == 2
    assert len({run["run"].run_id for run, _ in runs.values()}) == 2
    for num, (run, run_dir) in runs.items():
        exp = Path(run["config"]["paths"]["exp_dir"])
        stage_dir = exp / "single"
        assert run["run"].display_name == f"smoke/single#{num}" and run["run"].run_group == "smoke"
        check_wandb_run(run, run_dir, stage_dir)
        check_tensorboard(exp / "tensorboard" / "single", stage_dir)
        hydra = run["config"]["hydra"]
        sweep_dir = Path(hydra["sweep_dir"])
        assert sweep_dir.parent == tmp_path / "sweeps" / "smoke"  # conf/hydra: <output_root>/sweeps/<sweep.name>/<time>
        assert hydra["sweep"] == f"smoke/{sweep_dir.name}"
        assert list(run["run"].tags) == [f"sweep:smoke/{sweep_dir.name}"]
        assert f"seed={num}" in hydra["overrides"] and run["config"]["seed"] == num
        (artifact,) = run["artifacts"]
        assert (artifact.name, artifact.type) == ("model-smoke-single", "model")
        assert set(artifact.aliases) == {"latest", "single"}
        files = {c.path: c for c in artifact.manifest.contents}
        assert set(files) == {"final.ckpt", "best.ckpt"}
        for fname, entry in files.items():
            data = (stage_dir / fname).read_bytes()
            assert entry.size == len(data)
            assert entry.digest == base64.b64encode(hashlib.md5(data).digest()).decode()
            assert Path(entry.local_path) == stage_dir / fname  # immutable: uploaded from the stage folder
        meta = json.loads(artifact.metadata)
        assert meta["test/pose/all/median_position_m"] == expected_metrics(stage_dir)["test/pose/all/median_position_m"]


def test_a_run_left_active_is_finished_before_the_next_stage(tmp_path):
    """Lightning's WandbLogger would log into an active run; build_loggers finishes it (failed) first."""
    import wandb

    stale = wandb.init(project="reloc", dir=str(tmp_path), mode="offline", name="stale")
    cfg = compose_train(["logger=wandb"], tmp_path)
    loggers = build_loggers(cfg, "single", tmp_path / "smoke" / "single")
    assert wandb.run is None
    (wb,) = [lg for lg in loggers if isinstance(lg, StageWandbLogger)]
    wb.log_metrics({"val/x": 1.5}, step=1)
    assert wb.experiment.id != stale.id
    finish_loggers(loggers)
    assert wandb.run is None
    (stale_dir,) = (tmp_path / "wandb").glob(f"offline-run-*-{stale.id}")
    assert read_wandb_run(stale_dir)["exit_code"] == 1
    (new_dir,) = (tmp_path / "smoke" / "wandb").glob(f"offline-run-*-{wb.experiment.id}")
    new = read_wandb_run(new_dir)
    assert (new["exit_code"], new["summary"]["val/x"], new["run"].display_name) == (0, 1.5, "smoke/single")


def test_bad_log_model_names_the_key(tmp_path):
    cfg = compose_train(["logger=wandb", "logger.wandb.log_model=all"], tmp_path)
    with pytest.raises(ValueError, match=r"logger\.wandb\.log_model='all'.*true"):
        build_loggers(cfg, "single", tmp_path / "smoke" / "single")


def test_tensorboard_folder_of_a_retrained_or_resumed_stage(tmp_path):
    def events(folder):
        folder.mkdir(parents=True)
        (folder / "events.out.tfevents.1.host.1.0").write_bytes(b"")

    assert tensorboard_version(tmp_path, "separate") == "separate"
    (tmp_path / "separate").mkdir()  # a folder without event files is free
    assert tensorboard_version(tmp_path, "separate") == "separate"
    events(tmp_path / "separate" / "x")  # events only in a subfolder: still free
    assert tensorboard_version(tmp_path, "separate") == "separate"
    events(tmp_path / "single")
    assert tensorboard_version(tmp_path, "single") == "single-1"
    assert tensorboard_version(tmp_path, "single", resume=True) == "single"
    events(tmp_path / "single-1")
    assert tensorboard_version(tmp_path, "single") == "single-2"
    assert tensorboard_version(tmp_path, "single", resume=True) == "single-1"
    # build_loggers: a fresh stage in an experiment folder that already has its TensorBoard run
    cfg = compose_train(["logger=tensorboard"], tmp_path)
    tb_root = tmp_path / "smoke" / "tensorboard"
    events(tb_root / "single")
    (tb,) = [lg for lg in build_loggers(cfg, "single", tmp_path / "smoke" / "single")
             if isinstance(lg, StageTensorBoardLogger)]
    assert Path(tb.log_dir) == tb_root / "single-1"
    stage_dir = tmp_path / "smoke" / "single"
    stage_dir.mkdir(parents=True)
    (stage_dir / "last.ckpt").write_bytes(b"")  # an interrupted run: continue its folder
    (tb,) = [lg for lg in build_loggers(cfg, "single", stage_dir) if isinstance(lg, StageTensorBoardLogger)]
    assert Path(tb.log_dir) == tb_root / "single"


def test_plain_makes_hyperparameters_json_friendly():
    import functools

    import torch

    value = {"opt": functools.partial(torch.optim.Adam, lr=1e-3), "cfg": OmegaConf.create({"a": [1, "${b}"], "b": 2}),
             "fn": torch.nn.functional.relu, "path": Path("/x"), "t": (1, None)}
    assert plain(value) == {"opt": {"_target_": "torch.optim.adam.Adam", "lr": 1e-3}, "cfg": {"a": [1, 2], "b": 2},
                            "fn": "torch.nn.functional.relu", "path": "/x", "t": [1, None]}
    json.dumps(plain(value))
