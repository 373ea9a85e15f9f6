"""Evaluation of a checkpoint (``python -m reloc.evaluate [overrides]``, the app :mod:`reloc.evaluate`, over ``conf/evaluate.yaml``).

Given the same overrides as a training run (``experiment=...``, ``data.root=...``, ``name=...``, from
the same folder), it finds that run's final checkpoint by itself and evaluates it::

    python -m reloc.evaluate experiment=smoke                       # the last stage trained
    python -m reloc.evaluate +stage=separate                        # stage one's colour and depth streams
    python -m reloc.evaluate bayesian.samples=30                    # Bayesian dual-stream / Bayesian PoseNet
    python -m reloc.evaluate ckpt_path=/runs/x/finetune_all/best.ckpt split=val out_dir=/tmp/eval

Keys (besides every key of ``conf/train.yaml``, composed from the same config groups):

- ``ckpt_path``: a checkpoint to evaluate; ``null`` (default): ``${paths.exp_dir}/<stage>/final.ckpt``.
- ``+stage=<name>``: which stage's ``final.ckpt`` (the same syntax as training); default: the last one
  that exists, ``finetune_all`` > ``finetune_fc`` > ``separate`` for the dual-stream model, ``single``
  for a PoseNet. ``+stage=all`` means ``finetune_all``.
- ``split``: ``test`` (default), ``val`` or ``train``.
- ``bayesian.samples``: ``0`` or ``1`` deterministic (one centre crop, dropout off); ``N > 1`` keeps
  dropout active and averages ``N`` random crops per frame (the paper: 30), reporting per-frame
  uncertainty. ``bayesian.dropout: false`` samples crops only; ``bayesian.max_rows`` bounds one pass.
- ``out_dir``: default ``<checkpoint folder>/eval-<split>`` (for a found checkpoint
  ``${paths.exp_dir}/<stage>/eval-<split>``), with ``-bayes<N>`` when sampling and ``-<name>`` for a
  checkpoint not called ``final.ckpt``.
- ``report``: write ``table.md`` and the figures (default true) with the ``report`` writer the app hands in
  (:func:`reloc.report.evaluation.write_report`).

The model is rebuilt from the checkpoint's own metadata (model, encoding, crop), so ``model=`` /
``encoding=`` overrides matter only for finding the checkpoint. Outputs: see :mod:`reloc.scoring.scorer`.
End-of-training evaluation uses the same core, so a stage's ``metrics.json`` test medians and this
command's ``metrics.json`` agree exactly for the same checkpoint, data and machine.
"""

from __future__ import annotations

import logging
from pathlib import Path

import lightning as L
import numpy as np
import torch
from hydra.utils import instantiate
from omegaconf import DictConfig

from reloc.common.atomic import check_writable
from reloc.experiment.checkpoints import default_out_dir, find_checkpoint, load_module
from reloc.experiment.config_check import check_added_keys, check_config
from reloc.data.datamodule import precomputed_encoding
from reloc.scoring.refinement import stage_refiner
from reloc.models import pick_device
from reloc.scoring.scorer import ReportWriter, check_ground_truth, evaluate_module
from reloc.scoring.summary import evaluation_table

log = logging.getLogger("reloc.evaluate")

SPLITS = ("test", "val", "train")


def evaluate(cfg: DictConfig, overrides: list[str] | None = None, report: ReportWriter | None = None) -> dict:
    """Evaluate the configured checkpoint; writes the output folder (with ``cfg.report``, also ``report``'s table and
    figures) and returns its metrics payload."""
    check_added_keys(overrides)
    check_config(cfg, "reloc.evaluate")
    torch.set_float32_matmul_precision("high")  # as reloc.train does (same arithmetic on GPUs)
    split, samples = cfg.split, cfg.bayesian.samples  # typed: reloc.common.options.EvaluateOptions
    if split not in SPLITS:
        raise ValueError(f"split={split!r}: expected one of {', '.join(SPLITS)}")
    if samples < 0:
        raise ValueError(f"bayesian.samples={samples}: expected 0 (deterministic) or a number of samples")
    ckpt, _ = find_checkpoint(cfg, overrides)
    module = load_module(ckpt, cfg)
    out_dir = Path(cfg.out_dir).expanduser() if cfg.out_dir else default_out_dir(ckpt, split, samples)
    out_dir = check_writable(out_dir.resolve(), "set out_dir=... to a writable folder")

    dm = instantiate(cfg.data, _recursive_=False)
    dm.use_encoding(precomputed_encoding(module, cfg.encoding.precompute))
    ds = dm.dataset(split)
    if module.inputs.get("encoding"):
        ds.require_depth(f"the {module.stage_name!r} checkpoint {ckpt} (depth encoding {module.inputs['encoding']!r})")
    frames = getattr(ds, "frames", None)
    if frames:
        check_ground_truth(np.stack([np.asarray(f.pose, dtype=np.float64) for f in frames]),
                           [str(f.color_path) for f in frames], where=f"split {split!r} of {dm.scene_root}")
    L.seed_everything(cfg.seed, verbose=False)  # the random crops of Bayesian sampling
    device = pick_device(cfg.trainer.get("accelerator", "auto"))
    log.info("evaluating %s (stage %s) on %d %s frames on %s%s", ckpt, module.stage_name, len(ds), split, device,
             f" with {samples} samples per frame" if samples > 1 else "")
    # the stage's map and thresholds (made when it trained; made here for a checkpoint without them)
    refiner = stage_refiner(cfg.get("refine"), module, dm, Path(ckpt).parent, device=device,
                            precision=cfg.trainer.get("precision"))
    metrics = evaluate_module(
        module, dm, out_dir, checkpoint=ckpt, device=device, precision=cfg.trainer.get("precision"), split=split,
        refiner=refiner,
        report=report if cfg.report else None, samples=samples, dropout=cfg.bayesian.dropout,
        max_rows=cfg.bayesian.max_rows, meta={"name": cfg.name, "data": str(dm.scene_root), "device": str(device)},
        title=f"{cfg.name} · {module.stage_name}",
    )
    print(f"\nEvaluation of {ckpt} on the {split} split ({cfg.data.source} data) -> {out_dir}\n"
          f"{evaluation_table(metrics)}\n", flush=True)
    return metrics
