"""PoseNet (Kendall et al., ICCV 2015): a backbone with three pose regressors.

Used for every single-stream network of the paper: RGB (3 channels), early fusion RGB + single
depth (4), RGB + MND (6), and a depth encoding alone (1 or 3): only ``in_channels`` changes.

``forward(x)`` returns a dict:

- ``"pose"``: ``(B, 7)`` from the final head, ``(x, y, z, qw, qx, qy, qz)`` with the *raw*
  (unnormalised) quaternion, as the losses want it; :meth:`PoseNet.predict` /
  :func:`predict_pose` normalise it with :func:`reloc.common.geometry.normalize_pose`.
- ``"feat"``: ``(B, feat_dim)`` (2048) place feature vector, after its ReLU, before dropout.
- ``"aux"``: list of the two auxiliary poses ``[reg1, reg2]``, each ``(B, 7)`` raw; computed in
  training mode (or with ``aux=True``), else an empty list.
- ``"reg1_feat"``, ``"reg2_feat"``: ``(B, aux_fc_dim)`` (1024) FC features of the two
  auxiliary heads, present whenever those heads ran (training, ``aux=True`` or ``features=True``).
- ``"taps"``: the backbone's tap dict (``reg1``, ``reg2``, ``final``, ``final_map``), only with
  ``taps=True`` (activation figures).

Submodules: ``backbone``, ``aux1``, ``aux2`` (:class:`~reloc.models.regressors.AuxPoseHead`, None with
``aux_heads=False``) and ``head`` (:class:`~reloc.models.regressors.FinalPoseHead`).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor, nn

from reloc.common.geometry import normalize_pose
from .backbones import build_backbone
from .regressors import AuxPoseHead, FinalPoseHead

__all__ = ["PoseNet", "predict_pose"]


def predict_pose(out: Mapping[str, Tensor] | Tensor) -> Tensor:
    """The normalised pose (quaternion unit, ``qw >= 0``) of a model output dict or raw ``(B, 7)``."""
    pose = out["pose"] if isinstance(out, Mapping) else out
    return normalize_pose(pose)


def _describe_pretrained(pretrained: Any) -> Any:
    if pretrained is None or isinstance(pretrained, (str, bool)):
        return pretrained
    if isinstance(pretrained, Mapping):
        return "<state dict>"
    return str(pretrained)


class PoseNet(nn.Module):
    """Backbone + auxiliary heads on ``reg1``/``reg2`` + final head (see the module docstring).

    Args:
        backbone: registry name (``googlenet``, ``resnet18``/``34``/``50``, ``mobilenet_v3_small``,
            ``mobilenet_v3_large``, ``tiny``).
        in_channels: input channels (1, 3, 4, 6, ...).
        pretrained: None, ``"imagenet"`` (local torch hub cache only) or a local state-dict path,
            loaded into the backbone (see :func:`~reloc.models.backbones.build_backbone`).
        dropout: dropout of the final head (PoseNet: 0.5).
        aux_dropout: dropout of the auxiliary heads (PoseNet: 0.7).
        feat_dim: size of the place feature vector (2048).
        aux_fc_dim, aux_conv_dim: auxiliary head FC (1024) and 1x1 conv (128) sizes.
        aux_heads: build the auxiliary heads (needed for aux losses and regression1/2 fusion).
        first_conv_mode: pretrained first-conv channel adaptation, ``"mean"`` or ``"scaled"``.
    """

    def __init__(
        self,
        backbone: str = "googlenet",
        in_channels: int = 3,
        pretrained: Any = None,
        dropout: float = 0.5,
        aux_dropout: float = 0.7,
        feat_dim: int = 2048,
        aux_fc_dim: int = 1024,
        aux_conv_dim: int = 128,
        aux_heads: bool = True,
        first_conv_mode: str = "mean",
    ) -> None:
        super().__init__()
        self.backbone = build_backbone(backbone, in_channels, pretrained=pretrained, first_conv_mode=first_conv_mode)
        ch = self.backbone.channels
        if aux_heads:
            self.aux1 = AuxPoseHead(ch["reg1"], aux_conv_dim, aux_fc_dim, aux_dropout)
            self.aux2 = AuxPoseHead(ch["reg2"], aux_conv_dim, aux_fc_dim, aux_dropout)
        else:
            self.aux1 = None
            self.aux2 = None
        self.head = FinalPoseHead(ch["final"], feat_dim, dropout)
        self.in_channels = int(in_channels)
        self.feat_dim = int(feat_dim)
        self.aux_fc_dim = int(aux_fc_dim)
        self.has_aux_heads = bool(aux_heads)
        #: the constructor arguments; ``reloc.models.build_model(model.hparams_dict)`` rebuilds the model
        self.hparams_dict: dict[str, Any] = {
            "_target_": "reloc.models.PoseNet",
            "name": "posenet",
            "backbone": self.backbone.name,
            "in_channels": self.in_channels,
            "pretrained": _describe_pretrained(pretrained),
            "dropout": float(dropout),
            "aux_dropout": float(aux_dropout),
            "feat_dim": self.feat_dim,
            "aux_fc_dim": self.aux_fc_dim,
            "aux_conv_dim": int(aux_conv_dim),
            "aux_heads": self.has_aux_heads,
            "first_conv_mode": first_conv_mode,
        }

    @property
    def pretrained_report(self):
        """The :class:`~reloc.models.pretrained.LoadReport` of the backbone's pretrained weights, or None."""
        return self.backbone.pretrained_report

    @property
    def first_conv_key(self) -> str:
        return "backbone." + self.backbone.first_conv_key

    def forward(self, x: Tensor, *, aux: bool | None = None, features: bool = False, taps: bool = False) -> dict[str, Any]:
        """See the module docstring. ``aux`` defaults to ``self.training``."""
        t = self.backbone(x)
        pose, feat = self.head(t["final"])
        out: dict[str, Any] = {"pose": pose, "feat": feat, "aux": []}
        want_aux = self.training if aux is None else bool(aux)
        if (want_aux or features) and self.has_aux_heads:
            p1, f1 = self.aux1(t["reg1"])
            p2, f2 = self.aux2(t["reg2"])
            if want_aux:
                out["aux"] = [p1, p2]
            out["reg1_feat"], out["reg2_feat"] = f1, f2
        elif features:
            raise RuntimeError("this PoseNet was built with aux_heads=False: it has no regression-1/2 features")
        if taps:
            out["taps"] = t
        return out

    @torch.no_grad()
    def predict(self, x: Tensor) -> Tensor:
        """Normalised ``(B, 7)`` poses (no gradient; the module's train/eval mode is left as it is)."""
        return predict_pose(self.forward(x, aux=False))
