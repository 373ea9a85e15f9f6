"""How far each test frame is from the training frames: the error a lookup of the nearest training pose
would make if it always found it (a reference for what pose regression on a dataset can be expected to do).

    python benchmarks/pose_coverage.py [--root SCENE] [--kind 7scenes|tum] [--split test] [--time-blocks]

Without --root it uses the default rendered benchmark (generated if needed). For every frame of the split,
per condition: the median distance to the nearest training position, the median angle to the nearest
training orientation, and the median errors of the single training pose that minimises
``metres + 0.02 x degrees`` (the sweep objective's weighting); plus the error of predicting the mean
training pose everywhere. Prints a Markdown table.
"""

from __future__ import annotations

import argparse
import platform
from datetime import date

import numpy as np
import torch

from reloc.data.readers import TUM_TIME_BLOCKS, build_dataset
from reloc.geometry import mean_pose, pose_errors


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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", help="a 7-Scenes-layout scene or TUM folder (default: the rendered benchmark)")
    ap.add_argument("--kind", default="7scenes", choices=["7scenes", "tum"])
    ap.add_argument("--split", default="test")
    ap.add_argument("--time-blocks", action="store_true", help="TUM: the default time-block split (data=tum_blocks)")
    args = ap.parse_args()
    root = args.root
    if root is None:
        from omegaconf import OmegaConf

        from reloc.data.synth import ensure_benchmark
        from reloc.paths import CONF_DIR

        root = ensure_benchmark(OmegaConf.load(CONF_DIR / "synth" / "default.yaml"))
    kw = {"time_blocks": dict(TUM_TIME_BLOCKS)} if args.time_blocks else {}
    train_ds = build_dataset(args.kind, root, "train", **kw)
    test_ds = build_dataset(args.kind, root, args.split, **kw)
    P, Q = poses(train_ds), poses(test_ds)
    c = coverage(P, Q)
    mean, _, _ = mean_pose(P)
    mp, mo = pose_errors(mean.expand_as(Q), Q)
    conds = np.array([f.condition for f in test_ds.frames])
    print(f"Machine: {platform.processor() or platform.machine()}; {date.today()}; {root}: "
          f"{len(P)} training frames, {len(Q)} {args.split} frames\n")
    print("| condition | frames | nearest training position | nearest training orientation | "
          "best single training pose (m + 0.02 deg) | mean training pose |")
    print("|---|---|---|---|---|---|")
    for cond in sorted(set(conds)):
        idx = torch.from_numpy(np.flatnonzero(conds == cond))
        print(f"| {cond} | {len(idx)} | {c['near_p'][idx].median():.3f} m | {c['near_o'][idx].median():.1f}° | "
              f"{c['best_p'][idx].median():.3f} m / {c['best_o'][idx].median():.1f}° | "
              f"{mp[idx].median():.3f} m / {mo[idx].median():.1f}° |")


if __name__ == "__main__":
    main()
