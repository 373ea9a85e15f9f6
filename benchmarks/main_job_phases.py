"""Where the main job's time goes: ``python -m reloc.train`` run once, its phases read back from its stages'
``metrics.json`` (``phases``: :meth:`reloc.experiment.runner.Runner.stage_phases`) as one table.

    python benchmarks/main_job_phases.py [--out docs/benchmarks.md] [--cache DIR] [--output-root DIR] [OVERRIDE ...]
    python benchmarks/main_job_phases.py --quick [--out /tmp/bench.md]   # experiment=smoke with its baseline: a minute

The job runs as a subprocess of this interpreter (``python -m reloc.train paths.output_root=ROOT OVERRIDE ...``) in
a fresh output folder (``--output-root``, default a temporary folder removed afterwards), so every stage trains;
``--cache DIR`` is its ``RELOC_CACHE`` (an empty folder: it renders the benchmark and caches the frames as a fresh
clone does; default: the cache this shell uses, where the benchmark is usually rendered already). ``--quick`` adds
``experiment=smoke baseline=posenet_rgb`` before the overrides.

Rows, in the order they ran: the data phases of the job (rendering the benchmark, or finding it rendered; reading
and caching the frames; encoding the depth), then each stage's frozen stream features (stage two), training (``fit``
less its validation), validation (the passes inside ``fit``), test evaluation and the rest (set-up and files), and
last the start-up and what ran between the stages (interpreter, imports, config: the job's wall time less its
phases). Each with its seconds and
its share of the job's wall time, measured here around the subprocess. Prints the machine line and a Markdown table;
``--out FILE`` also writes it into ``FILE`` as the ``## Main job phases`` section (replacing that section if there
is one, else appended), with the command, the machine line (:func:`common.machine`) and the date.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

if str(Path(__file__).resolve().parent) not in sys.path:  # common.py, also when loaded by file location
    sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import command_line, print_header, write_section  # noqa: E402

from reloc.experiment.layout import ExperimentLayout  # noqa: E402
from reloc.experiment.registry import PIPELINE  # noqa: E402
from reloc.experiment.summary import phase_rows  # noqa: E402

SECTION = "## Main job phases"
BASELINE = "none: the phases of one run (compare two runs' tables, e.g. before and after a change, on one machine)"
QUICK_OVERRIDES = ["experiment=smoke", "baseline=posenet_rgb"]


def job_config(overrides: list[str]):
    """The composed ``reloc.train`` config of ``overrides`` (its experiment folder and baseline)."""
    from hydra import compose, initialize_config_dir

    from reloc.common.paths import CONF_DIR

    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return compose("train", overrides=overrides)


def stage_results(exp_dir: Path, baseline: str | None) -> dict[str, dict]:
    """The ``metrics.json`` of every stage the job wrote in ``exp_dir``, by stage (``baseline`` for the baseline's),
    in the order the job runs them."""
    layout = ExperimentLayout(exp_dir)
    results = {}
    for stage in (*PIPELINE, "single"):
        path = layout.metrics_json(stage)
        if path.is_file():
            results[stage] = json.loads(path.read_text())
    if baseline:
        path = ExperimentLayout(layout.baseline_dir(baseline)).metrics_json("single")
        if path.is_file():
            results["baseline"] = {**json.loads(path.read_text()), "baseline": baseline}
    if not results:
        raise SystemExit(f"{exp_dir}: the job wrote no stage's metrics.json")
    missing = [s for s, r in results.items() if "phases" not in r]
    if missing:
        raise SystemExit(f"{exp_dir}: the metrics.json of {', '.join(missing)} hold no 'phases' (written by an older "
                         "reloc?)")
    return results


def run_job(overrides: list[str], output_root: Path, cache: Path | None) -> tuple[float, dict[str, dict]]:
    """Run the job (see the module docstring); ``(its wall seconds, its stages' metrics.json)``."""
    overrides = [f"paths.output_root={output_root}", *overrides]
    cfg = job_config(overrides)  # a bad override stops here, before anything runs
    env = dict(os.environ)
    if cache is not None:
        env["RELOC_CACHE"] = str(cache)
    cmd = [sys.executable, "-m", "reloc.train", *overrides]
    print("running: " + " ".join(shlex.quote(c) for c in cmd), file=sys.stderr, flush=True)
    t0 = time.perf_counter()
    res = subprocess.run(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    wall = time.perf_counter() - t0
    if res.returncode != 0:
        raise SystemExit(f"the job failed (exit status {res.returncode}); its last output:\n{res.stdout[-4000:]}")
    return wall, stage_results(Path(cfg.paths.exp_dir), cfg.get("baseline"))


def table(wall: float, results: dict[str, dict]) -> str:
    """The Markdown table of the job's phases and their shares of its wall time (see the module docstring)."""
    rows = phase_rows(results)
    rows.append(("start-up and between the stages (interpreter, imports, config)",
                 max(0.0, wall - sum(s for _, s in rows))))
    lines = ["| phase | seconds | share |", "|---|---:|---:|"]
    lines += [f"| {what} | {s:.1f} | {100 * s / wall:.0f}% |" for what, s in rows]
    lines.append(f"| **the job (wall time)** | **{wall:.1f}** | 100% |")
    return "\n".join(lines)


def describe(body: str, args: argparse.Namespace, overrides: list[str]) -> str:
    shown = " ".join(overrides) if overrides else "(none: the main job)"
    cache = f"`RELOC_CACHE={args.cache}`" if args.cache else "the shell's cache"
    return (f"`python -m reloc.train` with overrides {shown}, in a fresh output folder (every stage trains), "
            f"with {cache}. The seconds are the job's own (`phases` of each stage's `metrics.json`), the shares of "
            f"its wall time measured around it; the data phases are shown once for the job.\n\n{body}")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("overrides", nargs="*", help="Hydra overrides of the job (e.g. seed=1 data.batch_size=32)")
    ap.add_argument("--quick", action="store_true", help="experiment=smoke with its baseline: the job in a minute")
    ap.add_argument("--cache", type=Path, default=None,
                    help="RELOC_CACHE of the job (an empty folder: rendering and frame caching included)")
    ap.add_argument("--output-root", type=Path, default=None,
                    help="where the job writes (a folder without this experiment; default: a temporary one)")
    ap.add_argument("--out", type=Path, default=None, help="write the table into this Markdown file's phases section")
    args = ap.parse_args(argv)
    bad = [o for o in args.overrides if "=" not in o or o.startswith("paths.output_root=")]
    if bad:
        ap.error(f"overrides are key=value (not paths.output_root: use --output-root), got {' '.join(bad)}")
    return args


def main(argv: list[str] | None = None) -> str:
    args = parse_args(argv)
    overrides = (QUICK_OVERRIDES if args.quick else []) + list(args.overrides)
    print_header("Main job phases", BASELINE)
    root = args.output_root or Path(tempfile.mkdtemp(prefix="reloc-phases-"))
    try:
        wall, results = run_job(overrides, root.resolve(), args.cache)
    finally:
        if args.output_root is None:
            shutil.rmtree(root, ignore_errors=True)
    body = table(wall, results)
    print(body)
    if args.out is not None:
        write_section(args.out, SECTION, describe(body, args, overrides), command_line("main_job_phases.py", argv))
    return body


__all__ = ["main", "run_job", "stage_results", "table"]

if __name__ == "__main__":
    main()
