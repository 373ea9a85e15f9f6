"""How far each test frame is from the training frames: the error a lookup of the nearest training pose
would make if it always found it (a reference for what pose regression on a dataset can be expected to do).

    python benchmarks/pose_coverage.py [--root SCENE] [--kind 7scenes|tum] [--split test] [--time-blocks] [--out FILE]
    python benchmarks/pose_coverage.py --quick [--out /tmp/bench.md]   # the small rendered benchmark: seconds

Without --root it uses the default rendered benchmark (generated if needed; ``--quick``: the smoke
experiment's small one, and every ``--every``-th (4th) test frame). For every frame of the split,
per condition: the median distance to the nearest training position, the median angle to the nearest
training orientation, and the median errors of the single training pose that minimises
``metres + 0.02 x degrees`` (the sweep objective's weighting); plus the error of predicting the mean
training pose everywhere (the baseline the other columns compare against: what a regressor that learnt
nothing but the mean pose scores). Prints the machine line and a Markdown table; ``--out FILE`` writes it into
``FILE`` as the ``## Pose coverage`` section.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

if str(Path(__file__).resolve().parent) not in sys.path:  # common.py, also when loaded by file location
    sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import command_line, print_header, rendered_root, write_section  # noqa: E402

from reloc.data.readers import TUM_TIME_BLOCKS, build_dataset  # noqa: E402
from reloc.common.geometry import mean_pose, pose_errors  # noqa: E402

SECTION = "## Pose coverage"
BASELINE = "the mean training pose predicted for every frame (last column)"


def poses(ds) -> torch.Tensor:
    return torch.tensor(np.stack([f.pose for f in ds.frames]), dtype=torch.float64)


def coverage(train: torch.Tensor, test: torch.Tensor) -> dict[str, torch.Tensor]:
    """Per test frame: nearest position (m), nearest orientation (deg), and the best single pose's errors."""
    near_p, near_o, best_p, best_o = [], [], [], []
    for q in test:
        p, o = pose_errors(train, q.expand_as(train))
        near_p.append(p.min())
        near_o.append(o.min())
        i = int((p + 0.02 * o).argmin())
        best_p.append(p[i])
        best_o.append(o[i])
    return {k: torch.stack(v) for k, v in
            (("near_p", near_p), ("near_o", near_o), ("best_p", best_p), ("best_o", best_o))}


def run(args: argparse.Namespace) -> dict:
    """Per condition: frames, median nearest position / orientation, best single pose, mean pose errors."""
    root = args.root if args.root is not None else rendered_root(small=args.quick)
    kw = {"time_blocks": dict(TUM_TIME_BLOCKS)} if args.time_blocks else {}
    train_ds = build_dataset(args.kind, root, "train", **kw)
    test_ds = build_dataset(args.kind, root, args.split, **kw)
    every = max(1, args.every or 1)
    P, Q = poses(train_ds), poses(test_ds)[::every]
    c = coverage(P, Q)
    mean, _, _ = mean_pose(P)
    mp, mo = pose_errors(mean.expand_as(Q), Q)
    conds = np.array([f.condition for f in test_ds.frames])[::every]
    rows = []
    for cond in sorted(set(conds)):
        idx = torch.from_numpy(np.flatnonzero(conds == cond))
        rows.append({"condition": str(cond), "frames": len(idx),
                     "near_p": float(c["near_p"][idx].median()), "near_o": float(c["near_o"][idx].median()),
                     "best_p": float(c["best_p"][idx].median()), "best_o": float(c["best_o"][idx].median()),
                     "mean_p": float(mp[idx].median()), "mean_o": float(mo[idx].median())})
    return {"root": str(root), "train_frames": len(P), "test_frames": len(Q), "split": args.split, "every": every,
            "rows": rows}


def table(result: dict) -> str:
    lines = ["| condition | frames | nearest training position | nearest training orientation | "
             "best single training pose (m + 0.02 deg) | mean training pose (baseline) |", "|---|---|---|---|---|---|"]
    for r in result["rows"]:
        lines.append(f"| {r['condition']} | {r['frames']} | {r['near_p']:.3f} m | {r['near_o']:.1f}° | "
                     f"{r['best_p']:.3f} m / {r['best_o']:.1f}° | {r['mean_p']:.3f} m / {r['mean_o']:.1f}° |")
    return "\n".join(lines)


def describe(body: str, result: dict) -> str:
    sub = f" (one in {result['every']})" if result["every"] > 1 else ""
    return (f"`{result['root']}`: {result['train_frames']} training frames, {result['test_frames']} "
            f"{result['split']} frames{sub}. Medians per condition; the baseline is {BASELINE}.\n\n{body}\n")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", help="a 7-Scenes-layout scene or TUM folder (default: the rendered benchmark)")
    ap.add_argument("--kind", default="7scenes", choices=["7scenes", "tum"])
    ap.add_argument("--split", default="test")
    ap.add_argument("--time-blocks", action="store_true", help="TUM: the default time-block split (data=tum_blocks)")
    ap.add_argument("--every", type=int, default=None, help="use every n-th frame of the split (default 1; --quick 4)")
    ap.add_argument("--quick", action="store_true", help="the small rendered benchmark, every 4th test frame")
    ap.add_argument("--out", type=Path, default=None, help="write the table into this Markdown file's section")
    args = ap.parse_args(argv)
    if args.every is None:
        args.every = 4 if args.quick else 1
    return args


def main(argv: list[str] | None = None) -> str:
    args = parse_args(argv)
    print_header("Pose coverage", BASELINE)
    result = run(args)
    body = table(result)
    print(describe(body, result))
    if args.out is not None:
        write_section(args.out, SECTION, describe(body, result), command_line("pose_coverage.py", argv))
    return body


if __name__ == "__main__":
    main()
