"""The main job's test medians over several runs (seeds) as a Markdown table, from their ``metrics.json``.

    python benchmarks/seed_table.py outputs/default outputs/seed1 outputs/seed2

Each argument is an experiment folder of ``python -m reloc.train +stage=finetune_all`` (its stages and the
same-budget PoseNet baseline). One folder: the medians; several: mean ± standard deviation over them.
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

ROWS = (("colour stream (stage 1)", "separate", "color"), ("depth stream (stage 1, MND)", "separate", "depth"),
        ("dual-stream, stage 2", "finetune_fc", "fused"), ("dual-stream, stage 3 (final)", "finetune_all", "fused"),
        ("PoseNet RGB, same backbone and budget", "baseline-posenet_rgb/single", "pose"))
CONDITIONS = ("normal", "fast", "dynamic", "night", "all")  # the rendered benchmark's, in this order; others after


def conditions(tests: list[dict]) -> list[str]:
    """The test conditions every run has (a TUM or 7-Scenes run has its own): :data:`CONDITIONS` first."""
    common = set.intersection(*(set(t) for t in tests))
    return [c for c in CONDITIONS if c in common] + sorted(common - set(CONDITIONS))


def load_test(run: Path, stage: str, head: str) -> dict:
    """The test medians of ``head`` in ``run/stage/metrics.json``; a clear error naming the file otherwise."""
    path = run / stage / "metrics.json"
    if not path.is_file():
        raise SystemExit(f"{path}: no such file (expected an experiment folder of `python -m reloc.train "
                         "+stage=finetune_all` with its PoseNet baseline)")
    test = json.loads(path.read_text()).get("test", {})
    if head not in test:
        raise SystemExit(f"{path}: no test medians of the {head!r} head (test: {sorted(test)}); was the stage "
                         "evaluated (evaluate_at_end)?")
    return test[head]


def cell(pairs: list[tuple[float, float]]) -> str:
    pos, ori = zip(*pairs)
    if len(pairs) == 1:
        return f"{pos[0]:.3f} / {ori[0]:.2f}°"
    return (f"{statistics.mean(pos):.3f} ± {statistics.stdev(pos):.3f} / "
            f"{statistics.mean(ori):.1f} ± {statistics.stdev(ori):.1f}°")


def table(runs: list[Path]) -> str:
    rows = [(label, [load_test(run, stage, head) for run in runs]) for label, stage, head in ROWS]
    columns = conditions([t for _, tests in rows for t in tests])
    lines = ["| network | " + " | ".join(columns) + " |", "|---" * (len(columns) + 1) + "|"]
    for label, tests in rows:
        cells = [cell([(t[c]["median_position_m"], t[c]["median_orientation_deg"]) for t in tests]) for c in columns]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", type=Path, help="experiment folders (one per seed)")
    print(table(ap.parse_args().runs))
