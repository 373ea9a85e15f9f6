"""The per-frame prediction tables, declared once: the columns of ``predictions*.csv``, their writer and reader.

``predictions.csv`` of an evaluation (one per head: ``predictions-<head>.csv``): one row per frame,
:data:`PREDICTION_COLUMNS`, then the Bayesian model's :data:`OPTIONAL_PREDICTION_COLUMNS`, then the dual-stream
activation columns (:data:`ACTIVATION_COLUMNS`); built by :func:`reloc.scoring.scorer.prediction_table`.
``predictions.csv`` of ``python -m reloc.predict`` (no ground truth): :data:`PREDICT_COLUMNS`, then the
uncertainties, then :data:`DEPTH_COLUMNS` for models with a depth input (:func:`reloc.inference.folders.write_predictions`).
Both are written by :func:`write_predictions_csv` and read by :func:`load_predictions` (the reports, the
notebook, the tests), with pandas.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from reloc.common.atomic import write_text

__all__ = ["ACTIVATION_COLUMNS", "refined_view", "DEPTH_COLUMNS", "OPTIONAL_PREDICTION_COLUMNS", "POSE_FIELDS", "PREDICTION_COLUMNS",
           "PREDICT_COLUMNS", "TEXT_COLUMNS", "load_predictions", "write_predictions_csv"]

#: a pose's fields, in the order of every pose array and file (position, then the quaternion w x y z)
POSE_FIELDS = ("x", "y", "z", "qw", "qx", "qy", "qz")
#: the columns of a frame's label, read as text (``timestamp``: reloc.predict's rgb.txt time or frame number)
TEXT_COLUMNS = ("path", "sequence", "condition", "timestamp")
#: the columns an evaluation's ``predictions.csv`` must have
PREDICTION_COLUMNS = ("path", "sequence", "condition", *(f"gt_{f}" for f in POSE_FIELDS),
                      *(f"pred_{f}" for f in POSE_FIELDS), "position_error_m", "orientation_error_deg")
#: the columns ``reloc.predict``'s ``predictions.csv`` starts with (``load_predictions(path, PREDICT_COLUMNS)``)
PREDICT_COLUMNS = ("path", "sequence", "timestamp", *(f"pred_{f}" for f in POSE_FIELDS))
#: columns read as numbers when present (the Bayesian model's uncertainties)
OPTIONAL_PREDICTION_COLUMNS = ("position_std_m", "orientation_std_deg")
#: reloc.predict's columns for models with a depth input: the valid fraction, 1 where the colour stream gave the pose
DEPTH_COLUMNS = ("depth_valid_fraction", "depth_fallback")
#: activation statistics: key in metrics.json / the activation figure → CSV column
ACTIVATION_COLUMNS = {
    "colour (concat)": "activation_colour_concat",
    "depth (concat)": "activation_depth_concat",
    "fused": "activation_fused",
}


def write_predictions_csv(path: str | Path, columns: Mapping[str, Sequence]) -> Path:
    """Write a prediction table to ``path`` atomically: ``columns`` maps each column, in order, to its values.

    Floats are written as the shortest text that reads back as the same float64 (float32 arrays as their float64
    value), NaN as ``nan``; integers and text as they are (text quoted where it holds a comma or a quote).
    """
    table = pd.DataFrame({k: np.asarray(v, np.float64) if np.asarray(v).dtype.kind == "f" else v
                          for k, v in columns.items()})
    return write_text(path, table.to_csv(index=False, lineterminator="\n", na_rep="nan"))


def load_predictions(csv_path: str | Path, required: Sequence[str] = PREDICTION_COLUMNS) -> dict[str, np.ndarray]:
    """Read a ``predictions.csv`` into arrays, one per column (``required``: :data:`PREDICT_COLUMNS` for reloc.predict's).

    :data:`TEXT_COLUMNS` are string arrays; every other column is float64 (an empty cell is NaN), except an unknown
    column that is not numeric, which stays a string array. Convenience keys are added: ``gt_xyz`` / ``pred_xyz``
    (N, 3) and ``gt_quat`` / ``pred_quat`` (N, 4, w x y z), where those columns are there. A missing required
    column, an unparsable number or a ragged row raise ValueError naming the file (and the column / line).
    """
    csv_path = Path(csv_path)
    try:  # the python engine leaves a cell of a short row (and of a blank line) NaN, an empty cell ""
        table = pd.read_csv(csv_path, header=None, dtype=str, keep_default_na=False, skip_blank_lines=False,
                            engine="python", encoding="utf-8-sig")
    except pd.errors.EmptyDataError:
        raise ValueError(f"{csv_path}: empty file, expected a header with columns {', '.join(required)}") from None
    except pd.errors.ParserError as e:  # a row with more fields than the header
        raise ValueError(f"{csv_path}: {e}") from None
    header = [h.strip() for h in table.iloc[0]]
    missing = [c for c in required if c not in header]
    if missing:
        raise ValueError(f"{csv_path}: missing column(s) {', '.join(repr(c) for c in missing)}")
    dupes = sorted({h for h in header if header.count(h) > 1})
    if dupes:
        raise ValueError(f"{csv_path}: duplicate column(s) {', '.join(repr(c) for c in dupes)}")
    rows = table.iloc[1:][table.iloc[1:].notna().any(axis=1)]  # without blank lines; row i is line i + 1
    short = rows.isna().any(axis=1)
    if short.any():
        line = short.idxmax()
        raise ValueError(f"{csv_path}, line {line + 1}: {rows.loc[line].notna().sum()} fields but {len(header)} columns")

    out: dict[str, np.ndarray] = {}
    for name, cells in zip(header, (rows[k] for k in rows.columns)):
        if name in TEXT_COLUMNS:
            out[name] = np.array(cells.tolist(), dtype=str)
            continue
        text = cells.str.strip()
        number = pd.to_numeric(text, errors="coerce")  # exact: the float64 whose shortest text was written
        bad = (number.isna() & ~text.str.lower().str.lstrip("+-").isin(("", "nan"))).to_numpy()
        if not bad.any():
            out[name] = number.to_numpy(np.float64)
        elif name not in (*required, *OPTIONAL_PREDICTION_COLUMNS, *DEPTH_COLUMNS):
            out[name] = np.array(cells.tolist(), dtype=str)
        else:
            i = int(np.argmax(bad))
            raise ValueError(f"{csv_path}, line {rows.index[i] + 1}: column {name!r} has a non-numeric value "
                             f"{cells.iloc[i]!r}")
    for who in ("gt", "pred"):
        if all(f"{who}_{f}" in out for f in POSE_FIELDS):
            out[f"{who}_xyz"] = np.stack([out[f"{who}_{a}"] for a in "xyz"], axis=1).reshape(-1, 3)
            out[f"{who}_quat"] = np.stack([out[f"{who}_q{a}"] for a in "wxyz"], axis=1).reshape(-1, 4)
    return out


def refined_view(cols: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The columns of a head's predictions with its refined pose and errors (``refined_*``, written beside the
    network's by an evaluation with refinement) in place of the network's: what ``<head>/refined`` predicted."""
    missing = [c for c in ("refined_position_error_m", "refined_orientation_error_deg", "refined") if c not in cols]
    if missing:
        raise ValueError(f"no refined predictions: missing column(s) {', '.join(missing)}")
    out = dict(cols)
    for f in POSE_FIELDS:
        out[f"pred_{f}"] = cols[f"refined_{f}"]
    out["position_error_m"] = cols["refined_position_error_m"]
    out["orientation_error_deg"] = cols["refined_orientation_error_deg"]
    if "pred_xyz" in cols:
        out["pred_xyz"] = np.stack([out[f"pred_{a}"] for a in "xyz"], axis=1).reshape(-1, 3)
        out["pred_quat"] = np.stack([out[f"pred_q{a}"] for a in "wxyz"], axis=1).reshape(-1, 4)
    return out
