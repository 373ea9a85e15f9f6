"""Evaluation core: per-frame predictions, metrics, uncertainty and activations of a trained stage.

Used by the end-of-stage evaluation of ``reloc.train`` and by the ``reloc.evaluate`` CLI, so both
report the same numbers for the same checkpoint and data (same crops, batches, device and arithmetic)::

    result = run_model(module, dm.test_dataloader(), samples=0)       # an EvalResult
    metrics = write_outputs(result, out_dir, meta={"checkpoint": ...}) # predictions*.csv, metrics.json, ...

A module is a stage LightningModule (``reloc.experiment.stages``). Its heads are those it reports
(``head_poses``): ``color``/``depth`` (stage one), ``color``/``depth``/``fused`` (stages two and three),
``pose`` (a PoseNet). The *primary* head, the one in ``predictions.csv``, is ``fused`` when there is
one, else ``pose``, else ``color``.

Predictions: the deterministic evaluation (``samples`` 0 or 1) is one centre crop per frame with
dropout off; ``samples > 1`` is Bayesian sampling (:mod:`reloc.experiment.stages.sampling`: that many random crops per
frame with dropout active, averaged, their spread the uncertainty). Predicted poses are normalised
(unit quaternion, ``qw >= 0``) and the errors computed in float64 with :func:`reloc.common.geometry.pose_errors`.

Files written into an output folder (each atomically: a temporary file, then ``os.replace``):

- ``predictions.csv``: the primary head; ``predictions-<head>.csv``: every head (same columns).
  One row per frame: ``path, sequence, condition, gt_x, gt_y, gt_z, gt_qw, gt_qx, gt_qy, gt_qz,
  pred_x, ..., pred_qz, position_error_m, orientation_error_deg``; with sampling also
  ``position_std_m, orientation_std_deg``; for a dual-stream network also
  ``activation_colour_concat, activation_depth_concat[, activation_fused]`` (the frame's mean
  activation of the colour and depth halves of the concatenated stream features and of the fused
  features after the fusion FC; ``fused`` only from stages that trained the fusion layers).
- with a refiner (:mod:`reloc.refine`): the primary head refined against the scene map is the head
  ``<primary>/refined`` (``fused/refined``, ``color/refined``, ``pose/refined``); its rows are the primary head's
  file's columns ``refined`` (accepted: 1), ``refined_x .. refined_qz``, ``refined_position_error_m``,
  ``refined_orientation_error_deg``, ``refine_<fitness>``, ``refine_start``, ``refine_status``, and its summaries
  hold ``refined_fraction``; every summary holds ``recall_5cm_5deg`` and ``recall_2cm_2deg``.
- ``metrics.json``: ``heads`` = ``{head: {"all" | condition: summary}}`` with the summaries of
  :func:`reloc.common.errors.summarize_by_condition` (``n``, median/mean position and orientation errors,
  fractions within (0.25 m, 5°), (0.5 m, 5°), (1 m, 10°)); ``primary_head``; with sampling
  ``uncertainty`` = ``{head: {"position": {"pearson", "spearman"}, "orientation": {...},
  "rejection": [{"keep", "n", "by_position_std": summary, "by_orientation_std": summary}, ...]}}``
  (correlation of uncertainty with error, and the errors of the most certain 90/75/50 % of the frames);
  for a dual-stream network ``activations`` = ``{"all" | condition: {"colour (concat)", "depth (concat)",
  "fused"}}``; plus provenance (checkpoint, stage, model, inputs, split, samples, device, files).
- with ``report=True``: ``table.md`` (:func:`reloc.report.tables.paper_table`), ``cumulative.png``
  (all heads), ``cumulative-conditions.png`` (the primary head per condition), ``trajectory.png``
  (ground truth vs the primary head's positions, the training path dashed) and, for a dual-stream
  network, ``activations.png`` (:mod:`reloc.report.figures`). A failure there is logged and listed
  under ``report_errors``; the predictions and metrics are written regardless.
"""

from __future__ import annotations

import contextlib
import importlib
import json
import logging
import math
import os
import warnings
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import torch

from reloc.common.atomic import atomic_path, write_text
from reloc.scoring.predictions import ACTIVATION_COLUMNS, POSE_FIELDS, write_predictions_csv
from reloc.experiment.layout import METRICS_JSON, eval_folder_name
from reloc.experiment.registry import HEAD_ORDER, primary_of
from reloc.common.geometry import pose_errors
from reloc.common.errors import error_summary, summarize_by_condition
from reloc.refine.refiner import FITNESS_FIELDS

log = logging.getLogger(__name__)

__all__ = [
    "EvaluationError",
    "HeadResult",
    "EvalResult",
    "run_model",
    "head_metrics",
    "uncertainty_metrics",
    "activation_stats",
    "build_metrics",
    "write_outputs",
    "evaluate_stage",
    "log_test_metrics",
    "log_figures",
    "split_loader",
    "check_ground_truth",
    "format_summary",
    "pick_device",
    "HEAD_LABELS",
    "KEEP_FRACTIONS",
]

#: the heads' names in tables and figures (their report order and the primary one: reloc.experiment.registry)
HEAD_LABELS = {"color": "colour stream", "depth": "depth stream", "fused": "dual-stream (fused)", "pose": "PoseNet"}


def head_label(head: str) -> str:
    """A head's name in tables and figures; ``<head>/refined`` is its label followed by ``, refined``."""
    base, _, refined = head.partition("/")
    return HEAD_LABELS.get(base, base) + (f", {refined}" if refined else "")
#: fractions of the frames kept (the least uncertain) in the rejection analysis
KEEP_FRACTIONS = (0.9, 0.75, 0.5)


class EvaluationError(ValueError):
    """The data cannot be evaluated (e.g. frames without ground truth)."""


# ------------------------------------------------------------------------------ results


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


# ---------------------------------------------------------------------------- running


def pick_device(accelerator: Any = "auto") -> torch.device:
    """The device Lightning's ``accelerator`` setting would train on (single device)."""
    acc = str(accelerator or "auto").lower()
    if acc == "cpu":
        return torch.device("cpu")
    if acc in ("auto", "gpu", "cuda") and torch.cuda.is_available():
        return torch.device("cuda")
    if acc in ("auto", "gpu", "mps") and getattr(torch.backends, "mps", None) and torch.backends.mps.is_available():
        return torch.device("mps")
    return torch.device("cpu")


def split_loader(dm, split: str):
    """The evaluation loader (frames in order, evaluation batch size) of ``split`` of a RelocDataModule."""
    loaders = {"train": dm.train_eval_dataloader, "val": dm.val_dataloader, "test": dm.test_dataloader}
    if split not in loaders:
        raise ValueError(f"split={split!r}: expected train, val or test")
    return loaders[split]()


def check_ground_truth(poses: torch.Tensor | np.ndarray, paths: Sequence[str], where: str = "") -> None:
    """Raise an :class:`EvaluationError` unless every ``(N, 7)`` pose is finite with a non-zero quaternion."""
    p = poses.detach() if isinstance(poses, torch.Tensor) else torch.from_numpy(np.asarray(poses, dtype=np.float64))
    p = p.double().cpu().reshape(-1, 7)
    finite = torch.isfinite(p).all(dim=1)
    bad = ~finite | (p[:, 3:].norm(dim=1) < 1e-6)  # (a non-finite norm compares False)
    if bad.any():
        idx = [int(i) for i in torch.nonzero(bad).flatten()]
        first = paths[idx[0]] if idx[0] < len(paths) else f"frame {idx[0]}"
        kind = "non-finite values" if not bool(finite[idx[0]]) else "a zero quaternion"
        raise EvaluationError(
            f"cannot score {where or 'the evaluated frames'}: {len(idx)} of {len(p)} frames have no usable "
            f"ground-truth pose ({kind} in the first, {first}); evaluation needs a camera pose for every frame"
        )


class _Batches:
    """An iterable of batches handed to ``trainer.predict`` as one dataloader (a list would be read as several)."""

    def __init__(self, batches: Iterable[dict]):
        self.batches = batches

    def __iter__(self):
        return iter(self.batches)

    def __len__(self) -> int:
        return len(self.batches)  # type: ignore[arg-type]


@contextlib.contextmanager
def _quiet_trainer():
    """Lightning's per-Trainer banners ("GPU available: ...") and its few-workers hint off the console."""
    loggers = [logging.getLogger(n) for n in ("lightning.pytorch.utilities.rank_zero", "lightning.pytorch.accelerators.cuda")]
    levels = [lg.level for lg in loggers]
    try:
        for lg in loggers:
            lg.setLevel(logging.WARNING)
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=".*does not have many workers.*")
            yield
    finally:
        for lg, level in zip(loggers, levels):
            lg.setLevel(level)


def predict_trainer(device: torch.device, precision: Any = None) -> L.Trainer:
    """A Lightning ``Trainer`` that predicts on ``device`` with Lightning's ``precision`` (no logger, no files)."""
    accelerator = {"cuda": "gpu", "mps": "mps"}.get(device.type, "cpu")
    devices = [device.index or 0] if device.type == "cuda" else 1
    with _quiet_trainer():
        return L.Trainer(accelerator=accelerator, devices=devices, precision=precision or "32-true", logger=False,
                         enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False)


def run_model(
    module,
    loader: Iterable[dict],
    samples: int = 0,
    dropout: bool = True,
    device: torch.device | str | None = None,
    precision: Any = None,
    max_rows: int | None = None,
    split: str = "",
) -> EvalResult:
    """Predict every frame of ``loader`` (raw collated batches) with every head of ``module``: ``trainer.predict``
    over the stage's :meth:`~reloc.experiment.stages.base.PoseStage.predict_step`.

    ``samples`` 0 or 1: deterministic (centre crop, dropout off); ``> 1``: Bayesian sampling with that
    many random crops per frame, dropout active when ``dropout`` (see :mod:`reloc.experiment.stages.sampling`).
    ``device``: where to run (default: where the module is); ``precision``: Lightning's precision
    setting (``bf16-mixed`` autocast, ...). ``max_rows`` bounds the rows of one sampling pass.
    The module's device, train/eval mode and trainer are restored afterwards.
    """
    if isinstance(samples, bool) or not isinstance(samples, int) or samples < 0:
        raise ValueError(f"samples: expected an integer >= 0 (0/1: deterministic), got {samples!r}")
    bayes = samples > 1
    old_device = next(module.parameters()).device
    device = torch.device(device) if device is not None else old_device
    was_training, old_trainer, old_sampling = module.training, module._trainer, module.sampling
    module.sampling = {"samples": samples, "dropout": dropout, "max_rows": max_rows}
    try:
        trainer = predict_trainer(device, precision)
        with _quiet_trainer():
            batches = trainer.predict(module, dataloaders=_Batches(loader)) or []
    finally:
        module.sampling = old_sampling
        module.to(old_device)
        module.train(was_training)
        module.trainer = old_trainer
    for b in batches:
        check_ground_truth(b["pose"], b["path"], where=f"split {split!r}" if split else "")
    if not batches:
        raise EvaluationError(f"no frames to evaluate{f' in split {split!r}' if split else ''}")
    gt = torch.cat([b["pose"] for b in batches])
    heads = batches[0]["heads"]
    results: dict[str, HeadResult] = {}
    for h in [h for h in HEAD_ORDER if h in heads] + [h for h in heads if h not in HEAD_ORDER]:
        cols = [torch.cat([b["heads"][h][i] for b in batches]) for i in range(len(heads[h]))]
        pos, ori = pose_errors(cols[0], gt)
        results[h] = HeadResult(
            pose=cols[0].numpy(),
            position_error_m=pos.numpy(),
            orientation_error_deg=ori.numpy(),
            position_std_m=cols[1].numpy() if bayes else None,
            orientation_std_deg=cols[2].numpy() if bayes else None,
        )
    return EvalResult(
        paths=[p for b in batches for p in b["path"]],
        sequences=[s for b in batches for s in b["sequence"]],
        conditions=[c for b in batches for c in b["condition"]],
        gt=gt.numpy(),
        heads=results,
        samples=samples if bayes else 0,
        activations={k: torch.cat([b["activations"][k] for b in batches]).numpy() for k in batches[0]["activations"]},
    )


# ---------------------------------------------------------------------------- metrics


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


def head_starts(result: EvalResult) -> dict[str, np.ndarray]:
    """The start poses of refinement for each frame of ``result``: its primary head's ``(N, 7)`` poses first (the
    pose a frame keeps when its refinement is not accepted), then the other network heads'."""
    primary = result.primary
    heads = {primary: result.heads[primary].pose}
    heads.update({h: r.pose for h, r in result.heads.items() if h != primary and r.refinement is None})
    return heads


def refine_result(result: EvalResult, refiner, frames: Sequence) -> str:
    """Refine the primary head of ``result`` against the refiner's map (:func:`reloc.refine.frames.refine_frames`;
    ``frames``: the evaluated dataset's frames, in the result's order) and add it as the head ``<primary>/refined``;
    returns that name."""
    from reloc.refine.frames import refine_frames

    if [str(f.color_path) for f in frames] != list(result.paths):
        raise EvaluationError("refinement: the frames given are not the evaluated frames (order or paths differ)")
    rs = refine_frames(refiner, frames, head_starts(result))
    pose = np.stack([r.pose for r in rs])
    pos, ori = pose_errors(torch.from_numpy(pose), torch.from_numpy(result.gt))
    refinement: dict[str, Any] = {
        "refined": np.array([r.refined for r in rs], bool),
        "start": [r.start for r in rs],
        "status": [r.status for r in rs],
        "time_s": np.array([r.time_s for r in rs]),
    }
    refinement.update({k: np.array([r.fitness.get(k, np.nan) for r in rs], np.float64) for k in FITNESS_FIELDS})
    name = f"{result.primary}/refined"
    result.heads[name] = HeadResult(pose=pose, position_error_m=pos.numpy(), orientation_error_deg=ori.numpy(),
                                    refinement=refinement)
    return name


def _finite_or_none(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def _correlation(test: str, a: np.ndarray, b: np.ndarray) -> float | None:
    """``scipy.stats.<test>(a, b)``'s coefficient; ``None`` when undefined (fewer than 2 frames, a constant or
    non-finite input)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if len(a) < 2 or not (np.isfinite(a).all() and np.isfinite(b).all()) or np.ptp(a) == 0 or np.ptp(b) == 0:
        return None
    from scipy import stats

    return _finite_or_none(float(getattr(stats, test)(a, b).statistic))


def pearson(a: np.ndarray, b: np.ndarray) -> float | None:
    """Pearson correlation (:func:`scipy.stats.pearsonr`); ``None`` when undefined (fewer than 2 frames, or a
    constant input)."""
    return _correlation("pearsonr", a, b)


def spearman(a: np.ndarray, b: np.ndarray) -> float | None:
    """Spearman rank correlation (:func:`scipy.stats.spearmanr`, ties averaged); ``None`` when undefined."""
    return _correlation("spearmanr", a, b)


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
        "position": {"pearson": pearson(r.position_std_m, r.position_error_m),
                     "spearman": spearman(r.position_std_m, r.position_error_m)},
        "orientation": {"pearson": pearson(r.orientation_std_deg, r.orientation_error_deg),
                        "spearman": spearman(r.orientation_std_deg, r.orientation_error_deg)},
        "rejection": [],
    }
    for k in keep:
        m = max(1, int(round(k * n)))
        by_pos = torch.from_numpy(np.argsort(r.position_std_m, kind="mergesort")[:m].copy())
        by_ori = torch.from_numpy(np.argsort(r.orientation_std_deg, kind="mergesort")[:m].copy())
        out["rejection"].append({
            "keep": float(k),
            "n": m,
            "by_position_std": error_summary(pos[by_pos], ori[by_pos]),
            "by_orientation_std": error_summary(pos[by_ori], ori[by_ori]),
        })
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


# ------------------------------------------------------------------------------ files


def prediction_table(result: EvalResult, head: str) -> dict[str, Any]:
    """One head's predictions, column -> per-frame values (:mod:`reloc.scoring.predictions` has the columns)."""
    r = result.heads[head]
    table: dict[str, Any] = {"path": result.paths, "sequence": result.sequences, "condition": result.conditions}
    table.update({f"gt_{k}": result.gt[:, i] for i, k in enumerate(POSE_FIELDS)})
    table.update({f"pred_{k}": r.pose[:, i] for i, k in enumerate(POSE_FIELDS)})
    table.update(position_error_m=r.position_error_m, orientation_error_deg=r.orientation_error_deg)
    if result.samples > 1:
        table.update(position_std_m=r.position_std_m, orientation_std_deg=r.orientation_std_deg)
    table.update({c: result.activations[k] for k, c in ACTIVATION_COLUMNS.items() if k in result.activations})
    refined = result.heads.get(f"{head}/refined")
    if refined is not None and refined.refinement is not None:
        rf = refined.refinement
        table["refined"] = rf["refined"].astype(np.int64)
        table.update({f"refined_{k}": refined.pose[:, i] for i, k in enumerate(POSE_FIELDS)})
        table.update(refined_position_error_m=refined.position_error_m,
                     refined_orientation_error_deg=refined.orientation_error_deg)
        table.update({f"refine_{k}": rf[k] for k in FITNESS_FIELDS})
        table.update(refine_start=rf["start"], refine_status=rf["status"])
    return table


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


def table_rows(result: EvalResult, metrics: dict) -> list[dict]:
    """Rows for :func:`reloc.report.tables.paper_table`: one per head and condition (``all`` first)."""
    labels = _input_labels(metrics)
    rows = []
    for h, per_cond in metrics["heads"].items():
        for cond in ["all"] + [c for c in per_cond if c != "all"]:
            s = per_cond[cond]
            rows.append({
                "architecture": _architecture(h, metrics, result.samples > 1),
                "input": labels.get(h.partition("/")[0], h),
                "condition": cond,
                "median_position_m": s["median_position_m"],
                "median_orientation_deg": s["median_orientation_deg"],
                "n": s["n"],
            })
    return rows


def _write_report(result: EvalResult, metrics: dict, out_dir: Path, train_xyz: np.ndarray | None,
                  title: str | None) -> tuple[dict[str, str], list[str]]:
    """``table.md`` and the figures; returns (written files, errors). Never raises for a report failure."""
    files: dict[str, str] = {}
    errors: list[str] = []

    def attempt(key: str, name: str, fn) -> None:
        try:
            with atomic_path(out_dir / name) as tmp:
                written = fn(tmp)
                if written is not None and Path(written) != tmp and Path(written).exists():
                    os.replace(written, tmp)
            files[key] = name
        except Exception as e:  # a report problem must not lose the predictions and metrics
            log.error("could not write %s: %s: %s", out_dir / name, type(e).__name__, e)
            errors.append(f"{name}: {type(e).__name__}: {e}")

    try:
        paper_table = importlib.import_module("reloc.report.tables").paper_table
    except (ImportError, AttributeError) as e:
        errors.append(f"table.md: {e}")
        log.warning("no table.md: %s", e)
    else:
        rows = table_rows(result, metrics)

        def table(tmp: Path) -> None:
            tmp.write_text(paper_table(rows, title=title))

        attempt("table", "table.md", table)
    try:
        figures = importlib.import_module("reloc.report.figures")
    except ImportError as e:
        errors.append(f"figures: {e}")
        log.warning("no figures: %s", e)
        return files, errors

    def errs(r: HeadResult) -> dict[str, np.ndarray]:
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


def write_outputs(
    result: EvalResult,
    out_dir: Path,
    meta: dict | None = None,
    report: bool = True,
    train_xyz: np.ndarray | None = None,
    title: str | None = None,
) -> dict:
    """Write the predictions, (with ``report``) the table and figures, and last ``metrics.json``.

    Returns the metrics payload (what ``metrics.json`` holds).
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    metrics = build_metrics(result, meta)
    files: dict[str, Any] = {"predictions": "predictions.csv", "per_head": {}}
    write_predictions_csv(out_dir / "predictions.csv", prediction_table(result, result.primary))
    for h in [h for h, r in result.heads.items() if r.refinement is None]:  # refined: columns of their head's file
        name = f"predictions-{h}.csv"
        write_predictions_csv(out_dir / name, prediction_table(result, h))
        files["per_head"][h] = name
    if report:
        written, errors = _write_report(result, metrics, out_dir, train_xyz, title)
        files.update(written)
        if errors:
            metrics["report_errors"] = errors
    metrics["files"] = files
    write_text(out_dir / METRICS_JSON, json.dumps(metrics, indent=2))
    return metrics


# ----------------------------------------------------------------------- from training


def module_meta(module, checkpoint: str | Path | None, split: str) -> dict:
    """Provenance of a stage module's evaluation."""
    model = module.hparams["model"]
    meta = {
        "checkpoint": str(checkpoint) if checkpoint is not None else None,
        "stage": module.stage_name,
        "model": model.get("name"),
        "backbone": model.get("backbone"),
        "inputs": dict(module.inputs),
        "split": split,
    }
    if model.get("name") == "posenet":
        meta["input"] = model.get("input", "rgb")
    return meta


def log_test_metrics(loggers: Iterable, metrics: dict[str, dict[str, dict]], step: int = 0) -> None:
    """Log ``test/<head>/<condition>/median_{position_m,orientation_deg}`` to Lightning loggers."""
    flat = {}
    for head, per_cond in metrics.items():
        for cond, s in per_cond.items():
            flat[f"test/{head}/{cond}/median_position_m"] = s["median_position_m"]
            flat[f"test/{head}/{cond}/median_orientation_deg"] = s["median_orientation_deg"]
    for lg in loggers or ():
        lg.log_metrics(flat, step=step)
        lg.finalize("success")


def log_figures(loggers: Iterable, out_dir: Path, files: dict, step: int = 0, split: str = "test") -> dict[str, Path]:
    """Log the figures of ``write_outputs`` (``files``: its ``metrics["files"]``) as images named
    ``eval-<split>/<file stem>`` (``eval-test/cumulative``, ``eval-test/trajectory``, ...) on the loggers
    that show images (TensorBoard, W&B; :func:`reloc.experiment.loggers.log_images`). Returns ``{tag: path}``."""
    from reloc.experiment.loggers import log_images

    images = {f"{eval_folder_name(split)}/{Path(name).stem}": Path(out_dir) / name
              for name in files.values() if isinstance(name, str) and name.endswith(".png")}
    log_images(loggers, images, step)
    return images


def training_positions(dm) -> np.ndarray | None:
    """Ground-truth positions ``(N, 3)`` of the training split (for the trajectory figure), or ``None``."""
    try:
        if "train" in dm.datasets:
            frames = dm.datasets["train"].frames
        else:  # the reader alone: its poses, without decoding and caching the images
            from reloc.data.readers import build_dataset

            root, split = dm.root_and_split("train")
            frames = build_dataset(dm.reader_kind, root, split, **dm.reader_kwargs).frames
        return np.stack([np.asarray(f.pose[:3], dtype=np.float64) for f in frames]) if frames else None
    except Exception as e:  # only a figure's dashed line depends on it
        log.warning("no training trajectory for the figure: %s: %s", type(e).__name__, e)
        return None


def evaluate_module(
    module,
    dm,
    out_dir: Path,
    checkpoint: str | Path | None = None,
    device: torch.device | str | None = None,
    precision: Any = None,
    split: str = "test",
    report: bool = True,
    samples: int = 0,
    dropout: bool = True,
    max_rows: int | None = None,
    meta: dict | None = None,
    title: str | None = None,
    refiner=None,
) -> dict:
    """Predict ``split`` of the data module ``dm`` with a stage module and write ``out_dir`` (predictions,
    ``metrics.json``, and with ``report`` ``table.md`` and the figures); returns the metrics payload.

    ``samples`` > 1: Bayesian sampling (that many random crops per frame, dropout active when ``dropout``;
    the crops follow the global seed). ``refiner``: a :class:`reloc.refine.Refiner` with its map (and thresholds):
    the primary head is also refined, as the head ``<primary>/refined``. ``meta``: provenance added to
    :func:`module_meta`'s; ``title``: of
    the report (default: the stage name), followed by the split and the sampling.
    """
    result = run_model(module, split_loader(dm, split), samples=samples, dropout=dropout, device=device,
                       precision=precision, max_rows=max_rows, split=split)
    refined = refine_result(result, refiner, dm.dataset(split).frames) if refiner is not None else None
    train_xyz = training_positions(dm) if report and split != "train" else None
    info = {**module_meta(module, checkpoint, split), **(meta or {})}
    info["bayesian"] = {"samples": result.samples, "dropout": dropout} if result.samples else {"samples": 0}
    if refined is not None:
        rf = result.heads[refined].refinement
        # (the time it took is logged, not written: an evaluation's files are the same for the same inputs)
        log.info("refined %d frames of split %r in %.1f ms each on average", len(result), split,
                 1000 * float(np.mean(rf["time_s"])))
        info["refine"] = {"head": refined, "settings": refiner.settings(), "map": refiner.scene.meta,
                          "status": {k: int(v) for k, v in zip(*np.unique(rf["status"], return_counts=True))}}
    title = f"{title or module.stage_name} · {split}" + (
        f" · Bayesian ({result.samples} samples)" if result.samples else "")
    return write_outputs(result, out_dir, info, report=report, train_xyz=train_xyz, title=title)


def evaluate_stage(module, dm, out_dir: Path, loggers: Iterable = (), step: int = 0, split: str = "test",
                   report: bool | None = None, **kwargs: Any) -> dict[str, dict[str, dict]]:
    """The end-of-stage evaluation of ``reloc.train``: :func:`evaluate_module` (``kwargs``: its ``checkpoint``,
    ``device``, ``precision``, ``samples``, ...) writes ``out_dir``'s predictions and metrics; the medians are
    logged to ``loggers`` at ``step``; returns ``{head: {"all" | condition: summary}}``.

    ``report``: also write ``table.md`` and the figures (as ``python -m reloc.evaluate`` does) and log the
    figures as images (:func:`log_figures`); ``None`` (default): when one of ``loggers`` shows images
    (``logger=tensorboard|wandb|many``).
    """
    from reloc.experiment.loggers import image_loggers

    loggers = list(loggers or ())
    if report is None:
        report = bool(image_loggers(loggers))
    metrics = evaluate_module(module, dm, out_dir, split=split, report=report, **kwargs)
    if report:
        try:
            log_figures(loggers, out_dir, metrics["files"], step, split)
        except Exception as e:  # a dashboard problem must not lose the stage's results
            log.error("could not log the figures of %s to the dashboards: %s: %s", out_dir, type(e).__name__, e)
    log_test_metrics(loggers, metrics["heads"], step)
    return metrics["heads"]


def format_summary(metrics: dict) -> str:
    """Median errors per head and condition as a text table."""
    heads = metrics["heads"]
    first = next(iter(heads.values()))
    conds = ["all"] + [c for c in first if c != "all"]
    head = f"{'median error (m / deg)':<28}" + "".join(f"{c:>18}" for c in conds) + f"{'5cm/5deg':>10}"
    lines = [head, "-" * len(head)]
    for h, m in heads.items():
        cells = "".join(f"{m[c]['median_position_m']:>9.3f} {m[c]['median_orientation_deg']:>6.2f}°" if c in m
                        else f"{'-':>18}" for c in conds)
        lines.append(f"{head_label(h):<28}{cells}{m['all']['recall_5cm_5deg']:>10.1%}")
    lines.append("frames: " + ", ".join(f"{c} {first[c]['n']}" for c in conds))
    for h, u in (metrics.get("uncertainty") or {}).items():
        if u:
            p, o = u["position"]["spearman"], u["orientation"]["spearman"]
            lines.append(f"{head_label(h)}: Spearman(uncertainty, error) position "
                         f"{'n/a' if p is None else f'{p:.2f}'}, orientation {'n/a' if o is None else f'{o:.2f}'}")
    return "\n".join(lines)
