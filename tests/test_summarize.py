"""python -m reloc.summarize on hand-made sweep folders (the files reloc.experiment.sweep writes; no training)."""

from __future__ import annotations

import csv
import json
import subprocess
import sys

import pytest
import yaml

from reloc.report.sweep_summary import SummaryError, objective_figure, summarize
from reloc.summarize import main
from reloc.experiment.objective import STATUS_FILE, ObjectiveError
from reloc.experiment.sweep import SweepJob

WEIGHTS = {"val/median_position_m": 1.0, "val/median_orientation_deg": 0.02}


def make_job(sweep, num, overrides, status="ok", pos=None, ori=None, test=None, stage="separate", error="boom"):
    """A job folder as a multirun writes it: .hydra/overrides.yaml, status.json, <stage>/metrics.json."""
    folder = sweep / str(num)
    (folder / ".hydra").mkdir(parents=True)
    (folder / ".hydra" / "overrides.yaml").write_text(yaml.safe_dump(list(overrides)))
    job = SweepJob(folder, overrides, num)
    if status == "ok":
        val = {"val/median_position_m": pos, "val/median_orientation_deg": ori,
               "val/color/median_position_m": pos + 0.1, "val/depth/median_position_m": pos - 0.1}
        test = test or {"color": {"all": {"median_position_m": pos + 1, "median_orientation_deg": ori + 1, "n": 4},
                                  "night": {"median_position_m": pos + 2, "median_orientation_deg": ori + 2, "n": 2}}}
        (folder / stage).mkdir()
        (folder / stage / "metrics.json").write_text(json.dumps({"stage": stage, "val": val, "test": test}))
        job.succeeded(pos + 0.02 * ori, WEIGHTS, stage, folder)
    elif status == "failed":
        try:
            raise ValueError(error)
        except ValueError as e:
            job.failed(e)
    elif status == "running":
        job.write("running")
    return folder


@pytest.fixture
def sweep(tmp_path):
    """Five jobs over loss.color.beta: three finished, one failed, one running."""
    d = tmp_path / "sweeps" / "lambda_grid" / "2025-01-31_12-00-00"
    common = ["experiment=smoke", "+stage=separate"]
    make_job(d, 0, ["loss.color.beta=10", *common], pos=0.50, ori=10.0)    # objective 0.5 + 0.02 * 10 = 0.7
    make_job(d, 1, ["loss.color.beta=100", *common], pos=0.30, ori=25.0)   # 0.3 + 0.5 = 0.8
    make_job(d, 2, ["loss.color.beta=1000", *common], pos=0.40, ori=5.0)   # 0.4 + 0.1 = 0.5
    make_job(d, 3, ["loss.color.beta=5000", *common], status="failed", error="fusion must be one of ['final']")
    make_job(d, 4, ["loss.color.beta=20000", *common], status="running")
    return d


def read_csv(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_ranks_jobs_and_writes_the_three_files(sweep):
    s = summarize(sweep)
    assert s.swept == ["loss.color.beta"] and s.common == ["experiment=smoke", "+stage=separate"]
    rows = read_csv(sweep / "summary.csv")
    # ranked by objective (0.5, 0.7, 0.8), then the running and the failed job
    assert [r["job"] for r in rows] == ["2", "0", "1", "4", "3"]
    assert [r["status"] for r in rows] == ["ok", "ok", "ok", "running", "failed"]
    assert [r["rank"] for r in rows] == ["1", "2", "3", "", ""]
    for r, (pos, ori) in zip(rows[:3], [(0.40, 5.0), (0.50, 10.0), (0.30, 25.0)]):
        assert float(r["objective"]) == pytest.approx(pos + 0.02 * ori)
        assert float(r["val/median_position_m"]) == pytest.approx(pos)
        assert float(r["test/color/night/median_orientation_deg"]) == pytest.approx(ori + 2)
    assert rows[0]["loss.color.beta"] == "1000"
    assert "fusion must be one of" in rows[4]["error"] and rows[4]["objective"] == ""
    md = (sweep / "summary.md").read_text()
    assert "5 jobs: 3 ok, 1 running, 1 failed" in md
    assert "- job 3 (failed): ValueError: fusion must be one of ['final']" in md
    assert "python -m reloc.train loss.color.beta=1000 experiment=smoke +stage=separate" in md
    assert "| 1 | 2 | ok | 1000 | 0.5 |" in md
    assert "test color night" in md and "2.400 m / 7.00°" in md  # job 2's night medians (0.4 + 2, 5 + 2)
    assert (sweep / "objective.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert s.best.name == "2" and s.best_command() == "python -m reloc.train loss.color.beta=1000 experiment=smoke +stage=separate"


def test_objective_option_reranks_and_checks_names(sweep, tmp_path):
    s = summarize(sweep, objective="val/median_orientation_deg=1", out=tmp_path / "o")
    assert [j.name for j in s.jobs if j.status == "ok"] == ["2", "0", "1"]  # 5 < 10 < 25 degrees
    assert [j.objective for j in s.jobs[:3]] == [5.0, 10.0, 25.0]
    s = summarize(sweep, objective="val/depth/median_position_m=1", out=tmp_path / "o")
    assert [j.name for j in s.jobs[:3]] == ["1", "2", "0"]  # positions - 0.1: 0.2 < 0.3 < 0.4
    assert not (sweep / "summary.csv").exists() and (tmp_path / "o" / "summary.csv").is_file()
    with pytest.raises(ObjectiveError, match=r"val/fused/median_position_m, which no job produced.*val/color/median_position_m"):
        summarize(sweep, objective="val/fused/median_position_m=1", out=tmp_path / "o")
    with pytest.raises(ObjectiveError, match="METRIC=WEIGHT"):
        summarize(sweep, objective="val/median_position_m", out=tmp_path / "o")


def test_partial_sweep_with_damaged_files(sweep):
    (sweep / "0" / STATUS_FILE).unlink()                                  # died before writing a status
    (sweep / "0" / "separate" / "metrics.json").unlink()
    (sweep / "1" / "separate" / "metrics.json").write_text('{"val": {"val/med')  # truncated
    (sweep / "2" / ".hydra" / "overrides.yaml").unlink()
    (sweep / "4" / STATUS_FILE).write_text('{"status": "runn')            # truncated
    s = summarize(sweep)
    by = {j.name: j for j in s.jobs}
    assert by["0"].status == "running" and "no status.json yet" in by["0"].notes
    assert by["1"].status == "ok" and by["1"].objective == pytest.approx(0.8)  # from status.json
    assert by["1"].metrics["val/median_position_m"] == pytest.approx(0.3)     # status.json's val
    assert "unreadable metrics.json (JSONDecodeError)" in by["1"].notes
    assert by["2"].status == "ok" and "no overrides.yaml" in by["2"].notes
    assert by["4"].status == "running" and "no readable status.json" in by["4"].notes
    rows = read_csv(sweep / "summary.csv")
    assert [r["job"] for r in rows] == ["2", "1", "0", "4", "3"]
    assert "unreadable metrics.json" in (sweep / "summary.md").read_text()


def test_interrupted_job_is_noted(tmp_path):
    d = tmp_path / "sweep"
    make_job(d, 0, ["model.fusion=final"], pos=0.2, ori=3.0)
    folder = make_job(d, 1, ["model.fusion=regression1"], status="running")
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    status = json.loads((folder / STATUS_FILE).read_text())
    (folder / STATUS_FILE).write_text(json.dumps({**status, "pid": dead.pid}))
    job = {j.name: j for j in summarize(d).jobs}["1"]
    assert job.status == "running" and f"process {dead.pid} is gone: the job was interrupted" in job.notes


def test_empty_and_missing_folders(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    with pytest.raises(SummaryError, match="no jobs under .*empty.*outputs/sweeps/<sweep>/<time>/<job>"):
        summarize(tmp_path / "empty")
    assert main([str(tmp_path / "empty")]) == 1
    assert "reloc.summarize: error: no jobs under" in capsys.readouterr().err
    assert not (tmp_path / "empty" / "summary.csv").exists()
    with pytest.raises(SummaryError, match="is not a folder"):
        summarize(tmp_path / "nope")
    # a single run's Hydra folder (outputs/<name>/hydra/<time>/.hydra) is not a sweep's job
    single = tmp_path / "outputs" / "default" / "hydra" / "2025-01-31_12-00-00" / ".hydra"
    single.mkdir(parents=True)
    (single / "hydra.yaml").write_text("hydra:\n  run:\n    dir: outputs/default/hydra/x\n  mode: RUN\n")
    with pytest.raises(SummaryError, match="no jobs under"):
        summarize(tmp_path / "outputs")


def test_no_finished_job(tmp_path, capsys):
    d = tmp_path / "sweep"
    make_job(d, 0, ["model.fusion=bogus"], status="failed", error="fusion must be one of ['final', 'regression1']")
    make_job(d, 1, ["model.fusion=final"], status="running")
    assert main([str(d)]) == 1
    err = capsys.readouterr().err
    assert "no job under" in err and "has finished yet (1 running, 1 failed)" in err
    md = (d / "summary.md").read_text()
    assert "No job has finished yet." in md and "fusion must be one of" in md
    assert not (d / "objective.png").exists()


def test_cli_prints_the_best_command_and_reads_optuna_results(sweep, capsys):
    (sweep / "optimization_results.yaml").write_text(yaml.safe_dump(
        {"name": "optuna", "best_params": {"loss.color.beta": 1000}, "best_value": 0.5}))
    assert main([str(sweep)]) == 0
    out = capsys.readouterr().out
    assert "best (job 2, objective 0.5):\n  python -m reloc.train loss.color.beta=1000 experiment=smoke +stage=separate" in out
    md = (sweep / "summary.md").read_text()
    assert "## Optuna (optimization_results.yaml)" in md and "best value 0.5 with `loss.color.beta=1000`" in md


def test_several_sweeps_under_one_folder(sweep):
    other = sweep.parent / "2025-02-01_09-00-00"
    make_job(other, 0, ["loss.color.beta=50", "experiment=smoke", "+stage=separate"], pos=0.1, ori=1.0)
    s = summarize(sweep.parent)
    assert s.best.name == "2025-02-01_09-00-00/0" and len(s.jobs) == 6


def test_objective_figure_axes(tmp_path):
    d = tmp_path / "sweep"
    for i, (beta, fusion, pos) in enumerate([(10, "final", 0.5), (100, "regression1", 0.3), (1000, "regression2", 0.4)]):
        make_job(d, i, [f"loss.color.beta={beta}", f"model.fusion={fusion}", f"seed={i + 1}"], pos=pos, ori=2.0)
    make_job(d, 3, ["loss.color.beta=10000", "model.fusion=final", "seed=4"], status="failed")
    s = summarize(d)
    assert s.swept == ["loss.color.beta", "model.fusion", "seed"]
    fig = objective_figure(s)
    beta, fusion, seed = fig.axes
    assert beta.get_xscale() == "log"           # 10, 100, 1000: evenly spread in log space
    assert seed.get_xscale() == "linear"        # 1, 2, 3, 4
    assert [t.get_text() for t in fusion.get_xticklabels()] == ["final", "regression1", "regression2"]
    best = next(c for c in beta.collections if len(c.get_offsets()) == 3)
    assert sorted(best.get_offsets()[:, 1].tolist()) == pytest.approx([0.34, 0.44, 0.54])
    crosses = next(c for c in beta.collections if len(c.get_offsets()) == 1)
    assert crosses.get_offsets()[0, 0] == 10000  # the failed job, at its beta


def test_close_log_ticks_do_not_overlap(tmp_path):
    # an Optuna sweep's values within a decade: each is labelled unless it is too close to the one before
    d = tmp_path / "sweep"
    for i, beta in enumerate([94.4, 102.0, 183.0, 244.0]):
        make_job(d, i, [f"loss.color.beta={beta}", f"loss.depth.beta={beta * 3}"], pos=0.5 - 0.01 * i, ori=2.0)
    fig = objective_figure(summarize(d), {"loss.color.beta"})  # searched on a log scale (as Optuna's log=true)
    color = fig.axes[0]
    assert color.get_xscale() == "log"
    assert color.get_xticks().tolist() == pytest.approx([94.4, 183.0, 244.0])  # 102 would print over 94.4
    assert [t.get_text() for t in color.get_xticklabels()] == ["94.4", "183", "244"]
