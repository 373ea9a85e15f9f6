"""Networks: backbones, PoseNet, the dual-stream CNN, pretrained loading, and ``build_model``.

``build_model(cfg)`` takes a plain dict or an OmegaConf config:

PoseNet (``name: posenet``)::

    name: posenet
    backbone: googlenet        # googlenet | resnet18 | resnet34 | resnet50 | mobilenet_v3_small | mobilenet_v3_large | tiny
    in_channels: 3             # 3 RGB, 4 RGB+single depth, 6 RGB+MND, 1 or 3 a depth encoding alone
    pretrained: null           # null | imagenet (local torch hub cache only) | /path/to/state_dict.pt
    dropout: 0.5               # final head
    aux_dropout: 0.7           # auxiliary heads
    feat_dim: 2048             # place feature vector
    aux_fc_dim: 1024
    aux_conv_dim: 128
    aux_heads: true
    first_conv_mode: mean      # mean | scaled (pretrained first-conv channel adaptation)

Dual stream (``name: dual_stream``): the keys above apply to both streams, with per-stream
overrides ``color_backbone``/``depth_backbone``, ``color_pretrained``/``depth_pretrained``,
``color_channels`` (default 3) / ``depth_channels`` (default 3), or whole nested ``color: {...}``
/ ``depth: {...}`` PoseNet configs (what ``DualStream.hparams_dict`` holds); plus::

    fusion: final              # final | regression1 | regression2
    fusion_dim: 4096
    fusion_dropout: 0.5        # default: the value of `dropout`
    concat_dropout: 0.0

Metadata keys ``encoding``, ``color_encoding``, ``depth_encoding`` and ``meta`` are not used by
the networks but kept in ``model.hparams_dict`` so checkpoints record what they hold. Unknown
keys are an error (typos). ``build_model(model.hparams_dict, load_pretrained=False)`` rebuilds
the same architecture without touching pretrained files (the weights come from a checkpoint).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from .backbones import BACKBONES, Backbone, available_backbones, build_backbone, register_backbone
from .dual_stream import FUSION_POINTS, DualStream
from .regressors import (
    AuxPoseHead,
    FinalPoseHead,
    FusionHead,
    PoseRegressor,
    dropout_active,
    dropout_modules,
    set_dropout,
    set_pose_prior,
)
from .posenet import PoseNet, predict_pose
from .pretrained import (
    LoadReport,
    PretrainedWeightsNotFound,
    adapt_first_conv_weight,
    imagenet_cache_path,
    load_state_dict_into,
)

__all__ = [
    "BACKBONES",
    "Backbone",
    "available_backbones",
    "build_backbone",
    "register_backbone",
    "PoseNet",
    "DualStream",
    "FUSION_POINTS",
    "AuxPoseHead",
    "FinalPoseHead",
    "FusionHead",
    "PoseRegressor",
    "set_dropout",
    "set_pose_prior",
    "dropout_active",
    "dropout_modules",
    "predict_pose",
    "LoadReport",
    "PretrainedWeightsNotFound",
    "adapt_first_conv_weight",
    "imagenet_cache_path",
    "load_state_dict_into",
    "build_model",
    "to_plain_dict",
]

#: PoseNet constructor keys (and their defaults)
POSENET_DEFAULTS: dict[str, Any] = {
    "backbone": "googlenet",
    "in_channels": 3,
    "pretrained": None,
    "dropout": 0.5,
    "aux_dropout": 0.7,
    "feat_dim": 2048,
    "aux_fc_dim": 1024,
    "aux_conv_dim": 128,
    "aux_heads": True,
    "first_conv_mode": "mean",
}
#: dual-stream keys besides the shared PoseNet keys
DUAL_DEFAULTS: dict[str, Any] = {"fusion": "final", "fusion_dim": 4096, "fusion_dropout": None, "concat_dropout": 0.0}
_DUAL_STREAM_KEYS = {
    "color_backbone", "depth_backbone", "color_pretrained", "depth_pretrained",
    "color_channels", "depth_channels", "color", "depth",
}  # fmt: skip
META_KEYS = ("encoding", "color_encoding", "depth_encoding", "meta")


def to_plain_dict(cfg: Any) -> dict[str, Any]:
    """A plain (recursively converted) dict from a dict or an OmegaConf config."""
    try:
        from omegaconf import DictConfig, OmegaConf

        if isinstance(cfg, DictConfig):
            return OmegaConf.to_container(cfg, resolve=True)  # type: ignore[return-value]
    except ImportError:  # pragma: no cover
        pass
    if not isinstance(cfg, Mapping):
        raise TypeError(f"expected a mapping or an OmegaConf DictConfig, got {type(cfg).__name__}")
    return {k: to_plain_dict(v) if _is_mapping(v) else v for k, v in cfg.items()}


def _is_mapping(v: Any) -> bool:
    if isinstance(v, Mapping):
        return True
    try:
        from omegaconf import DictConfig

        return isinstance(v, DictConfig)
    except ImportError:  # pragma: no cover
        return False


def _check_keys(cfg: Mapping[str, Any], allowed: set[str], what: str) -> None:
    unknown = sorted(set(cfg) - allowed)
    if unknown:
        raise ValueError(f"{what}: unknown config keys {unknown}; allowed: {sorted(allowed)}")


def _posenet_kwargs(cfg: Mapping[str, Any], load_pretrained: bool) -> dict[str, Any]:
    kw = {k: cfg.get(k, v) for k, v in POSENET_DEFAULTS.items()}
    if not load_pretrained:
        kw["pretrained"] = None
    return kw


def build_model(cfg: Any, *, load_pretrained: bool = True) -> PoseNet | DualStream:
    """Build a ``PoseNet`` or ``DualStream`` from a config (see the module docstring for the keys)."""
    cfg = to_plain_dict(cfg)
    name = str(cfg.get("name", "posenet")).lower()
    meta = {k: cfg[k] for k in META_KEYS if k in cfg}
    if name == "posenet":
        _check_keys(cfg, {"name", *POSENET_DEFAULTS, *META_KEYS}, "posenet")
        model: PoseNet | DualStream = PoseNet(**_posenet_kwargs(cfg, load_pretrained))
    elif name in ("dual_stream", "dualstream", "dual"):
        _check_keys(cfg, {"name", *POSENET_DEFAULTS, *DUAL_DEFAULTS, *_DUAL_STREAM_KEYS, *META_KEYS}, "dual_stream")
        if "in_channels" in cfg:
            raise ValueError("dual_stream: use color_channels / depth_channels, not in_channels")
        shared = {k: cfg[k] for k in POSENET_DEFAULTS if k in cfg}
        streams = {}
        for s in ("color", "depth"):
            scfg = dict(shared)
            scfg["in_channels"] = cfg.get(f"{s}_channels", 3)
            for key in ("backbone", "pretrained"):
                if f"{s}_{key}" in cfg:
                    scfg[key] = cfg[f"{s}_{key}"]
            nested = cfg.get(s)
            if nested is not None:
                nested = dict(nested)
                nested.pop("name", None)
                _check_keys(nested, set(POSENET_DEFAULTS), f"dual_stream.{s}")
                scfg.update(nested)
            streams[s] = PoseNet(**_posenet_kwargs(scfg, load_pretrained))
        fusion_dropout = cfg.get("fusion_dropout")
        if fusion_dropout is None:
            fusion_dropout = cfg.get("dropout", 0.5)
        model = DualStream(
            streams["color"],
            streams["depth"],
            fusion=cfg.get("fusion", DUAL_DEFAULTS["fusion"]),
            fusion_dim=int(cfg.get("fusion_dim", DUAL_DEFAULTS["fusion_dim"])),
            dropout=float(fusion_dropout),
            concat_dropout=float(cfg.get("concat_dropout", DUAL_DEFAULTS["concat_dropout"])),
        )
    else:
        raise ValueError(f"unknown model name {name!r}; expected 'posenet' or 'dual_stream'")
    model.hparams_dict.update(meta)
    return model
