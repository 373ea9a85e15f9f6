"""The files an evaluation writes, declared once: the columns of ``predictions*.csv`` and their reader.

``predictions.csv`` (one per head: ``predictions-<head>.csv``): one row per frame, :data:`PREDICTION_COLUMNS`,
then the Bayesian model's :data:`OPTIONAL_PREDICTION_COLUMNS`, then the dual-stream activation columns
(:data:`ACTIVATION_COLUMNS`). Written by :func:`reloc.scoring.scorer.predictions_csv`; read by
:func:`load_predictions` (the reports, the notebook, the tests).
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

__all__ = ["ACTIVATION_COLUMNS", "OPTIONAL_PREDICTION_COLUMNS", "POSE_FIELDS", "PREDICTION_COLUMNS", "TEXT_COLUMNS",
           "load_predictions"]

#: a pose's fields, in the order of every pose array and file (position, then the quaternion w x y z)
POSE_FIELDS = ("x", "y", "z", "qw", "qx", "qy", "qz")
#: the columns of a frame's label, read as text
TEXT_COLUMNS = ("path", "sequence", "condition")
#: the columns ``predictions.csv`` must have
PREDICTION_COLUMNS = (*TEXT_COLUMNS, *(f"gt_{f}" for f in POSE_FIELDS), *(f"pred_{f}" for f in POSE_FIELDS),
                      "position_error_m", "orientation_error_deg")
#: columns read as numbers when present (the Bayesian model's uncertainties)
OPTIONAL_PREDICTION_COLUMNS = ("position_std_m", "orientation_std_deg")
#: activation statistics: key in metrics.json / the activation figure → CSV column
ACTIVATION_COLUMNS = {
    "colour (concat)": "activation_colour_concat",
    "depth (concat)": "activation_depth_concat",
    "fused": "activation_fused",
}


def load_predictions(csv_path: str | Path) -> dict[str, np.ndarray]:
    """Read the evaluation's ``predictions.csv`` into arrays, one per column.

    ``path``, ``sequence`` and ``condition`` are string arrays; every other column is float64 (an empty cell
    is NaN), except an unknown column that is not numeric, which stays a string array. Convenience keys are
    added: ``gt_xyz`` / ``pred_xyz`` (N, 3) and ``gt_quat`` / ``pred_quat`` (N, 4, w x y z). A missing
    required column (:data:`PREDICTION_COLUMNS`), an unparsable number or a ragged row raise ValueError
    naming the file (and the column / line).
    """
    csv_path = Path(csv_path)
    with open(csv_path, newline="", encoding="utf-8-sig") as f:
        reader = csv.reader(f)
        header = next(reader, None)
        if header is None:
            raise ValueError(f"{csv_path}: empty file, expected a header with columns {', '.join(PREDICTION_COLUMNS)}")
        header = [h.strip() for h in header]
        missing = [c for c in PREDICTION_COLUMNS if c not in header]
        if missing:
            raise ValueError(f"{csv_path}: missing column(s) {', '.join(repr(c) for c in missing)}")
        dupes = sorted({h for h in header if header.count(h) > 1})
        if dupes:
            raise ValueError(f"{csv_path}: duplicate column(s) {', '.join(repr(c) for c in dupes)}")
        cols: list[list[str]] = [[] for _ in header]
        lines: list[int] = []  # the file line of each row, for error messages
        for row in reader:
            if not row:
                continue  # a blank line
            if len(row) != len(header):
                raise ValueError(f"{csv_path}, line {reader.line_num}: {len(row)} fields but {len(header)} columns")
            lines.append(reader.line_num)
            for c, value in zip(cols, row):
                c.append(value)

    out: dict[str, np.ndarray] = {}
    for name, values in zip(header, cols):
        if name in TEXT_COLUMNS:
            out[name] = np.array(values, dtype=str)
            continue
        required = name in PREDICTION_COLUMNS or name in OPTIONAL_PREDICTION_COLUMNS
        try:
            out[name] = np.array([float(v) if v.strip() else np.nan for v in values], dtype=np.float64)
        except ValueError:
            if not required:
                out[name] = np.array(values, dtype=str)
                continue
            bad = next(i for i, v in enumerate(values) if v.strip() and not _is_float(v))
            raise ValueError(
                f"{csv_path}, line {lines[bad]}: column {name!r} has a non-numeric value {values[bad]!r}"
            ) from None
    out["gt_xyz"] = np.stack([out["gt_x"], out["gt_y"], out["gt_z"]], axis=1).reshape(-1, 3)
    out["pred_xyz"] = np.stack([out["pred_x"], out["pred_y"], out["pred_z"]], axis=1).reshape(-1, 3)
    out["gt_quat"] = np.stack([out[f"gt_q{a}"] for a in "wxyz"], axis=1).reshape(-1, 4)
    out["pred_quat"] = np.stack([out[f"pred_q{a}"] for a in "wxyz"], axis=1).reshape(-1, 4)
    return out


def _is_float(v: str) -> bool:
    try:
        float(v)
    except ValueError:
        return False
    return True
