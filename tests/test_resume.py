"""Exact resume: training processes killed by SIGKILL at different points (inside stage one, between stages,
inside stage three) and started again with the same command end with the weights, metrics.json and metrics.csv
history of an uninterrupted run; a changed config is refused at resume, resume=force records the change.

Every run is a real ``python -m reloc.train`` subprocess on a small 7-Scenes-layout scene written by
fakedata (tiny backbone, 8 steps per stage with a checkpoint every 4 steps).
"""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from fakedata import write_seven_scenes

pytestmark = pytest.mark.xdist_group("resume")

REPO = Path(__file__).resolve().parents[1]
STAGES = ("separate", "finetune_fc", "finetune_all")


@pytest.fixture(scope="module")
def scene(module_dir):
    return write_seven_scenes(module_dir / "data", sequences={"seq-01": 24, "seq-02": 8}, train=(1,), test=(2,),
                              size=(64, 48))


def command(scene: Path, out: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "reloc.train", "experiment=smoke", "data=sevenscenes", f"data.root={scene}",
            f"paths.output_root={out}", "trainer.enable_progress_bar=false", "trainer.enable_model_summary=false",
            "stages.separate.max_steps=8", "stages.separate.val_every=4",
            "stages.finetune_fc.max_steps=8", "stages.finetune_fc.val_every=4",
            "stages.finetune_all.max_steps=8", "stages.finetune_all.val_every=4", "data.batch_size=6", *extra]


def env(cache: Path) -> dict:
    return {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "RELOC_CACHE": str(cache)}


def run(cmd: list[str], cache: Path) -> subprocess.CompletedProcess:
    res = subprocess.run(cmd, cwd=REPO, env=env(cache), capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-3000:]
    return res


def run_killed(cmd: list[str], cache: Path, ready) -> None:
    """Start ``cmd``, SIGKILL it as soon as ``ready()`` is true (polled), and wait for it to die."""
    proc = subprocess.Popen(cmd, cwd=REPO, env=env(cache), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    t0 = time.monotonic()
    while not ready():
        if proc.poll() is not None:
            pytest.fail(f"the run ended (exit {proc.returncode}) before the kill point")
        if time.monotonic() - t0 > 300:
            proc.kill()
            pytest.fail("the kill point was not reached in 300 s")
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL


def weights(path: Path) -> dict:
    return torch.load(path, map_location="cpu", weights_only=False)["state_dict"]


def history(path: Path) -> list[dict]:
    with path.open(newline="") as f:
        return [{k: v for k, v in r.items() if v not in ("", None)} for r in csv.DictReader(f)]


def stage_result(stage_dir: Path) -> dict:
    m = json.loads((stage_dir / "metrics.json").read_text())
    return {k: m[k] for k in ("steps", "val", "test")}


@pytest.fixture(scope="module")
def reference(scene, module_dir):
    out = module_dir / "reference"
    run(command(scene, out), module_dir / "cache")
    return out / "smoke"


KILL_POINTS = {
    # stage one has written a checkpoint (step 4 or 8) but not its final one
    "inside_stage_one": lambda exp: (exp / "separate" / "last.ckpt").is_file(),
    # stage one is done, stage two has not written a checkpoint yet
    "between_stages": lambda exp: (exp / "separate" / "metrics.json").is_file(),
    # stage three has written a checkpoint
    "inside_stage_three": lambda exp: (exp / "finetune_all" / "last.ckpt").is_file(),
}


@pytest.mark.parametrize("point", list(KILL_POINTS))
def test_killed_run_resumes_exactly(scene, module_dir, reference, point):
    out = module_dir / f"killed-{point}"
    exp = out / "smoke"
    cmd = command(scene, out)
    run_killed(cmd, module_dir / "cache", lambda: KILL_POINTS[point](exp))
    assert not (exp / "finetune_all" / "final.ckpt").exists()
    res = run(cmd, module_dir / "cache")  # the same command again
    if point != "between_stages":
        assert "resuming the interrupted run" in res.stderr + res.stdout
    for stage in STAGES:
        a, b = weights(reference / stage / "final.ckpt"), weights(exp / stage / "final.ckpt")
        assert a.keys() == b.keys()
        different = [k for k in a if not torch.equal(a[k], b[k])]
        assert not different, f"{stage}: {len(different)} tensors differ, e.g. {different[:3]}"
        assert stage_result(exp / stage) == stage_result(reference / stage)
        ref_rows, got_rows = history(reference / stage / "metrics.csv"), history(exp / stage / "metrics.csv")
        assert got_rows == ref_rows, f"{stage}: metrics.csv differs"
        assert not (exp / stage / "last.ckpt").exists()
    m = json.loads((exp / "finetune_all" / "metrics.json").read_text())
    if point == "inside_stage_three":
        assert m["resumed"]["changed"] == [] and m["resumed"]["step"] in (4, 8)
        assert m["train_time_s"] > 0


def test_resume_checks_the_config(scene, module_dir):
    out = module_dir / "changed"
    exp = out / "smoke"
    cmd = command(scene, out)
    run_killed(cmd, module_dir / "cache", lambda: (exp / "separate" / "last.ckpt").is_file())
    changed = subprocess.run(cmd + ["optimizer.lr=0.01"], cwd=REPO, env=env(module_dir / "cache"), capture_output=True,
                             text=True, timeout=600)
    assert changed.returncode == 1 and "Traceback" not in changed.stderr
    text = changed.stdout + changed.stderr
    assert "stage separate:" in text and "is an interrupted run of another configuration" in text
    assert "optimizer.lr: trained with 0.001, now 0.01" in text and "resume=force" in text
    assert (exp / "separate" / "last.ckpt").is_file()  # nothing was touched
    forced = run(cmd + ["optimizer.lr=0.01", "resume=force", "+stage=separate"], module_dir / "cache")
    assert "resume=force: continuing" in forced.stdout + forced.stderr
    m = json.loads((exp / "separate" / "metrics.json").read_text())
    assert m["resumed"]["changed"] == ["optimizer.lr: trained with 0.001, now 0.01"]
    assert "optimizer:\n  _target_: torch.optim.Adam\n  _partial_: true\n  lr: 0.01" in \
        (exp / "separate" / "config.yaml").read_text()
    # a truncated last.ckpt: the file and what to do
    run_killed(cmd, module_dir / "cache", lambda: (exp / "finetune_fc" / "last.ckpt").is_file())
    last = exp / "finetune_fc" / "last.ckpt"
    last.write_bytes(last.read_bytes()[:4000])
    broken = subprocess.run(cmd, cwd=REPO, env=env(module_dir / "cache"), capture_output=True, text=True, timeout=600)
    assert broken.returncode == 1
    assert f"{last}: the interrupted run's checkpoint cannot be read" in broken.stdout + broken.stderr
    assert "resume=never" in broken.stdout + broken.stderr
    again = run(cmd + ["resume=never"], module_dir / "cache")
    assert "resume=never: training it again from its start" in again.stdout + again.stderr
    assert (exp / "finetune_all" / "final.ckpt").is_file()
