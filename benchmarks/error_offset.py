"""How much of a network's position error is one offset shared by a whole test sequence.

    python benchmarks/error_offset.py outputs/default/finetune_all/eval-test/predictions.csv [more CSVs]

For each predictions CSV (``reloc.evaluate`` / the main job's ``eval-test/predictions*.csv``) and each condition:
the median position error; the length of the mean error vector (the offset shared by the condition's frames:
a regressor that pulls every prediction towards the training poses' mean has a large one); the median error
once that offset is taken away; and the spread of the predicted positions against that of the true ones (below 1:
the predictions are shrunk towards a mean). Markdown on stdout.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from reloc.scoring.predictions import load_predictions


def rows(csv: Path) -> list[str]:
    p = load_predictions(csv)
    pred = np.stack([p["pred_x"], p["pred_y"], p["pred_z"]], 1)
    gt = np.stack([p["gt_x"], p["gt_y"], p["gt_z"]], 1)
    out = []
    for cond in sorted(set(p["condition"])):
        m = p["condition"] == cond
        err = pred[m] - gt[m]
        offset = err.mean(0)
        spread = np.sqrt(np.trace(np.cov(pred[m].T)) / np.trace(np.cov(gt[m].T)))
        out.append(f"| {csv.parent.parent.name}/{csv.name} | {cond} | {np.median(np.linalg.norm(err, axis=1)):.3f} | "
                   f"{np.linalg.norm(offset):.3f} ({', '.join(f'{v:+.2f}' for v in offset)}) | "
                   f"{np.median(np.linalg.norm(err - offset, axis=1)):.3f} | {spread:.2f} |")
    return out


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("csvs", nargs="+", type=Path, help="predictions CSVs")
    print("| predictions | condition | median position error (m) | mean error vector: length (x, y, z) (m) | "
          "median error without it (m) | predicted / true spread |")
    print("|---|---|---|---|---|---|")
    for csv in ap.parse_args().csvs:
        print("\n".join(rows(csv)))
