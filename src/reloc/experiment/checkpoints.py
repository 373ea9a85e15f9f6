"""Stage modules and their checkpoints: a stage module built from a run's config or from a checkpoint, our checkpoint metadata, finding and checked loading."""

from __future__ import annotations

import shlex
from pathlib import Path

import torch
from hydra.utils import instantiate
from omegaconf import DictConfig

from reloc.experiment.layout import EVAL_PREFIX, FINAL, ExperimentLayout, eval_folder_name, stage_dir_of
from reloc.experiment.registry import ALL, DUAL_ORDER, FINAL_ORDER, PIPELINE, STAGE_NAMES
from reloc.common.config import to_plain
from reloc.experiment.stages.modules import STAGES


class CheckpointError(ValueError):
    """A checkpoint that is missing, not ours, or of another model/encoding."""


def resolve_checkpoint(path: str | Path) -> Path:
    """A checkpoint file from ``path``: the file itself; a stage folder's ``final.ckpt``; or, for an experiment
    (run) folder, the ``final.ckpt`` of its last trained stage (:data:`reloc.experiment.registry.FINAL_ORDER`,
    as ``reloc.evaluate`` picks it). Anything else raises :class:`CheckpointError` saying what was looked for."""
    path = Path(path).expanduser()
    if path.is_file():
        return path
    if not path.is_dir():
        raise CheckpointError(f"{path}: no such checkpoint file or run folder")
    layout = ExperimentLayout(path)
    candidates = [path / FINAL] + [layout.final(s) for s in FINAL_ORDER]
    for c in candidates:
        if c.is_file():
            return c
    raise CheckpointError(
        f"{path}: a folder without a trained checkpoint (looked for {FINAL} in it and in its "
        f"{', '.join(FINAL_ORDER)} stage folders); name the checkpoint file, e.g. {layout.final(FINAL_ORDER[0])}"
    )


def read_checkpoint(path: str | Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False, mmap=True)  # tensors read when used
    except Exception as e:  # truncated or not a torch file
        raise CheckpointError(
            f"{path}: not a readable PyTorch checkpoint ({type(e).__name__}: {e}); the file is damaged or truncated "
            "(e.g. a copy that did not finish): copy it again, or delete it and train that stage again"
        ) from e
    if not isinstance(ckpt, dict) or "reloc" not in ckpt or "state_dict" not in ckpt:
        raise CheckpointError(f"{path}: not a reloc checkpoint (no 'reloc' metadata); it was not written by reloc.train")
    return ckpt


#: model keys that must agree between a checkpoint and the model it is loaded into
_ARCH_KEYS = ("name", "backbone", "fusion_dim")


def check_compatible(ckpt: dict, path, model_cfg: dict, inputs: dict, allow_fusion_change: bool) -> None:
    """Raise a CheckpointError naming the first difference between a checkpoint and the target model."""
    meta = ckpt["reloc"]
    src_model, src_inputs = meta["model"], meta["inputs"]
    for k in _ARCH_KEYS:
        if src_model.get(k) != model_cfg.get(k):
            raise CheckpointError(
                f"{path}: holds a model with {k}={src_model.get(k)!r}, but this run builds {k}={model_cfg.get(k)!r} "
                f"(stage {meta['stage']!r} checkpoint); use the same model config or another checkpoint"
            )
    if src_inputs != inputs:
        raise CheckpointError(
            f"{path}: was trained with inputs {src_inputs} (depth encoding {src_inputs.get('encoding')!r}), "
            f"but this run uses {inputs}; use encoding={src_inputs.get('encoding')} or another checkpoint"
        )
    if not allow_fusion_change and src_model.get("fusion") != model_cfg.get("fusion"):
        raise CheckpointError(
            f"{path}: fusion point {src_model.get('fusion')!r} differs from this run's {model_cfg.get('fusion')!r}"
        )


#: the fusion head's pose prior (reloc.models.regressors.set_pose_prior), kept from a stage-one checkpoint
_FUSION_PRIOR = ("fusion.pose.xyz_mean", "fusion.pose.xyz_scale", "fusion.pose.wpqr.bias", "fusion.pose.wpqr_scale")


def load_weights(module, path: str | Path, from_stages: tuple[str, ...]) -> dict:
    """Load a previous stage's weights into ``module`` (a stage LightningModule), after checking them.

    The fusion layers are taken from the checkpoint only when it came from a stage that trained them
    (stage one leaves them untrained, and its checkpoint may be reused with another fusion point).
    """
    ckpt = read_checkpoint(path)
    meta = ckpt["reloc"]
    if meta["stage"] not in from_stages:
        raise CheckpointError(
            f"{path}: is a {meta['stage']!r} checkpoint; stage {module.stage_name!r} starts from one of {list(from_stages)}"
        )
    trained_fusion = meta["stage"] != "separate"
    check_compatible(ckpt, path, module.hparams.model, module.inputs, allow_fusion_change=not trained_fusion)
    state = {k[len("model."):]: v for k, v in ckpt["state_dict"].items() if k.startswith("model.")}
    if not trained_fusion:  # only the fusion regressor's pose prior (set before stage one; any fusion point)
        state = {k: v for k, v in state.items() if not k.startswith("fusion.") or k in _FUSION_PRIOR}
    missing, unexpected = module.model.load_state_dict(state, strict=False)
    missing = [k for k in missing if trained_fusion or not k.startswith("fusion.")]
    if missing or unexpected:
        raise CheckpointError(f"{path}: weights do not fit the model (missing {missing[:5]}, unexpected {unexpected[:5]})")
    crit = {k[len("criterion."):]: v for k, v in ckpt["state_dict"].items() if k.startswith("criterion.")}
    if crit and hasattr(module, "criterion"):
        module.criterion.load_state_dict(crit, strict=False)
    return meta


#: keys that only evaluation has (left out of the training command it suggests)
EVAL_ONLY_KEYS = ("ckpt_path", "split", "out_dir", "bayesian", "report", "hydra")
_PRETRAINED_KEYS = ("pretrained", "color_pretrained", "depth_pretrained")


def requested_stage(cfg: DictConfig) -> str | None:
    """The stage asked for with ``+stage=`` (``None``: the default choice)."""
    st = cfg.get("stage")
    if st is None:
        return None
    name = st if isinstance(st, str) else st.get("name")
    if name not in (*STAGE_NAMES, ALL):
        raise ValueError(f"stage {name!r}: expected one of {', '.join((*STAGE_NAMES, ALL))}")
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
    layout = ExperimentLayout(Path(cfg.paths.exp_dir).expanduser().resolve())
    stage = requested_stage(cfg)
    if stage == ALL:
        candidates: tuple[str, ...] = (PIPELINE[-1],)
    elif stage:
        candidates = (stage,)
    else:
        candidates = DUAL_ORDER if cfg.model.name == "dual_stream" else ("single",)
    for s in candidates:
        path = layout.final(s)
        if path.is_file():
            return path, True
    looked = ", ".join(str(layout.final(s)) for s in candidates)
    raise FileNotFoundError(
        f"no trained checkpoint for experiment {cfg.name!r} (looked for {looked}). It is written by "
        f"`{train_command(cfg, overrides, stage)}` run from this folder ({Path.cwd()}); "
        f"or name a checkpoint with ckpt_path=/path/to/{FINAL}"
    )


def staged(cfg: DictConfig, key: str, name: str) -> dict | None:
    """The augmentation settings ``cfg[key]`` for stage ``name`` without their ``stages`` list, or None where they
    are off or ``<key>.stages`` does not name this stage (no ``stages``: every stage)."""
    da = to_plain(cfg.get(key))
    if not da:
        return None
    stages = da.pop("stages", None)
    return da if stages is None or name in stages else None


def build_module(cfg: DictConfig, name: str):
    """A new stage module ``name`` to train, from the run's config (:func:`load_module` rebuilds one from a
    checkpoint)."""
    extra = {"same_init": cfg.model.get("same_init", True)} if name == "separate" else {}
    if name == "finetune_all":
        extra["freeze_bn"] = bool(cfg.stages[name].get("freeze_bn", False))
    return STAGES[name](
        model=cfg.model, encoding=cfg.encoding, loss=cfg.loss, optimizer=instantiate(cfg.optimizer),
        scheduler=instantiate(cfg.scheduler) if cfg.get("scheduler") else None, crop=cfg.crop,
        lr_scale=cfg.stages[name].lr_scale, fail_on_nonfinite=cfg.fail_on_nonfinite,
        short_side=cfg.data.get("short_side"), augment=cfg.get("augment"),
        depth_augment=staged(cfg, "depth_augment", name), occlude=staged(cfg, "occlude", name),
        crop_pose=cfg.crop_pose, **extra,
    )


def load_module(path: Path, cfg: DictConfig | None = None):
    """The stage module a reloc checkpoint holds, with its weights: Lightning's ``load_from_checkpoint`` of the
    checkpoint's stage class, with the model rebuilt from the checkpoint's own ``reloc`` metadata
    (``CheckpointError`` naming the file if it cannot)."""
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
    init = {"model": model_cfg, "encoding": meta["encoding"], "short_side": meta.get("short_side", hp.get("short_side")),
            "augment": None, "depth_augment": None, "occlude": None}  # evaluation and prediction never augment
    if not hp.get("loss"):  # a checkpoint that records no loss
        init["loss"] = to_plain(cfg.loss) if cfg is not None else {"_target_": "reloc.models.losses.EuclideanLoss"}
    if "crop" not in hp:
        init["crop"] = cfg.crop if cfg is not None else 224
    if "pytorch-lightning_version" not in ckpt:
        raise CheckpointError(f"{path}: has reloc metadata but is not a Lightning checkpoint (no "
                              "'pytorch-lightning_version'); it was not written by reloc.train")
    del ckpt  # memory-mapped: only its metadata was read; Lightning loads the weights
    try:
        module = STAGES[stage].load_from_checkpoint(path, map_location="cpu", strict=True, weights_only=False, **init)
    except RuntimeError as e:
        raise CheckpointError(f"{path}: weights do not fit the model it describes ({e})") from e
    except (ValueError, KeyError, TypeError) as e:
        raise CheckpointError(f"{path}: cannot rebuild its {stage!r} model ({type(e).__name__}: {e})") from e
    module.hparams.model.update(pretrained)
    module.match_input_norm()  # colour normalised as in training (pretrained weights expect their own)
    if module.inputs != meta.get("inputs"):
        raise CheckpointError(f"{path}: records inputs {meta.get('inputs')}, but its model config gives {module.inputs}")
    return module


def default_out_dir(ckpt: Path, split: str, samples: int, prefix: str = EVAL_PREFIX) -> Path:
    """``<checkpoint folder>/<prefix>-<split>[-bayes<N>][-<checkpoint name unless final>]`` (``reloc.predict``:
    prefix ``predict``, the input folder's name for the split; :func:`reloc.experiment.layout.eval_folder_name`)."""
    return stage_dir_of(ckpt) / eval_folder_name(split, samples, Path(ckpt).stem, prefix)
