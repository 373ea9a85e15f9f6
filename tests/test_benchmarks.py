"""benchmarks/: every script's --quick run writes its own Markdown section; gpu_check's CPU dry run and its
no-GPU exit. Subprocesses of this interpreter in the repository root, one torch thread each; no timings are
asserted (the machine is shared), only that the scripts run and say where and how they were measured."""

from __future__ import annotations

import importlib.util
import json
import os
import shlex
import subprocess
import sys
from datetime import date
from pathlib import Path

import pytest
import torch

pytestmark = pytest.mark.xdist_group("benchmarks")

REPO = Path(__file__).resolve().parents[1]
BENCH = REPO / "benchmarks"


# like test_train's smoke test: rendering needs moderngl (an EGL context is not made here: doing that in the
# test process made a later torch import crash)
needs_render = pytest.mark.skipif(importlib.util.find_spec("moderngl") is None,
                                  reason="renders the small benchmark: needs moderngl (EGL)")


def run(script: str, *args: str, timeout: int = 300) -> subprocess.CompletedProcess:
    # RELOC_CACHE as the test has it (conftest: the test's own folder), so the small benchmark renders there
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, str(BENCH / script), *args], cwd=REPO, env=env, capture_output=True,
                          text=True, timeout=timeout)


SCRIPTS = [
    pytest.param("latency.py", "## Inference latency", id="latency"),
    pytest.param("train_throughput.py", "## Training throughput", id="train_throughput"),
    pytest.param("data_pipeline.py", "## Data pipeline", id="data_pipeline", marks=needs_render),
    pytest.param("pose_coverage.py", "## Pose coverage", id="pose_coverage", marks=needs_render),
    pytest.param("step_profile.py", "## Training step split", id="step_profile", marks=needs_render),
    pytest.param("main_job_phases.py", "## Main job phases", id="main_job_phases", marks=needs_render),
]


@pytest.mark.parametrize("script, heading", SCRIPTS)
def test_quick_run_writes_its_section(tmp_path, script, heading):
    out = tmp_path / "bench.md"
    out.write_text("# Benchmarks\n\n## Something else\n\nkept\n")
    res = run(script, "--quick", "--out", str(out))
    assert res.returncode == 0, res.stderr[-3000:]
    assert "Machine: " in res.stdout and "Baseline: " in res.stdout
    text = out.read_text()
    assert text.startswith("# Benchmarks\n\n## Something else\n\nkept\n")  # the rest of the file is kept
    assert text.count(heading + "\n") == 1
    part = text[text.index(heading + "\n"):]
    assert "**Machine:** " in part and f"torch {torch.__version__}" in part and "Date: " in part
    assert f"python benchmarks/{script} --quick --out {shlex.quote(str(out))}" in part
    assert "\n| " in part  # the table
    if script == "latency.py":  # every backend's cell is "median / p90" in milliseconds, the frame rate named
        import re

        (row,) = [ln for ln in part.splitlines() if ln.startswith("| 32 (37) | cpu |")]
        cells = [c.strip() for c in row.strip("|").split("|")]
        for c in cells[2:6]:
            med, p90 = (float(v) for v in re.fullmatch(r"([\d.]+) / ([\d.]+)", c).groups())
            assert 0 < med <= p90
        assert re.fullmatch(r"[\d.]+ \((eager|torchscript|onnx)\)", cells[6])
    if script == "main_job_phases.py":  # every stage's phases and the baseline's, adding up to the job's wall time
        rows = [[c.strip() for c in ln.strip("|").split("|")] for ln in part.splitlines() if ln.startswith("| ")][1:]
        names = [r[0] for r in rows]
        assert names[0] == "rendering the benchmark"  # the test's own empty cache
        for stage in ("stage 1 (separate)", "stage 2 (finetune_fc)", "stage 3 (finetune_all)", "baseline posenet_rgb"):
            assert f"{stage}: training" in names and f"{stage}: test evaluation" in names
        assert "stage 2 (finetune_fc): frozen stream features" in names
        assert names[-1] == "**the job (wall time)**"
        seconds = [float(r[1].strip("*")) for r in rows]
        assert all(s >= 0 for s in seconds) and sum(seconds[:-1]) == pytest.approx(seconds[-1], abs=0.05 * len(rows))
    if script == "step_profile.py":  # both pipelines, each step's parts adding up to the step
        rows = [ln for ln in part.splitlines() if ln.startswith("| rendered")]
        assert [r.split("|")[2].strip() for r in rows] == ["cached (encode once)", "every batch (baseline)"]
        for r in rows:
            vals = [float(v) for v in r.split("|")[3:10]]
            assert abs(sum(vals[:6]) - vals[6]) < 0.2 and min(vals[:5]) > 0


def test_write_section_replaces_or_appends(tmp_path):
    spec = importlib.util.spec_from_file_location("bench_common", BENCH / "common.py")
    common = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(common)
    doc = tmp_path / "doc.md"
    common.write_section(doc, "Results", "| a |\n|---|\n| 1 |", "python benchmarks/x.py --quick")
    first = doc.read_text()
    assert first.startswith("## Results\n\n```bash\npython benchmarks/x.py --quick\n```\n\n**Machine:** ")
    assert first.endswith("| a |\n|---|\n| 1 |\n") and f"Date: {date.today().isoformat()}." in first
    doc.write_text("# T\n\n" + first + "\n## Next\n\nkept\n")
    common.write_section(doc, "## Results", "new body", "cmd")
    text = doc.read_text()
    assert text.count("## Results") == 1 and "| 1 |" not in text and "new body\n\n## Next\n\nkept\n" in text
    assert text.startswith("# T\n\n## Results\n")
    common.write_section(doc, "Other", "more", "cmd2")  # appended at the end
    assert doc.read_text().rstrip().endswith("## Other\n\n```bash\ncmd2\n```\n\n**Machine:** "
                                             f"{common.machine()}. Date: {date.today().isoformat()}.\n\nmore")
    assert common.parse_crop("96x128") == (96, 128) and common.parse_crop("224") == (224, 224)
    assert [common.short_side_for(c) for c in ((112, 112), (224, 224), (96, 128))] == [128, 256, 112]
    p50, p90 = common.time_calls(lambda: sum(range(100)), 5, 1, "cpu")
    assert 0 <= p50 <= p90


@needs_render
def test_gpu_check_cpu_dry_run(tmp_path):
    out = tmp_path / "check"
    res = run("gpu_check.py", "--cpu-dry-run", "--out", str(out), timeout=600)
    report = json.loads((out / "gpu_check.json").read_text())
    assert res.returncode == 0, (res.stderr[-3000:], {k: s.get("error") for k, s in report["steps"].items()})
    assert report["dry_run"] is True and report["ok"] is True
    assert list(report["steps"]) == ["smoke", "throughput", "latency", "data"]
    assert {name: s["status"] for name, s in report["steps"].items()} == dict.fromkeys(report["steps"], "ok")
    assert all(s["wall_s"] > 0 for s in report["steps"].values())
    smoke = report["steps"]["smoke"]["result"]
    assert (out / "smoke" / "smoke" / "finetune_all" / "metrics.json").is_file() and smoke["numbers"] > 0
    assert {r["precision"] for r in report["steps"]["throughput"]["result"]["rows"]} == {"32", "bf16"}
    md = (out / "gpu_check.md").read_text()
    assert md.startswith("# GPU check") and "**Machine:** " in md and "gpu_check.py --cpu-dry-run" in md
    assert "Date: " in md


@pytest.mark.skipif(torch.cuda.is_available(), reason="there is a GPU here")
def test_gpu_check_without_a_gpu_exits_2(tmp_path):
    res = run("gpu_check.py", "--out", str(tmp_path / "check"), timeout=120)
    assert res.returncode == 2
    assert len(res.stderr.strip().splitlines()) == 1 and "--cpu-dry-run" in res.stderr
    assert not (tmp_path / "check").exists()


def test_seed_table_averages_the_conditions_every_run_has(tmp_path):
    """benchmarks/seed_table.py: mean ± standard deviation over runs, for the conditions the runs share (a TUM run
    has only normal and all), and a clear error naming a missing metrics.json."""
    spec = importlib.util.spec_from_file_location("bench_seed_table", BENCH / "seed_table.py")
    seed_table = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(seed_table)
    runs = []
    for i, (pos, ori) in enumerate(((0.1, 2.0), (0.3, 4.0))):
        run = tmp_path / f"seed{i}"
        m = {c: {"median_position_m": pos, "median_orientation_deg": ori} for c in ("normal", "all")}
        heads: dict[str, dict] = {}
        for _, stage, head in seed_table.ROWS:  # stage one holds two heads (colour and depth)
            heads.setdefault(stage, {})[head] = m
        for stage, test in heads.items():
            (run / stage).mkdir(parents=True)
            (run / stage / "metrics.json").write_text(json.dumps({"test": test}))
        runs.append(run)
    lines = seed_table.table(runs).splitlines()
    assert lines[0] == "| network | normal | all |"
    assert lines[2] == "| colour stream (stage 1) | 0.200 ± 0.141 / 3.0 ± 1.4° | 0.200 ± 0.141 / 3.0 ± 1.4° |"
    assert seed_table.table(runs[:1]).splitlines()[2].endswith("| 0.100 / 2.00° |")
    with pytest.raises(SystemExit, match=r"nope/separate/metrics\.json: no such file"):
        seed_table.table([tmp_path / "nope"])


def test_refine_bench_quick_registers_the_analytic_room_and_times_the_relocalizer():
    """refine_bench on the tests' furnished room: both coarse-level settings bring the four held-out views from
    0.25 m / 12 degrees to within 5 cm / 5 degrees, and the rate table has the network alone and with refinement."""
    res = run("refine_bench.py", "--quick")
    assert res.returncode == 0, res.stderr[-3000:]
    rows = {ln.split("|")[1].strip(): [c.strip() for c in ln.strip().strip("|").split("|")]
            for ln in res.stdout.splitlines() if ln.startswith("| ")}
    for name in ("small_gicp", "small_gicp, VGICP coarse levels"):
        assert rows[name][1] == "100.0%" and rows[name][4] == "100.0%"  # from the starts; kept from the truth
    (alone,) = [v for k, v in rows.items() if k.startswith("network alone")]
    (both,) = [v for k, v in rows.items() if k.startswith("network + refinement")]
    assert 0 < float(alone[1]) < float(both[1])  # milliseconds: refinement adds to the network's time
