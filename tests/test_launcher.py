"""The submitit launchers: ``hydra/launcher=local`` runs a sweep as local processes, ``hydra/launcher=slurm``
asks SLURM for the resources of the trainer config (checked on the sbatch script it submits, with test
doubles of ``sbatch``/``srun`` on ``PATH``)."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import yaml
from fakedata import write_seven_scenes
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from reloc.common.paths import CONF_DIR

REPO = Path(__file__).resolve().parents[1]


def reloc_train(args: list[str], cwd: Path, env: dict | None = None, timeout: int = 300) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(REPO / "src"), **(env or {})}
    return subprocess.run([sys.executable, "-m", "reloc.train", *args], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=timeout, check=False)


def test_local_launcher_runs_a_sweep_as_submitit_processes(tmp_path):
    scene = write_seven_scenes(tmp_path / "scene", sequences={"seq-01": 6, "seq-02": 3}, train=(1,), test=(2,))
    out = tmp_path / "out"
    proc = reloc_train(["-m", "hydra/launcher=local", "experiment=smoke", "data=sevenscenes", f"data.root={scene}",
                        "model=posenet_rgb", "stages.single.max_steps=2", "stages.single.val_every=2",
                        f"paths.output_root={out}", "trainer.enable_progress_bar=false",
                        "trainer.enable_model_summary=false", "seed=0,1"], cwd=tmp_path)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-5000:]

    finals = sorted(out.rglob("single/final.ckpt"))
    assert len(finals) == 2 and finals[0].parent != finals[1].parent, finals  # one folder per job
    seeds = set()
    for final in finals:
        stage = final.parent
        metrics = json.loads((stage / "metrics.json").read_text())
        assert metrics["test"]["pose"]["all"]["n"] == 3 and metrics["steps"] == 2
        assert torch.load(final, map_location="cpu", weights_only=False)["global_step"] == 2
        seeds.add(yaml.safe_load((stage / "config.yaml").read_text())["seed"])
    assert seeds == {0, 1}

    # submitit's folder is in the sweep folder (next to Hydra's multirun.yaml), one subfolder per job
    (multirun,) = list(out.rglob("multirun.yaml"))
    submitit = multirun.parent / "submitit"
    jobs = [d for d in submitit.iterdir() if list(d.glob("*_result.pkl"))]
    assert len(jobs) == 2
    for job in jobs:
        assert list(job.glob("*_0_log.err"))
        (log_out,) = list(job.glob("*_0_log.out"))
        text = log_out.read_text()  # the job's log went through submitit's process
        assert "stage single done" in text and "Job completed successfully" in text


def composed_launcher(overrides: list[str]) -> dict:
    """``hydra.launcher`` of the composed training config, resolved against the whole config (as Hydra
    does when it instantiates the launcher of a multirun)."""
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose("train", overrides=overrides, return_hydra_config=True)
    return OmegaConf.to_container(cfg.hydra.launcher, resolve=True)


def test_slurm_launcher_takes_its_resources_from_the_trainer(tmp_path):
    ddp = ["hydra/launcher=slurm", "trainer=ddp", "trainer.devices=4", "trainer.num_nodes=2", "name=paper-ddp"]
    # what a user checks before submitting: the launcher config resolved against the job config
    proc = reloc_train([*ddp, "--cfg", "all", "--resolve", "--package", "hydra.launcher"], cwd=tmp_path, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    cfg = yaml.safe_load(proc.stdout)
    assert cfg["_target_"].endswith("SlurmLauncher")
    assert (cfg["gpus_per_node"], cfg["tasks_per_node"], cfg["nodes"]) == (4, 4, 2)
    assert cfg["name"] == "reloc-paper-ddp" and cfg["submitit_folder"].endswith("/submitit/%j")
    composed = composed_launcher(ddp)  # the same as the CLI's (but for the time in the sweep folder's name)
    composed.pop("submitit_folder"), cfg.pop("submitit_folder")
    assert composed == cfg
    single = composed_launcher(["hydra/launcher=slurm"])  # trainer=default: one GPU, one task, one node
    assert (single["gpus_per_node"], single["tasks_per_node"], single["nodes"]) == (1, 1, 1)
    local = composed_launcher(["hydra/launcher=local", "trainer=ddp", "trainer.strategy=ddp_spawn",
                               "trainer.devices=2"])
    assert local["_target_"].endswith("LocalLauncher") and (local["gpus_per_node"], local["tasks_per_node"]) == (2, 1)


@pytest.fixture
def fake_slurm(tmp_path):
    """``sbatch`` that keeps the script it is given and fails (nothing is queued); ``srun`` that exists."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (bin_dir / "sbatch").write_text('#!/bin/sh\ncp "$1" "$RELOC_TEST_SBATCH"\necho "sbatch: test double" >&2\nexit 1\n')
    (bin_dir / "srun").write_text("#!/bin/sh\nexit 0\n")
    for f in bin_dir.iterdir():
        f.chmod(0o755)
    script = tmp_path / "submitted.sh"
    return {"PATH": f"{bin_dir}{os.pathsep}{os.environ['PATH']}", "RELOC_TEST_SBATCH": str(script)}, script


def test_slurm_sweep_submits_one_array_with_ddp_resources(tmp_path, fake_slurm):
    env, script = fake_slurm
    out = tmp_path / "out"
    proc = reloc_train(["-m", "hydra/launcher=slurm", "hydra.launcher.partition=gpu", "trainer=ddp",
                        "trainer.devices=4", "trainer.num_nodes=2", "name=paper-ddp", f"paths.output_root={out}",
                        "seed=0,1,2"], cwd=tmp_path, env=env, timeout=120)
    assert proc.returncode != 0 and "sbatch: test double" in proc.stderr  # submitted, then refused by the double
    text = script.read_text()
    sbatch = dict(re.findall(r"^#SBATCH --([\w-]+)=(.*)$", text, flags=re.MULTILINE))
    assert sbatch["gpus-per-node"] == "4" and sbatch["ntasks-per-node"] == "4" and sbatch["nodes"] == "2"
    assert sbatch["partition"] == "gpu" and sbatch["job-name"] == "reloc-paper-ddp"
    assert sbatch["array"].startswith("0-2") and sbatch["cpus-per-task"] == "8" and sbatch["mem"] == "64GB"
    assert sbatch["time"] == "1440"
    # the logs of every task go to the submitit folder inside the sweep folder under paths.output_root
    log_dir = Path(sbatch["output"]).parent
    assert log_dir.parent.name == "submitit" and out in log_dir.parents
    assert re.search(r"\bsrun\b.*-m submitit\.core\._submit", text)
