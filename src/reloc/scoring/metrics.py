"""An evaluation's per-frame results (:class:`EvalResult`, one :class:`HeadResult` per head) and their metrics.

``metrics.json``: ``heads`` = ``{head: {"all" | condition: summary}}`` (``summarize_by_condition`` of
:mod:`reloc.common.errors`; a refined head's with ``refined_fraction``); ``primary_head``; with sampling
``uncertainty`` = ``{head: {"position": {"pearson", "spearman"}, "orientation": {...}, "rejection": [{"keep", "n",
"by_position_std": summary, "by_orientation_std": summary}, ...]}}`` (the errors of the most certain 90/75/50 % of
the frames); for a dual-stream network ``activations`` = ``{"all" | condition: {"colour (concat)", "depth (concat)",
"fused"}}``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from reloc.common.errors import error_summary, summarize_by_condition
from reloc.experiment.registry import primary_of

__all__ = ["EvaluationError", "HeadResult", "EvalResult", "KEEP_FRACTIONS", "head_metrics", "correlations",
           "uncertainty_metrics", "activation_stats", "build_metrics"]

#: fractions of the frames kept (the least uncertain) in the rejection analysis
KEEP_FRACTIONS = (0.9, 0.75, 0.5)


class EvaluationError(ValueError):
    """The data cannot be evaluated (e.g. frames without ground truth)."""


@dataclass
class HeadResult:
    """One head's predictions over the evaluated frames (float64 numpy arrays)."""

    pose: np.ndarray  # (N, 7), unit quaternion with qw >= 0
    position_error_m: np.ndarray  # (N,)
    orientation_error_deg: np.ndarray  # (N,)
    position_std_m: np.ndarray | None = None  # (N,) with Bayesian sampling
    orientation_std_deg: np.ndarray | None = None
    #: a refined head's per-frame refinement: "refined" (bool), "start", "status" (str), "time_s" and the fitness
    #: measures (float, NaN where not registered)
    refinement: dict[str, np.ndarray] | None = None


@dataclass
class EvalResult:
    """Per-frame results of :func:`run_model`."""

    paths: list[str]
    sequences: list[str]
    conditions: list[str]
    gt: np.ndarray  # (N, 7)
    heads: dict[str, HeadResult]
    samples: int = 0  # 0: deterministic; > 1: Bayesian sampling with that many crops
    activations: dict[str, np.ndarray] = field(default_factory=dict)  # per-frame means, ACTIVATION_COLUMNS keys

    @property
    def primary(self) -> str:
        return primary_of(self.heads)

    def __len__(self) -> int:
        return len(self.paths)


def head_metrics(result: EvalResult) -> dict[str, dict[str, dict]]:
    """``{head: {"all" | condition: summary}}`` (:func:`reloc.common.errors.summarize_by_condition`); a refined
    head's summaries also hold ``refined_fraction``, the share of its frames whose refinement was accepted."""
    out = {}
    for h, r in result.heads.items():
        out[h] = summarize_by_condition(
            torch.from_numpy(r.position_error_m), torch.from_numpy(r.orientation_error_deg), result.conditions
        )
        if r.refinement is not None:
            flags, conds = np.asarray(r.refinement["refined"], bool), np.asarray(result.conditions)
            for c, summary in out[h].items():
                summary["refined_fraction"] = float(flags[conds == c].mean() if c != "all" else flags.mean())
    return out


def correlations(a: np.ndarray, b: np.ndarray) -> dict[str, float | None]:
    """``{"pearson", "spearman"}`` (ties averaged) correlation of ``a`` with ``b`` (:mod:`scipy.stats`); ``None`` where
    undefined (fewer than 2 frames, a constant or non-finite input)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if len(a) < 2 or not (np.isfinite(a).all() and np.isfinite(b).all()) or np.ptp(a) == 0 or np.ptp(b) == 0:
        return {"pearson": None, "spearman": None}
    from scipy import stats

    out = {k: float(getattr(stats, f"{k}r")(a, b).statistic) for k in ("pearson", "spearman")}
    return {k: v if math.isfinite(v) else None for k, v in out.items()}


def uncertainty_metrics(r: HeadResult, keep: Sequence[float] = KEEP_FRACTIONS) -> dict | None:
    """Correlation of the uncertainty with the error, and the errors after rejecting uncertain frames.

    ``rejection[i]`` keeps the ``round(keep·N)`` (at least one) frames with the smallest
    ``position_std_m`` (``by_position_std``) or ``orientation_std_deg`` (``by_orientation_std``)
    and summarises their errors like ``metrics.error_summary``.
    """
    if r.position_std_m is None or r.orientation_std_deg is None:
        return None
    n = len(r.position_error_m)
    pos, ori = torch.from_numpy(r.position_error_m), torch.from_numpy(r.orientation_error_deg)
    out: dict[str, Any] = {
        "position": correlations(r.position_std_m, r.position_error_m),
        "orientation": correlations(r.orientation_std_deg, r.orientation_error_deg),
        "rejection": [],
    }
    by_pos = torch.from_numpy(np.argsort(r.position_std_m, kind="mergesort"))
    by_ori = torch.from_numpy(np.argsort(r.orientation_std_deg, kind="mergesort"))
    for k in keep:
        m = max(1, int(round(k * n)))
        out["rejection"].append({"keep": float(k), "n": m,
                                 "by_position_std": error_summary(pos[by_pos[:m]], ori[by_pos[:m]]),
                                 "by_orientation_std": error_summary(pos[by_ori[:m]], ori[by_ori[:m]])})
    return out


def activation_stats(result: EvalResult) -> dict[str, dict[str, float]]:
    """``{"all" | condition: {"colour (concat)": mean, "depth (concat)": mean[, "fused": mean]}}``."""
    if not result.activations:
        return {}
    conds = np.asarray(result.conditions)
    out = {"all": {k: float(v.mean()) for k, v in result.activations.items()}}
    out.update({c: {k: float(v[conds == c].mean()) for k, v in result.activations.items()}
                for c in sorted(set(result.conditions))})
    return out


def build_metrics(result: EvalResult, meta: dict | None = None) -> dict:
    """The ``metrics.json`` payload of a result (``meta``: provenance keys put first)."""
    metrics: dict[str, Any] = dict(meta or {})
    metrics.update({
        "frames": len(result),
        "samples": result.samples,
        "primary_head": result.primary,
        "heads": head_metrics(result),
    })
    if result.samples > 1:
        metrics["uncertainty"] = {h: uncertainty_metrics(r) for h, r in result.heads.items() if r.refinement is None}
    acts = activation_stats(result)
    if acts:
        metrics["activations"] = acts
    return metrics
