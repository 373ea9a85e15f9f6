"""Sweeps end to end: Hydra multiruns of ``python -m reloc.train -m`` (subprocesses) on a tiny fake 7-Scenes scene.

Every job is stage one of the smoke network for 2 steps; the failing jobs fail legitimately (a fusion point the
dual-stream network does not have, a key the config does not have).
"""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from omegaconf import OmegaConf

from conftest import compose_train
from fakedata import write_seven_scenes
from reloc.experiment.objective import STATUS_FILE, Objective, ObjectiveError, val_metric_names
from reloc.experiment.sweep import SweepJob
from reloc.experiment.runner import train

SWEEPS = Path(__file__).resolve().parents[1] / "sweeps"
TINY = ["experiment=smoke", "+stage=separate", "trainer.enable_progress_bar=false", "trainer.enable_model_summary=false",
        "stages.separate.max_steps=2", "stages.separate.val_every=2"]


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("scene")
    return write_seven_scenes(root, sequences={"seq-01": 8, "seq-02": 4, "seq-03": 4}, train=(1,), test=(2, 3),
                              size=(64, 48), conditions={"seq-03": "night"})


def multirun(out: Path, sweep: str, *overrides: str, config_dir: Path = SWEEPS) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "reloc.train", "-m", "--config-dir", str(config_dir), "--config-name", sweep,
           *TINY, f"paths.output_root={out}", *overrides]
    return subprocess.run(cmd, check=False, cwd=out, capture_output=True, text=True, timeout=420)


def the_sweep(out: Path, name: str) -> Path:
    (folder,) = (out / "sweeps" / name).iterdir()  # one timestamped multirun folder
    return folder


def status(job: Path) -> dict:
    return json.loads((job / STATUS_FILE).read_text())


def overrides(job: Path) -> dict[str, str]:
    return dict(o.split("=", 1) for o in yaml.safe_load((job / ".hydra" / "overrides.yaml").read_text()))


def read_csv(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_optuna_lambda_sweep_with_a_failed_trial(scene, tmp_path):
    # 3 trials of the λ search, plus a searched choice with a fusion point that does not exist, so that a trial
    # fails legitimately: TPE's seed 0 (the sweep's) draws regression1, bogus, regression1 (batches of 2 + 1)
    p = multirun(tmp_path, "lambda_optuna", "data=sevenscenes", f"data.root={scene}", "hydra.sweeper.n_trials=3",
                 "model.fusion=choice(regression1,bogus)")
    assert p.returncode == 0, p.stderr[-4000:]
    sweep = the_sweep(tmp_path, "lambda_optuna")
    jobs = [sweep / str(i) for i in range(3)]
    assert [overrides(j)["model.fusion"] for j in jobs] == ["regression1", "bogus", "regression1"]
    assert not (tmp_path / "smoke").exists(), "multirun jobs must not share ${paths.output_root}/${name}"
    # the failed job is a failed trial: recorded, Optuna went on with the next batch
    failed = status(jobs[1])
    assert failed["status"] == "failed" and "model.fusion='bogus' (a string): expected one of final" in failed["error"]
    assert "Failed experiment: reloc.train: model.fusion='bogus'" in p.stdout + p.stderr
    recomputed = {}
    for job in (jobs[0], jobs[2]):
        st = status(job)
        assert st["status"] == "ok" and st["stage"] == "separate"
        # each job trained in its own folder, with the λ the sampler chose (log-uniform in [10, 2000])
        o = overrides(job)
        trained = OmegaConf.load(job / "separate" / "config.yaml")
        for stream in ("color", "depth"):
            beta = float(o[f"loss.{stream}.beta"])
            assert 10 <= beta <= 2000 and trained.loss[stream].beta == pytest.approx(beta)
        assert trained.paths.exp_dir == str(job)
        val = json.loads((job / "separate" / "metrics.json").read_text())["val"]
        assert sorted(val) == sorted(val_metric_names("separate"))
        recomputed[job.name] = 1.0 * val["val/median_position_m"] + 0.02 * val["val/median_orientation_deg"]
        assert st["objective"] == pytest.approx(recomputed[job.name])
    assert overrides(jobs[0])["loss.color.beta"] != overrides(jobs[2])["loss.color.beta"]
    # the summary the sweep wrote when it ended: ranked by the objective, which matches metrics.json
    rows = read_csv(sweep / "summary.csv")
    assert [r["status"] for r in rows] == ["ok", "ok", "failed"] and rows[2]["job"] == "1"
    assert [float(r["objective"]) for r in rows[:2]] == pytest.approx(sorted(recomputed.values()))
    for r in rows[:2]:
        assert float(r["objective"]) == pytest.approx(recomputed[r["job"]])
        assert r["loss.color.beta"] == overrides(sweep / r["job"])["loss.color.beta"]
        assert float(r["test/color/night/median_position_m"]) > 0
    best = rows[0]["job"]
    optuna = yaml.safe_load((sweep / "optimization_results.yaml").read_text())
    assert optuna["best_value"] == pytest.approx(recomputed[best])
    assert optuna["best_params"]["loss.depth.beta"] == pytest.approx(float(overrides(sweep / best)["loss.depth.beta"]))
    md = (sweep / "summary.md").read_text()
    # the command trains the best job again: the sweep's own primary config (sweeps/lambda_optuna.yaml), then its overrides
    assert (f"python -m reloc.train --config-dir {SWEEPS} --config-name lambda_optuna "
            f"loss.color.beta={overrides(sweep / best)['loss.color.beta']} ") in md
    assert "- job 1 (failed): ConfigError: reloc.train: model.fusion='bogus'" in md
    assert (sweep / "objective.png").stat().st_size > 0


def test_grid_sweep_goes_on_after_a_failed_job(scene, tmp_path):
    p = multirun(tmp_path, "fusion", "data=sevenscenes", f"data.root={scene}", "model.fusion=bogus,regression1",
                 "evaluate_at_end=false")
    assert p.returncode == 0, p.stderr[-4000:]
    sweep = the_sweep(tmp_path, "fusion")
    failed, ok = status(sweep / "0"), status(sweep / "1")
    assert failed["status"] == "failed" and failed["overrides"][0] == "model.fusion=bogus"
    assert failed["error"] == ("ConfigError: reloc.train: model.fusion='bogus' (a string): expected one of final, "
                               "regression1, regression2")
    assert "config_check.py" in failed["traceback"]
    assert ok["status"] == "ok" and (sweep / "1" / "separate" / "final.ckpt").is_file()
    rows = read_csv(sweep / "summary.csv")
    assert [(r["job"], r["status"], r["model.fusion"]) for r in rows] == [("1", "ok", "regression1"), ("0", "failed", "bogus")]
    assert "model.fusion='bogus' (a string): expected one of" in rows[1]["error"]
    assert "- job 0 (failed): ConfigError: reloc.train: model.fusion='bogus'" in \
        (sweep / "summary.md").read_text()


def test_failure_rate_stops_the_sweep(scene, tmp_path):
    p = multirun(tmp_path, "fusion", "data=sevenscenes", f"data.root={scene}", "model.fusion=bogus1,bogus2,regression1",
                 "sweep.max_failure_rate=0.5")
    assert p.returncode == 1
    assert "sweep stopped: 2 of 3 jobs failed, more than sweep.max_failure_rate=0.5 allows" in p.stderr
    assert ("job 1: ConfigError: reloc.train: model.fusion='bogus2' (a string): expected one of final, regression1, "
            "regression2") in p.stderr
    sweep = the_sweep(tmp_path, "fusion")
    assert [status(sweep / j)["status"] for j in ("0", "1")] == ["failed", "failed"]
    assert not (sweep / "2").exists(), "the third job must not start"
    assert "2 jobs: 2 failed" in (sweep / "summary.md").read_text()


@pytest.mark.parametrize("sweep, bad", [("fusion", "model.fushion=final,regression1"),
                                        ("lambda_optuna", "loss.colour.beta=5")])
def test_unknown_key_fails_at_launch(tmp_path, sweep, bad):
    extra = ["hydra.sweeper.n_trials=1"] if sweep == "lambda_optuna" else []
    p = multirun(tmp_path, sweep, *extra, bad)
    assert p.returncode == 1
    key = bad.split("=")[0]
    assert f"Could not override '{key}'" in p.stderr or f"Key '{key.split('.')[-1]}' is not in struct" in p.stderr
    assert key in p.stderr
    assert not list(tmp_path.rglob(STATUS_FILE)), "no job may run"


def test_objective_metric_the_stage_does_not_log(scene, tmp_path):
    cfg = compose_train(["data=sevenscenes", f"data.root={scene}", "+stage=separate",
                         "++objective.metrics={val/fused/median_position_m:1}"], tmp_path)
    with pytest.raises(ObjectiveError, match=r"val/fused/median_position_m, which the final stage \(separate\) does not "
                                             r"log; it logs: val/median_position_m, .*val/depth/median_orientation_deg"):
        train(cfg)
    assert not (tmp_path / "smoke").exists(), "the error must come before training"
    with pytest.raises(ObjectiveError, match=r"objective.metrics.val/median_position_m: the weight must be a finite number"):
        train(compose_train(["objective.metrics={val/median_position_m:much}"], tmp_path))
    with pytest.raises(ObjectiveError, match="every weight is 0"):
        Objective.from_mapping({"val/median_position_m": 0})
    # after a stage: a metric it did not produce, or a non-finite value
    obj = Objective({"val/median_position_m": 1.0, "val/color/median_position_m": 2.0})
    with pytest.raises(ObjectiveError, match=r"val/color/median_position_m, which stage x did not produce; it produced: "
                                             r"val/median_position_m"):
        obj.value({"val/median_position_m": 0.3}, where="stage x")
    with pytest.raises(ObjectiveError, match="objective is nan"):
        obj.value({"val/median_position_m": float("nan"), "val/color/median_position_m": 1.0})
    assert obj.value({"val/median_position_m": 0.25, "val/color/median_position_m": 0.5}) == pytest.approx(1.25)


def test_single_run_returns_the_objective_and_keeps_its_folder(scene, tmp_path):
    cfg = compose_train(["data=sevenscenes", f"data.root={scene}", "model=posenet_rgb", "+stage=single",
                         "stages.single.max_steps=2", "stages.single.val_every=2", "evaluate_at_end=false",
                         "objective.metrics={val/median_orientation_deg:0.05}"], tmp_path)
    job = SweepJob.start(cfg)  # outside a multirun: nothing changes, nothing is written
    assert not job.active and cfg.paths.exp_dir == f"{tmp_path}/smoke"
    value = train(cfg)
    val = json.loads((tmp_path / "smoke" / "single" / "metrics.json").read_text())["val"]
    assert sorted(val) == sorted(val_metric_names("single"))
    assert value == pytest.approx(val["val/median_position_m"] + 0.05 * val["val/median_orientation_deg"])
    assert not list(tmp_path.rglob(STATUS_FILE))
