"""Networks: backbones, PoseNet, the dual-stream CNN, pretrained loading, and ``build_model``.

A model config (``conf/model/*.yaml``) names its network by ``_target_``, which Hydra instantiates
(:func:`build_model`): :class:`PoseNet` itself, or :meth:`DualStream.build` for the dual-stream CNN::

    _target_: reloc.models.PoseNet
    name: posenet              # the stage vocabulary's model name (reloc.experiment.registry), not the network's
    backbone: googlenet        # googlenet | resnet18 | resnet34 | resnet50 | mobilenet_v3_small | efficientnet_lite0 | tiny
    pretrained: null           # null | imagenet | /path/to/state_dict.pt
    dropout: 0.5               # and every other PoseNet argument (aux_dropout, feat_dim, aux_heads, ...)

    _target_: reloc.models.DualStream.build
    name: dual_stream
    backbone: googlenet        # the PoseNet arguments both streams share; color: {...} / depth: {...} override per stream
    fusion: final              # final | regression1 | regression2
    fusion_dim: 4096

The keys of :data:`STAGE_KEYS` configure the stage that trains the network (its input, the depth
encoding, how the streams and the fusion layers start), not the network, and the stage gives the input
channels (``in_channels``; ``color_channels`` / ``depth_channels``). A key the target does not take is an
error naming it. ``model.hparams_dict`` is a config of the same form: ``build_model(model.hparams_dict,
load_pretrained=False)`` rebuilds the same architecture without touching pretrained files (the weights
come from a checkpoint).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from omegaconf import DictConfig

from reloc.common.config import to_plain

from .backbones import BACKBONES, Backbone, available_backbones, build_backbone, register_backbone
from .dual_stream import FUSION_POINTS, DualStream
from .regressors import (
    AuxPoseHead,
    FinalPoseHead,
    FusionHead,
    HEAD_LABELS,
    PoseRegressor,
    dropout_active,
    dropout_modules,
    head_label,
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
    "HEAD_LABELS",
    "head_label",
    "pick_device",
]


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


#: model config keys that configure the stage training the network, not the network (reloc.experiment.stages)
STAGE_KEYS = ("name", "input", "depth_encoding", "same_init", "fusion_init")
#: the network of a model config without ``_target_``, by its ``name``
NAMED_TARGETS = {"posenet": "reloc.models.PoseNet", "dual_stream": "reloc.models.DualStream.build"}


def to_plain_dict(cfg: Any) -> dict[str, Any]:
    """A plain (recursively converted) dict from a dict or an OmegaConf config."""
    if isinstance(cfg, DictConfig):
        return to_plain(cfg)
    if not isinstance(cfg, Mapping):
        raise TypeError(f"expected a mapping or an OmegaConf DictConfig, got {type(cfg).__name__}")
    return {k: to_plain_dict(v) if isinstance(v, (Mapping, DictConfig)) else v for k, v in cfg.items()}


def build_model(cfg: Any, *, load_pretrained: bool = True, **kwargs: Any) -> PoseNet | DualStream:
    """The network of a model config: Hydra instantiates its ``_target_`` with its keys other than
    :data:`STAGE_KEYS` and ``kwargs`` (the input channels a stage chose). ``load_pretrained=False`` sets every
    ``pretrained`` (the streams' too) to None. A bad key or value is a ``ValueError`` naming the target."""
    from hydra.errors import InstantiationException
    from hydra.utils import instantiate

    plain = to_plain_dict(cfg)
    cfg = {k: v for k, v in plain.items() if k not in STAGE_KEYS}
    cfg.setdefault("_target_", NAMED_TARGETS.get(plain.get("name")))
    if cfg["_target_"] is None:
        raise ValueError(f"model config {sorted(plain)}: no _target_ (reloc.models.PoseNet or reloc.models.DualStream.build)")
    if not load_pretrained:
        cfg["pretrained"] = None
        for stream in ("color", "depth"):
            if isinstance(cfg.get(stream), dict):
                cfg[stream] = {**cfg[stream], "pretrained": None}
    try:
        return instantiate(cfg, **kwargs, _convert_="all")
    except InstantiationException as e:
        raise ValueError(f"model config: {e.__cause__ or e}") from e
