"""Relocalization metrics: median errors and accuracy within thresholds, per condition."""

from __future__ import annotations

from collections.abc import Sequence

import torch

#: (metres, degrees) thresholds of the "fraction within" metrics
THRESHOLDS: tuple[tuple[float, float], ...] = ((0.25, 5.0), (0.5, 5.0), (1.0, 10.0))
#: the recalls of structure-based relocalization (fraction of frames within both thresholds), key -> (metres, degrees)
RECALLS: dict[str, tuple[float, float]] = {"recall_5cm_5deg": (0.05, 5.0), "recall_2cm_2deg": (0.02, 2.0)}


def error_summary(pos_err: torch.Tensor, ori_err: torch.Tensor) -> dict[str, float]:
    """Median/mean errors and threshold accuracies of ``(N,)`` position (m) and orientation (deg) errors."""
    if pos_err.numel() == 0:
        raise ValueError("no frames to summarise")
    pos_err, ori_err = pos_err.double().cpu(), ori_err.double().cpu()
    out = {
        "n": int(pos_err.numel()),
        # the usual median: the mean of the two middle values for an even count
        "median_position_m": float(pos_err.quantile(0.5)),
        "median_orientation_deg": float(ori_err.quantile(0.5)),
        "mean_position_m": float(pos_err.mean()),
        "mean_orientation_deg": float(ori_err.mean()),
    }
    for m, d in THRESHOLDS:
        out[f"within_{m:g}m_{d:g}deg"] = float(((pos_err <= m) & (ori_err <= d)).double().mean())
    for key, (m, d) in RECALLS.items():
        out[key] = float(((pos_err <= m) & (ori_err <= d)).double().mean())
    return out


def summarize_by_condition(pos_err: torch.Tensor, ori_err: torch.Tensor, conditions: Sequence[str]) -> dict[str, dict]:
    """``{"all": summary, "<condition>": summary, ...}`` (see ``error_summary``)."""
    if len(conditions) != pos_err.numel():
        raise ValueError(f"{len(conditions)} conditions for {pos_err.numel()} errors")
    out = {"all": error_summary(pos_err, ori_err)}
    for c in sorted(set(conditions)):
        idx = torch.tensor([i for i, ci in enumerate(conditions) if ci == c])
        out[c] = error_summary(pos_err[idx], ori_err[idx])
    return out
