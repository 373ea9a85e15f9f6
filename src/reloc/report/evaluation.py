"""The report files of an evaluation folder: ``table.md`` and the figures of :mod:`reloc.scoring.scorer`'s result.

``table.md`` (:func:`reloc.report.tables.paper_table`), ``cumulative.png`` (all heads), ``cumulative-conditions.png``
(the primary head per condition), ``trajectory.png`` (ground truth vs the primary head's positions, the training
path dashed), for a dual-stream network ``activations.png`` (:mod:`reloc.report.figures`). ``reloc.evaluate`` and the
training runner hand :func:`write_report` to the scorer as its ``report``; a failure here is logged and listed under
``report_errors``, the predictions and metrics are kept.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np

from reloc.common.atomic import atomic_path
from reloc.models.regressors import HEAD_LABELS, head_label

log = logging.getLogger(__name__)

__all__ = ["table_rows", "write_report"]


def _input_labels(meta: dict) -> dict[str, str]:
    """What each head sees, for the table's ``input`` column."""
    enc = (meta.get("inputs") or {}).get("encoding")
    enc_label = {"single": "depth", "triple": "depth x3", "normals": "normals", "jet": "jet depth",
                 "mnd": "MND"}.get(enc, str(enc))
    model = meta.get("model", "")
    if model == "dual_stream":
        return {"color": "RGB", "depth": enc_label, "fused": f"RGB + {enc_label}"}
    inp = meta.get("input", "rgb")
    return {"pose": {"rgb": "RGB", "depth": enc_label, "rgbd": f"RGB+{enc_label} (early fusion)"}.get(inp, inp)}


def _architecture(head: str, meta: dict, bayes: bool) -> str:
    stage = meta.get("stage", "")
    head, _, refined = head.partition("/")
    if refined:
        return f"{_architecture(head, meta, bayes)}, refined"
    if head == "pose":
        name = "PoseNet"
    elif head == "fused":
        name = "Dual-stream CNN" + {"finetune_fc": " (stage 2)", "finetune_all": ""}.get(stage, "")
    else:
        name = f"Dual-stream {HEAD_LABELS[head]}" + (" (stage 1)" if stage == "separate" else "")
    return f"Bayesian {name}" if bayes else name


def table_rows(metrics: dict) -> list[dict]:
    """Rows for :func:`reloc.report.tables.paper_table`: one per head and condition (``all`` first)."""
    labels, bayes = _input_labels(metrics), metrics.get("samples", 0) > 1
    return [{"architecture": _architecture(h, metrics, bayes), "input": labels.get(h.partition("/")[0], h),
             "condition": cond, **{k: per_cond[cond][k] for k in ("median_position_m", "median_orientation_deg", "n")}}
            for h, per_cond in metrics["heads"].items() for cond in ["all"] + [c for c in per_cond if c != "all"]]


def write_report(result, metrics: dict, out_dir: Path, train_xyz: np.ndarray | None = None,
                 title: str | None = None) -> tuple[dict[str, str], list[str]]:
    """``table.md`` and the figures; returns (written files, errors). Never raises for a report failure."""
    files: dict[str, str] = {}
    errors: list[str] = []

    def attempt(key: str, name: str, fn) -> None:
        try:
            with atomic_path(out_dir / name) as tmp:
                written = fn(tmp)
                if isinstance(written, (str, os.PathLike)) and Path(written) != tmp and Path(written).exists():
                    os.replace(written, tmp)
            files[key] = name
        except Exception as e:  # a report problem must not lose the predictions and metrics
            log.error("could not write %s: %s: %s", out_dir / name, type(e).__name__, e)
            errors.append(f"{name}: {type(e).__name__}: {e}")

    try:
        from reloc.report.tables import paper_table  # (read at call time: a test may stand in for the module)
    except ImportError as e:
        errors.append(f"table.md: {e}")
        log.warning("no table.md: %s", e)
    else:
        attempt("table", "table.md", lambda tmp: tmp.write_text(paper_table(table_rows(metrics), title=title)))
    try:
        from reloc.report import figures
    except ImportError as e:
        errors.append(f"figures: {e}")
        log.warning("no figures: %s", e)
        return files, errors

    def errs(r) -> dict[str, np.ndarray]:
        return {"position_error_m": r.position_error_m, "orientation_error_deg": r.orientation_error_deg}

    runs = {head_label(h): errs(r) for h, r in result.heads.items()}
    attempt("cumulative", "cumulative.png", lambda tmp: figures.cumulative_histogram(runs, tmp, title=title))
    primary = result.heads[result.primary]
    conds = sorted(set(result.conditions))
    if len(conds) > 1:
        sel = np.asarray(result.conditions)
        by_cond = {c: {k: v[sel == c] for k, v in errs(primary).items()} for c in conds}
        t = f"{title} — {head_label(result.primary)}" if title else None
        attempt("cumulative_conditions", "cumulative-conditions.png",
                lambda tmp: figures.cumulative_histogram(by_cond, tmp, title=t))
    attempt("trajectory", "trajectory.png",
            lambda tmp: figures.trajectory_plot(result.gt[:, :3], primary.pose[:, :3], tmp, train_xyz=train_xyz, title=title,
                                                sequence=np.asarray(result.sequences)))
    stats = {c: v for c, v in metrics.get("activations", {}).items() if c != "all"}
    if stats:
        attempt("activations", "activations.png", lambda tmp: figures.activation_bars(stats, tmp, title=title))
    return files, errors
