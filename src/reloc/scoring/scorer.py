"""A stage module evaluated over a split: predictions, refinement, ``predictions*.csv``, ``metrics.json``, loggers.

Used by the end-of-stage evaluation of ``reloc.train`` and by the ``reloc.evaluate`` CLI, so both
report the same numbers for the same checkpoint and data (same crops, batches, device and arithmetic)::

    result = run_model(module, dm.test_dataloader(), samples=0)       # an EvalResult (reloc.scoring.metrics)
    metrics = write_outputs(result, out_dir, meta={"checkpoint": ...}) # predictions*.csv, metrics.json

A module is a stage LightningModule (``reloc.experiment.stages``). Its heads are those it reports
(``head_poses``): ``color``/``depth`` (stage one), ``color``/``depth``/``fused`` (stages two and three),
``pose`` (a PoseNet). The *primary* head, the one in ``predictions.csv``, is ``fused`` when there is
one, else ``pose``, else ``color``.

Predictions: the deterministic evaluation (``samples`` 0 or 1) is one centre crop per frame with
dropout off; ``samples > 1`` is Bayesian sampling (:mod:`reloc.experiment.stages.sampling`: that many random crops per
frame with dropout active, averaged, their spread the uncertainty). Predicted poses are normalised
(unit quaternion, ``qw >= 0``) and the errors computed in float64 with :func:`reloc.common.geometry.pose_errors`.

Files written into an output folder (each atomically), with the columns of :mod:`reloc.scoring.predictions`:

- ``predictions.csv``: the primary head; ``predictions-<head>.csv``: every head. One row per frame: its labels, the
  ground truth and predicted pose, the errors; with sampling the uncertainties; for a dual-stream network the
  frame's mean activations of the colour and depth halves of the concatenated stream features and of the fused
  features (``fused`` only from stages that trained the fusion layers).
- with a refiner (:mod:`reloc.refine`): the primary head refined against the scene map is the head
  ``<primary>/refined``; its columns (``refined`` flag, ``refined_x .. refined_qz``, its errors, ``refine_<fitness>``,
  ``refine_start``, ``refine_status``) are in the primary head's file.
- ``metrics.json``: the metrics of :mod:`reloc.scoring.metrics`, plus provenance (checkpoint, stage, model, inputs,
  split, samples, device, files).
- with a ``report`` writer (:func:`reloc.report.evaluation.write_report`, handed in by the callers at the top, so
  scoring never imports ``report``): ``table.md`` and the figures.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from reloc.common.atomic import write_text
from reloc.common.geometry import pose_errors
from reloc.experiment.layout import METRICS_JSON, eval_folder_name
from reloc.experiment.registry import HEAD_ORDER
from reloc.common.config import check_samples
from reloc.experiment.stages.sampling import run_batches
from reloc.refine.refiner import FITNESS_FIELDS
from reloc.scoring.metrics import EvalResult, EvaluationError, HeadResult, build_metrics
from reloc.scoring.predictions import ACTIVATION_COLUMNS, POSE_FIELDS, write_predictions_csv

log = logging.getLogger(__name__)

__all__ = ["EvaluationError", "run_model", "refine_result", "write_outputs", "evaluate_module", "evaluate_stage",
           "log_test_metrics", "log_figures", "split_loader", "check_ground_truth", "prediction_table"]

#: a report writer: ``(result, metrics, out_dir, train_xyz=, title=) -> (files written, errors)``
ReportWriter = Callable[..., tuple[dict[str, str], list[str]]]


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


def precision_plugin(precision: Any, device: torch.device):
    """Lightning's precision plugin for a ``trainer.precision`` setting: how a pass converts the module and batches and
    what it runs under (``bf16-mixed``: autocast), as ``trainer.predict`` would."""
    from lightning.pytorch.plugins.precision import DoublePrecision, HalfPrecision, MixedPrecision, Precision

    p = str(precision or "32-true")
    p = {"32": "32-true", "16": "16-mixed", "bf16": "bf16-mixed", "64": "64-true"}.get(p, p)
    if p == "16-mixed" and device.type == "cpu":  # (no fp16 autocast on a CPU: Lightning takes bf16 there)
        p = "bf16-mixed"
    if p.endswith("-mixed"):
        return MixedPrecision(p, device.type)
    if p in ("16-true", "bf16-true"):
        return HalfPrecision(p)
    return DoublePrecision() if p == "64-true" else Precision()


def run_model(module, loader: Iterable[dict], samples: int = 0, dropout: bool = True,
              device: torch.device | str | None = None, precision: Any = None, max_rows: int | None = None,
              split: str = "") -> EvalResult:
    """Predict every frame of ``loader`` (raw collated batches) with every head of ``module``: the stage's
    ``predict_step`` over :func:`~reloc.experiment.stages.sampling.run_batches`.

    ``samples`` 0 or 1: deterministic (centre crop, dropout off); ``> 1``: Bayesian sampling with that
    many random crops per frame, dropout active when ``dropout`` (see :mod:`reloc.experiment.stages.sampling`).
    ``device``: where to run (default: where the module is); ``precision``: Lightning's precision
    setting (``bf16-mixed`` autocast, ...). ``max_rows`` bounds the rows of one sampling pass.
    The module's device, train/eval mode and sampling setting are restored afterwards.
    """
    bayes = check_samples(samples, least=0) > 1
    old_device = next(module.parameters()).device
    device = torch.device(device) if device is not None else old_device
    was_training, old_sampling = module.training, module.sampling
    module.sampling = {"samples": samples, "dropout": dropout, "max_rows": max_rows}
    plugin = precision_plugin(precision, device)
    try:
        plugin.convert_module(module.to(device)).eval()
        module.on_predict_epoch_start()  # (a dual-stream stage binds its FrozenStreamCache)
        try:
            batches = run_batches(lambda b: module.predict_step(plugin.convert_input(b), 0), loader, device,
                                  plugin.forward_context)
        finally:
            module.on_predict_epoch_end()
    finally:
        module.sampling = old_sampling
        module.to(old_device)
        module.train(was_training)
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
        results[h] = HeadResult(pose=cols[0].numpy(), position_error_m=pos.numpy(), orientation_error_deg=ori.numpy(),
                                position_std_m=cols[1].numpy() if bayes else None,
                                orientation_std_deg=cols[2].numpy() if bayes else None)
    return EvalResult(
        paths=[p for b in batches for p in b["path"]],
        sequences=[s for b in batches for s in b["sequence"]],
        conditions=[c for b in batches for c in b["condition"]],
        gt=gt.numpy(),
        heads=results,
        samples=samples if bayes else 0,
        activations={k: torch.cat([b["activations"][k] for b in batches]).numpy() for k in batches[0]["activations"]},
    )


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
    refinement: dict[str, Any] = {"refined": np.array([r.refined for r in rs], bool), "start": [r.start for r in rs],
                                  "status": [r.status for r in rs], "time_s": np.array([r.time_s for r in rs])}
    refinement.update({k: np.array([r.fitness.get(k, np.nan) for r in rs], np.float64) for k in FITNESS_FIELDS})
    name = f"{result.primary}/refined"
    result.heads[name] = HeadResult(pose=pose, position_error_m=pos.numpy(), orientation_error_deg=ori.numpy(),
                                    refinement=refinement)
    return name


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


def write_outputs(result: EvalResult, out_dir: Path, meta: dict | None = None, report: ReportWriter | None = None,
                  train_xyz: np.ndarray | None = None, title: str | None = None) -> dict:
    """Write the predictions, the ``report`` writer's table and figures, and last ``metrics.json``.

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
        written, errors = report(result, metrics, out_dir, train_xyz=train_xyz, title=title)
        files.update(written)
        if errors:
            metrics["report_errors"] = errors
    metrics["files"] = files
    write_text(out_dir / METRICS_JSON, json.dumps(metrics, indent=2))
    return metrics


def module_meta(module, checkpoint: str | Path | None, split: str) -> dict:
    """Provenance of a stage module's evaluation."""
    model = module.hparams["model"]
    meta = {"checkpoint": str(checkpoint) if checkpoint is not None else None, "stage": module.stage_name,
            "model": model.get("name"), "backbone": model.get("backbone"), "inputs": dict(module.inputs),
            "split": split}
    if model.get("name") == "posenet":
        meta["input"] = model.get("input", "rgb")
    return meta


def log_test_metrics(loggers: Iterable, metrics: dict[str, dict[str, dict]], step: int = 0) -> None:
    """Log ``test/<head>/<condition>/median_{position_m,orientation_deg}`` to Lightning loggers."""
    flat = {f"test/{head}/{cond}/{k}": s[k] for head, per_cond in metrics.items() for cond, s in per_cond.items()
            for k in ("median_position_m", "median_orientation_deg")}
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


def evaluate_module(module, dm, out_dir: Path, checkpoint: str | Path | None = None,
                    device: torch.device | str | None = None, precision: Any = None, split: str = "test",
                    report: ReportWriter | None = None, samples: int = 0, dropout: bool = True,
                    max_rows: int | None = None, meta: dict | None = None, title: str | None = None,
                    refiner=None) -> dict:
    """Predict ``split`` of the data module ``dm`` with a stage module and write ``out_dir`` (predictions,
    ``metrics.json``, and the ``report`` writer's ``table.md`` and figures); returns the metrics payload.

    ``samples`` > 1: Bayesian sampling (that many random crops per frame, dropout active when ``dropout``;
    the crops follow the global seed). ``refiner``: a :class:`reloc.refine.Refiner` with its map (and thresholds):
    the primary head is also refined, as the head ``<primary>/refined``. ``meta``: provenance added to
    :func:`module_meta`'s; ``title``: of the report (default: the stage name), followed by the split and the
    sampling.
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
                   report: ReportWriter | None = None, **kwargs: Any) -> dict[str, dict[str, dict]]:
    """The end-of-stage evaluation of ``reloc.train``: :func:`evaluate_module` (``kwargs``: its ``checkpoint``,
    ``device``, ``precision``, ``samples``, ...) writes ``out_dir``'s predictions and metrics; the medians are
    logged to ``loggers`` at ``step``; returns ``{head: {"all" | condition: summary}}``.

    ``report``: the writer of ``table.md`` and the figures (:func:`reloc.report.evaluation.write_report`), used when
    one of ``loggers`` shows images (``logger=tensorboard|wandb|many``), which then get the figures
    (:func:`log_figures`).
    """
    from reloc.experiment.loggers import image_loggers

    loggers = list(loggers or ())
    report = report if image_loggers(loggers) else None
    metrics = evaluate_module(module, dm, out_dir, split=split, report=report, **kwargs)
    if report:
        try:
            log_figures(loggers, out_dir, metrics["files"], step, split)
        except Exception as e:  # a dashboard problem must not lose the stage's results
            log.error("could not log the figures of %s to the dashboards: %s: %s", out_dir, type(e).__name__, e)
    log_test_metrics(loggers, metrics["heads"], step)
    return metrics["heads"]
