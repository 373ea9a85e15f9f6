"""Distributed training on the CPU (gloo): validation medians over all frames, rank-zero files.

Two processes on a tiny fake 7-Scenes scene whose validation split has an odd number of frames, so
Lightning's DistributedSampler pads one rank's share with a repeated frame:

- ``trainer.validate`` of a stage with fixed weights under ``ddp_spawn`` logs the same medians as one
  process and as numpy's median of the model's per-frame errors (and every rank logs that value);
- a stage run by :class:`reloc.experiment.runner.Runner` with ``trainer=ddp_cpu`` (``ddp_spawn``) writes its files
  once, with the workers' step count and optimiser state in ``final.ckpt``;
- ``python -m reloc.train trainer=ddp_cpu trainer.strategy=ddp`` (Lightning re-runs the command for
  rank 1, as ``trainer=ddp`` does on GPUs) trains two chained stages; rank 1 writes nothing.
"""

from __future__ import annotations

import copy
import csv
import json
import os
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import lightning as L
import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.core.hydra_config import HydraConfig
from hydra.types import RunMode

from conftest import compose_train
from fakedata import write_seven_scenes
from reloc.data.datamodule import RelocDataModule
from reloc.common.paths import CONF_DIR
from reloc.experiment.distributed import check_ddp_launch, rank_zero_writes
from reloc.experiment.runner import Runner, train

N_VAL = 7  # odd: DistributedSampler repeats frame 0 on rank 1
REPO = Path(__file__).resolve().parents[1]
MEDIANS = ("val/median_position_m", "val/median_orientation_deg", "val/color/median_position_m",
           "val/color/median_orientation_deg", "val/depth/median_position_m", "val/depth/median_orientation_deg")


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return write_seven_scenes(tmp_path_factory.mktemp("scene"), sequences={"seq-01": 8, "seq-02": N_VAL},
                              train=(1,), test=(2,), size=(64, 48))


# eval batches of 3: each rank validates 4 frames in two batches (rank 1's last one is the padding);
# a few steps per stage (a 2-core machine), validation at the last one
OVERRIDES = ["data=sevenscenes", "data.eval_batch_size=3", "stages.separate.max_steps=2", "stages.separate.val_every=2",
             "stages.finetune_fc.max_steps=4", "stages.finetune_fc.val_every=2"]


def cfg_for(scene, out, *extra):
    return compose_train([*OVERRIDES, f"data.root={scene}", *extra], out)


class RecordValidation(L.Callback):
    """Each rank writes the validation metrics it holds (``rank<r>.json``) at the end of validation."""

    def __init__(self, folder: Path):
        self.folder = folder

    def on_validation_end(self, trainer, pl_module):
        metrics = {k: float(v) for k, v in trainer.callback_metrics.items()}
        (self.folder / f"rank{trainer.global_rank}.json").write_text(json.dumps(metrics))


def numpy_medians(module, dm) -> tuple[dict[str, float], dict[str, float]]:
    """Medians of the per-frame errors of ``module``'s heads on the validation split, with numpy: of every
    frame once, and of the padded frames a 2-rank DistributedSampler hands out (frame 0 twice)."""
    module.eval()
    preds: dict[str, list] = {}
    gts, index = [], []
    with torch.no_grad():
        for batch in dm.val_dataloader():
            b = module.preprocess(batch, train=False)
            for head, pose in module.head_poses(module.model(*module.net_inputs(b))).items():
                preds.setdefault(head, []).append(pose.double().numpy())
            gts.append(batch["pose"].double().numpy())
            index.append(batch["index"].numpy())
    gt, index = np.concatenate(gts), np.concatenate(index)
    assert sorted(index.tolist()) == list(range(N_VAL))
    padded = np.concatenate([np.arange(N_VAL), np.arange(-N_VAL % 2)])  # the sampler's padding
    once, with_pad = {}, {}
    for head, parts in preds.items():
        p = np.concatenate(parts)
        pos = np.linalg.norm(p[:, :3] - gt[:, :3], axis=1)
        q = p[:, 3:] / np.linalg.norm(p[:, 3:], axis=1, keepdims=True)
        qg = gt[:, 3:] / np.linalg.norm(gt[:, 3:], axis=1, keepdims=True)
        ori = np.degrees(2 * np.arccos(np.clip(np.abs((q * qg).sum(1)), 0, 1)))
        prefix = "val" if head == module.primary_head() else f"val/{head}"
        for key, err in (("median_position_m", pos), ("median_orientation_deg", ori)):
            once[f"{prefix}/{key}"] = float(np.median(err))
            with_pad[f"{prefix}/{key}"] = float(np.median(err[np.argsort(index)][padded]))
    return once, with_pad


def test_validation_medians_over_all_frames_under_ddp(scene, tmp_path):
    runner = Runner(cfg_for(scene, tmp_path))
    L.seed_everything(0)
    module = runner.build_module("finetune_all")  # fixed (seeded) weights, all three heads
    kw = {"accelerator": "cpu", "logger": False, "enable_checkpointing": False, "enable_progress_bar": False,
          "enable_model_summary": False}
    single = L.Trainer(devices=1, **kw).validate(module, datamodule=runner.dm, verbose=False)[0]
    ranks = tmp_path / "ranks"
    ranks.mkdir()
    ddp = L.Trainer(devices=2, strategy="ddp_spawn", callbacks=[RecordValidation(ranks)], **kw).validate(
        module, datamodule=runner.dm, verbose=False)[0]
    expected, padded = numpy_medians(module, runner.dm)

    assert set(MEDIANS) <= set(ddp) and set(MEDIANS) <= set(single)
    for key in MEDIANS:
        assert ddp[key] == pytest.approx(single[key], rel=1e-6, abs=1e-6), key
        assert ddp[key] == pytest.approx(expected[key], rel=1e-5, abs=1e-5), key
    # the test can tell: counting the padding frame twice moves the median
    assert any(abs(padded[k] - expected[k]) > 1e-3 for k in MEDIANS)
    # every rank logged the same, complete value (so ModelCheckpoint(monitor=...) agrees on all ranks)
    per_rank = [json.loads((ranks / f"rank{r}.json").read_text()) for r in (0, 1)]
    for key in MEDIANS:
        assert per_rank[0][key] == per_rank[1][key] == pytest.approx(ddp[key], rel=1e-7), key


def fake_world(module, other_index: torch.Tensor, other_values: torch.Tensor):
    """Make ``module`` believe it is rank 0 of 2; its ``all_gather`` adds the given rows of 'rank 1'."""
    module._trainer = SimpleNamespace(world_size=2)
    calls = iter(["count", "index", "values"])

    def all_gather(t):
        what = next(calls)
        if what == "count":
            other = torch.tensor([other_index.numel()])
        elif what == "index":
            other = torch.nn.functional.pad(other_index, (0, t.numel() - other_index.numel()), value=-1)
        else:
            other = torch.nn.functional.pad(other_values, (0, 0, 0, t.shape[0] - other_values.shape[0]))
        assert other.shape == t.shape, "every rank gathers tensors of one shape"
        return torch.stack([t, other])

    module.all_gather = all_gather


def test_gather_handles_uneven_shares_and_drops_repeats(scene, tmp_path):
    module = Runner(cfg_for(scene, tmp_path, "model=posenet_rgb")).build_module("single")
    pos = torch.tensor([0.5, 0.1, 0.9, 0.3, 0.7, 0.2])  # frame i's errors; frame 2 seen by both ranks
    ori = torch.tensor([5.0, 1.0, 9.0, 3.0, 7.0, 2.0])
    mine, theirs = [0, 1, 2], [2, 3, 4, 5]  # 3 and 4 frames: the ranks hold different counts
    errors = {"pose": [(torch.tensor(mine), pos[mine], ori[mine])]}
    fake_world(module, torch.tensor(theirs), torch.stack([pos[theirs], ori[theirs]], 1))
    s = module.val_error_summaries(errors)["pose"]
    assert s["n"] == 6
    assert s["median_position_m"] == pytest.approx(float(np.median(pos.numpy())))
    assert s["median_orientation_deg"] == pytest.approx(float(np.median(ori.numpy())))

    fake_world(module, torch.tensor([3, 4]), torch.stack([pos[[3, 4]], ori[[3, 4]]], 1))
    no_index = {"pose": [(torch.full((3,), -1), pos[mine], ori[mine])]}
    with pytest.raises(ValueError, match="DDP needs each sample's dataset index"):
        module.val_error_summaries(no_index)


def test_each_rank_draws_its_own_crops_and_dropout(scene, tmp_path):
    """seed_everything seeds every DDP rank alike; training re-seeds each with seed + rank (one process: untouched)."""
    module = Runner(cfg_for(scene, tmp_path, "model=posenet_rgb")).build_module("single")

    def first_draw(world_size: int, rank: int) -> torch.Tensor:
        torch.manual_seed(7)
        module._trainer = SimpleNamespace(world_size=world_size, global_rank=rank)
        module.on_train_start()
        return torch.rand(4)

    torch.manual_seed(7)
    unseeded = torch.rand(4)
    assert torch.equal(first_draw(1, 0), unseeded)       # a single process keeps its stream
    rank0, rank1 = first_draw(2, 0), first_draw(2, 1)
    assert torch.equal(rank0, unseeded)                    # rank 0: seed + 0
    torch.manual_seed(8)
    assert torch.equal(rank1, torch.rand(4))               # rank 1: seed + 1, so different windows and masks
    assert not torch.equal(rank0, rank1)
    module._trainer = None


def test_uncached_samples_carry_their_index(scene):
    dm = RelocDataModule(source="7scenes", root=str(scene), short_side=None, cache=False, eval_batch_size=4)
    index = torch.cat([b["index"] for b in dm.val_dataloader()])
    assert index.tolist() == list(range(N_VAL))


def test_ddp_strategy_that_reruns_the_command_is_refused_in_a_multirun():
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose("train", return_hydra_config=True)

    def hydra_mode(mode: RunMode) -> None:
        c = copy.deepcopy(cfg)
        c.hydra.mode = mode
        HydraConfig.instance().set_config(c)

    kw = {"accelerator": "cpu", "devices": 2, "logger": False, "enable_progress_bar": False}
    try:
        hydra_mode(RunMode.MULTIRUN)
        with pytest.raises(ValueError, match=r"trainer.strategy=ddp .* multirun .* trainer.strategy=ddp_spawn"):
            check_ddp_launch(L.Trainer(strategy="ddp", **kw))
        check_ddp_launch(L.Trainer(strategy="ddp_spawn", **kw))  # its workers are spawned, not re-run
        hydra_mode(RunMode.RUN)
        check_ddp_launch(L.Trainer(strategy="ddp", **kw))  # a plain run: Lightning re-runs it, fine
    finally:
        HydraConfig.instance().cfg = None


class FakeDDP:
    """A trainer of a 2-process run as :func:`reloc.experiment.distributed.rank_zero_writes` sees it; ``sent`` is what rank zero
    broadcasts, ``zero_says`` what the other ranks receive."""

    def __init__(self, rank: int, zero_says: bool = True):
        self.world_size, self.global_rank, self.is_global_zero = 2, rank, rank == 0
        self.zero_says = zero_says
        self.sent: list[bool] = []
        self.strategy = SimpleNamespace(broadcast=self.broadcast)

    def broadcast(self, obj, src: int = 0):
        self.sent.append(obj)
        return obj if self.is_global_zero else self.zero_says


def test_rank_zero_writes_and_the_others_hear_whether_it_worked():
    zero = FakeDDP(0)
    with rank_zero_writes(zero, "stage x") as is_zero:
        assert is_zero
    assert zero.sent == [True]
    zero = FakeDDP(0)
    with pytest.raises(OSError, match="disk full"), rank_zero_writes(zero, "stage x") as is_zero:
        raise OSError("disk full")
    assert zero.sent == [False]  # the waiting ranks are told, then rank zero raises

    other = FakeDDP(1)
    with rank_zero_writes(other, "stage x") as is_zero:
        assert not is_zero
    assert other.sent == [True]  # it met rank zero's broadcast
    with pytest.raises(RuntimeError, match="stage x: global rank zero failed"), \
            rank_zero_writes(FakeDDP(1, zero_says=False), "stage x"):
        pass


def read_csv(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_stage_under_ddp_spawn_writes_its_files_once(scene, tmp_path):
    train(cfg_for(scene, tmp_path, "+stage=separate", "evaluate_at_end=false"))  # one process
    cfg = cfg_for(scene, tmp_path, "+stage=finetune_fc", "trainer=ddp_cpu")
    assert cfg.trainer.strategy == "ddp_spawn" and cfg.trainer.devices == 2
    runner = Runner(cfg)
    result = runner.run()["finetune_fc"]  # computes the stream features, then fits in 2 workers
    stage = tmp_path / "smoke" / "finetune_fc"
    max_steps = cfg.stages.finetune_fc.max_steps

    ckpt = torch.load(stage / "final.ckpt", map_location="cpu", weights_only=False)
    assert ckpt["global_step"] == max_steps and ckpt["optimizer_states"], "final.ckpt holds the workers' state"
    s1 = torch.load(tmp_path / "smoke" / "separate" / "final.ckpt", map_location="cpu", weights_only=False)
    s1 = s1["state_dict"]
    s2 = ckpt["state_dict"]
    streams = [k for k in s1 if k.startswith(("model.color_stream.", "model.depth_stream."))]
    assert all(torch.equal(s1[k], s2[k]) for k in streams), "stage two moved a frozen stream"
    assert any(not torch.equal(s1[k], s2[k]) for k in s2 if k.startswith("model.fusion.")), "fusion not trained"

    metrics = json.loads((stage / "metrics.json").read_text())
    assert metrics["steps"] == result["steps"] == max_steps
    assert metrics["test"]["fused"]["all"]["n"] == N_VAL
    rows = read_csv(stage / "eval-test" / "predictions.csv")
    assert len(rows) == len({r["path"] for r in rows}) == N_VAL  # every test frame once
    logged = read_csv(stage / "metrics.csv")  # rank zero's training log, not clobbered by the main process
    assert any(r.get("train/loss") for r in logged) and any(r.get("val/median_position_m") for r in logged)
    names = {p.name for p in stage.iterdir()}
    assert {"best.ckpt", "config.yaml", "eval-test", "final.ckpt", "metrics.csv", "metrics.json"} <= names
    assert "last.ckpt" not in names  # rank zero removed it once final.ckpt was written
    assert not [n for n in names if "-v" in n or n.startswith("version_")], names  # no per-rank duplicates
    assert not list(tmp_path.rglob("lightning_logs"))

    # the gathered validation medians of the fit's last step are those of final.ckpt's weights in one process
    module = runner.build_module("finetune_fc")
    module.load_state_dict(ckpt["state_dict"])
    single = L.Trainer(accelerator="cpu", devices=1, logger=False, enable_checkpointing=False,
                       enable_progress_bar=False, enable_model_summary=False).validate(
        module, datamodule=runner.dm, verbose=False)[0]
    for key in MEDIANS:
        assert metrics["val"][key] == pytest.approx(single[key], rel=1e-5), key


@pytest.mark.slow
def test_ddp_subprocess_launch_trains_chained_stages_rank_zero_writes(scene, tmp_path):
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "reloc.train", "experiment=smoke", *OVERRIDES, f"data.root={scene}",
           f"paths.output_root={out}", "trainer=ddp_cpu", "trainer.strategy=ddp",
           "trainer.enable_progress_bar=false", "trainer.enable_model_summary=false", "+stage=finetune_fc"]
    env = {**os.environ, "PYTHONPATH": str(REPO / "src")}
    env.pop("LOCAL_RANK", None)
    proc = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=400, check=False)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-5000:]

    exp = out / "smoke"
    for name in ("separate", "finetune_fc"):
        metrics = json.loads((exp / name / "metrics.json").read_text())
        assert "test" in metrics and metrics["steps"] > 0
        assert (exp / name / "config.yaml").is_file() and (exp / name / "final.ckpt").is_file()
    ckpt = torch.load(exp / "finetune_fc" / "final.ckpt", map_location="cpu", weights_only=False)
    assert ckpt["global_step"] == cfg_for(scene, out).stages.finetune_fc.max_steps and ckpt["optimizer_states"]
    # the child process for rank 1 logs into the same Hydra run folder (one per invocation, not per rank)
    (run_dir,) = list((exp / "hydra").iterdir())
    rank1 = (run_dir / "train_ddp_process_1.log").read_text()
    for name in ("separate", "finetune_fc"):
        assert f"stage {name}: global rank 1 of 2 leaves the test evaluation and the stage's files" in rank1
    rank0 = (run_dir / "train.log").read_text()
    assert "leaves the test evaluation" not in rank0 and "stage finetune_fc: starting from" in rank0
