"""Evaluation entry point: ``python -m reloc.evaluate [overrides]`` (a Hydra app over ``conf/evaluate.yaml``).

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
- ``report``: write ``table.md`` and the figures (default true).

The model is rebuilt from the checkpoint's own metadata (model, encoding, crop), so ``model=`` /
``encoding=`` overrides matter only for finding the checkpoint. Outputs: see :mod:`reloc.evaluation`.
End-of-training evaluation uses the same core, so a stage's ``metrics.json`` test medians and this
command's ``metrics.json`` agree exactly for the same checkpoint, data and machine.
"""

from __future__ import annotations

import logging
import shlex
from pathlib import Path

import hydra
import lightning as L
import numpy as np
import torch
from hydra.utils import instantiate
from omegaconf import DictConfig

from reloc.atomic import check_writable
from reloc.checkpoints import CheckpointError, read_checkpoint
from reloc.cli import errors_logged, task_overrides
from reloc.config_check import check_added_keys, check_config
from reloc.data.datamodule import precomputed_encoding
from reloc.evaluation import (
    EvaluationError,
    check_ground_truth,
    evaluate_module,
    format_summary,
    pick_device,
)
from reloc.paths import CONF_DIR
from reloc.stages.base import to_container
from reloc.stages.modules import STAGES

log = logging.getLogger("reloc.evaluate")

#: the stages whose final checkpoint is picked by default, most trained first
DUAL_ORDER = ("finetune_all", "finetune_fc", "separate")
SPLITS = ("test", "val", "train")
#: keys that only evaluation has (left out of the training command it suggests)
EVAL_ONLY_KEYS = ("ckpt_path", "split", "out_dir", "bayesian", "report", "hydra")
_PRETRAINED_KEYS = ("pretrained", "color_pretrained", "depth_pretrained")


def requested_stage(cfg: DictConfig) -> str | None:
    """The stage asked for with ``+stage=`` (``None``: the default choice)."""
    st = cfg.get("stage")
    if st is None:
        return None
    name = st if isinstance(st, str) else st.get("name")
    if name not in (*STAGES, "all"):
        raise ValueError(f"stage {name!r}: expected one of {', '.join((*STAGES, 'all'))}")
    return name


def train_command(cfg: DictConfig, overrides: list[str] | None, stage: str | None) -> str:
    """The training command that writes the checkpoint this evaluation looks for."""
    if overrides is None:
        keep = [f"name={cfg.name}"]
    else:
        keep = [o for o in overrides if o.lstrip("+~").split("=", 1)[0].split(".")[0] not in EVAL_ONLY_KEYS]
    if stage and not any(o.lstrip("+~").startswith("stage=") for o in keep):
        keep.append(f"+stage={stage}")
    return " ".join(["python -m reloc.train", *(shlex.quote(o) for o in keep)])


def find_checkpoint(cfg: DictConfig, overrides: list[str] | None = None) -> tuple[Path, bool]:
    """``(checkpoint, found)``: ``ckpt_path`` (``found=False``) or the run's ``final.ckpt`` (``True``)."""
    if cfg.get("ckpt_path"):
        path = Path(str(cfg.ckpt_path)).expanduser()
        if not path.is_file():
            raise FileNotFoundError(f"ckpt_path={path}: no such checkpoint file")
        return path.resolve(), False
    exp_dir = Path(cfg.paths.exp_dir).expanduser().resolve()
    stage = requested_stage(cfg)
    if stage == "all":
        candidates: tuple[str, ...] = ("finetune_all",)
    elif stage:
        candidates = (stage,)
    else:
        candidates = DUAL_ORDER if cfg.model.name == "dual_stream" else ("single",)
    for s in candidates:
        path = exp_dir / s / "final.ckpt"
        if path.is_file():
            return path, True
    looked = ", ".join(str(exp_dir / s / "final.ckpt") for s in candidates)
    raise FileNotFoundError(
        f"no trained checkpoint for experiment {cfg.name!r} (looked for {looked}). It is written by "
        f"`{train_command(cfg, overrides, stage)}` run from this folder ({Path.cwd()}); "
        "or name a checkpoint with ckpt_path=/path/to/final.ckpt"
    )


def load_module(path: Path, cfg: DictConfig | None = None):
    """Rebuild the stage module a reloc checkpoint holds and load its weights (``CheckpointError`` if it cannot)."""
    ckpt = read_checkpoint(path)
    meta = ckpt["reloc"]
    stage = meta.get("stage")
    if stage not in STAGES:
        raise CheckpointError(f"{path}: a checkpoint of stage {stage!r}, which is none of {', '.join(STAGES)}")
    hp = ckpt.get("hyper_parameters") or {}
    model_cfg = dict(meta["model"])
    # the weights come from the checkpoint: do not look for pretrained files (they may not be on this machine)
    pretrained = {k: model_cfg[k] for k in _PRETRAINED_KEYS if model_cfg.get(k)}
    model_cfg.update({k: None for k in pretrained})
    loss = hp.get("loss") or (to_container(cfg.loss) if cfg is not None else {"kind": "euclidean"})
    crop = hp.get("crop", cfg.crop if cfg is not None else 224)
    try:
        module = STAGES[stage](model=model_cfg, encoding=meta["encoding"], loss=loss, crop=crop,
                               short_side=meta.get("short_side", hp.get("short_side")))
    except (ValueError, KeyError, TypeError) as e:
        raise CheckpointError(f"{path}: cannot rebuild its {stage!r} model ({type(e).__name__}: {e})") from e
    module.hparams.model.update(pretrained)
    module.match_input_norm()  # colour normalised as in training (pretrained weights expect their own)
    if module.inputs != meta.get("inputs"):
        raise CheckpointError(f"{path}: records inputs {meta.get('inputs')}, but its model config gives {module.inputs}")
    try:
        module.load_state_dict(ckpt["state_dict"], strict=True)
    except RuntimeError as e:
        raise CheckpointError(f"{path}: weights do not fit the model it describes ({e})") from e
    return module


def default_out_dir(ckpt: Path, split: str, samples: int, prefix: str = "eval") -> Path:
    """``<checkpoint folder>/<prefix>-<split>[-bayes<N>][-<checkpoint name unless final>]`` (``reloc.predict``:
    prefix ``predict``, the input folder's name for the split)."""
    name = f"{prefix}-{split}"
    if samples > 1:
        name += f"-bayes{samples}"
    if ckpt.stem != "final":
        name += f"-{ckpt.stem}"
    return ckpt.parent / name


def evaluate(cfg: DictConfig, overrides: list[str] | None = None) -> dict:
    """Evaluate the configured checkpoint; writes the output folder and returns its metrics payload."""
    check_added_keys(overrides)
    check_config(cfg, "reloc.evaluate")
    torch.set_float32_matmul_precision("high")  # as reloc.train does (same arithmetic on GPUs)
    split = str(cfg.get("split", "test"))
    if split not in SPLITS:
        raise ValueError(f"split={split!r}: expected one of {', '.join(SPLITS)}")
    bcfg = cfg.get("bayesian") or {}
    samples = int(bcfg.get("samples", 0) or 0)
    if samples < 0:
        raise ValueError(f"bayesian.samples={samples}: expected 0 (deterministic) or a number of samples")
    ckpt, _ = find_checkpoint(cfg, overrides)
    module = load_module(ckpt, cfg)
    out_dir = Path(str(cfg.out_dir)).expanduser() if cfg.get("out_dir") else default_out_dir(ckpt, split, samples)
    out_dir = check_writable(out_dir.resolve(), "set out_dir=... to a writable folder")

    dm = instantiate(cfg.data, _recursive_=False)
    dm.use_encoding(precomputed_encoding(module, cfg.encoding.get("precompute", True)))
    ds = dm.dataset(split)
    if module.inputs.get("encoding"):
        ds.require_depth(f"the {module.stage_name!r} checkpoint {ckpt} (depth encoding {module.inputs['encoding']!r})")
    frames = getattr(ds, "frames", None)
    if frames:
        check_ground_truth(np.stack([np.asarray(f.pose, dtype=np.float64) for f in frames]),
                           [str(f.color_path) for f in frames], where=f"split {split!r} of {dm.scene_root}")
    L.seed_everything(int(cfg.get("seed", 0)), verbose=False)  # the random crops of Bayesian sampling
    device = pick_device(cfg.trainer.get("accelerator", "auto"))
    log.info("evaluating %s (stage %s) on %d %s frames on %s%s", ckpt, module.stage_name, len(ds), split, device,
             f" with {samples} samples per frame" if samples > 1 else "")
    metrics = evaluate_module(
        module, dm, out_dir, checkpoint=ckpt, device=device, precision=cfg.trainer.get("precision"), split=split,
        report=bool(cfg.get("report", True)), samples=samples, dropout=bool(bcfg.get("dropout", True)),
        max_rows=bcfg.get("max_rows"), meta={"name": cfg.name, "data": str(dm.scene_root), "device": str(device)},
        title=f"{cfg.name} · {module.stage_name}",
    )
    print(f"\nEvaluation of {ckpt} on the {split} split ({cfg.data.source} data) -> {out_dir}\n"
          f"{format_summary(metrics)}\n", flush=True)
    return metrics


@hydra.main(config_path=str(CONF_DIR), config_name="evaluate", version_base="1.3")
def main(cfg: DictConfig) -> float:
    with errors_logged(log, CheckpointError, EvaluationError, FileNotFoundError, PermissionError, ValueError):
        metrics = evaluate(cfg, task_overrides())
    return float(metrics["heads"][metrics["primary_head"]]["all"]["median_position_m"])


if __name__ == "__main__":
    main()
