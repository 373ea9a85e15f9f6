"""The dual-stream CNN of Li et al. (Fig. 1): a colour PoseNet and a depth PoseNet, fused.

Each stream is a full :class:`~reloc.models.posenet.PoseNet` (its own three pose heads, used by
training stage one). The fusion point selects which stream features are concatenated:

- ``"final"`` (the paper's network): the two 2048-d place feature vectors → concat (4096)
  → FC 4096 + ReLU → dropout → FC 3 + FC 4.
- ``"regression1"``: the 1024-d FC features of auxiliary head 1 (after inception4a, "Icp-3")
  of both streams → concat (2048) → the same fusion head.
- ``"regression2"``: likewise with auxiliary head 2 (after inception4d, "Icp-6").

Submodules: ``color_stream``, ``depth_stream`` (PoseNets) and ``fusion``
(:class:`~reloc.models.regressors.FusionHead`: everything after the concatenation, including its
pose layers ``fusion.pose.xyz`` / ``fusion.pose.wpqr``), so a training stage can freeze them.

``forward(color, depth)`` returns a dict:

- ``"pose"``: ``(B, 7)`` fused pose, raw quaternion
- ``"color"``, ``"depth"``: each stream's own PoseNet output dict (``pose``, ``feat``, ``aux`` ...)
- ``"concat"``: ``(B, D_color + D_depth)`` the concatenated stream features (4096 for ``final``)
- ``"fused_feat"``: ``(B, fusion_dim)`` the features after the fusion FC + ReLU (before dropout)

``forward`` is literally :meth:`DualStream.stream_features`'s computation followed by
:meth:`DualStream.fusion_forward`, so features precomputed with frozen streams (in eval mode)
give the same fused pose.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn

from .regressors import FusionHead
from .posenet import PoseNet, predict_pose

__all__ = ["DualStream", "FUSION_POINTS"]

#: fusion point → the stream output key that is concatenated
FUSION_POINTS = {"final": "feat", "regression1": "reg1_feat", "regression2": "reg2_feat"}


class DualStream(nn.Module):
    """Colour stream + depth stream + fusion head (see the module docstring).

    Args:
        color, depth: the two streams (PoseNets, any backbones / channel counts).
        fusion: ``"final"``, ``"regression1"`` or ``"regression2"``.
        fusion_dim: size of the fusion FC (4096).
        dropout: dropout after the fusion FC (0.5).
        concat_dropout: dropout on the concatenated features before the fusion FC (default 0:
            off; set it for a Bayesian dual-stream network whose samples should also vary
            with the streams' features).
    """

    def __init__(
        self,
        color: PoseNet,
        depth: PoseNet,
        fusion: str = "final",
        fusion_dim: int = 4096,
        dropout: float = 0.5,
        concat_dropout: float = 0.0,
    ) -> None:
        super().__init__()
        if fusion not in FUSION_POINTS:
            raise ValueError(f"fusion must be one of {sorted(FUSION_POINTS)}, got {fusion!r}")
        for name, stream in (("color", color), ("depth", depth)):
            if not isinstance(stream, PoseNet):
                raise TypeError(f"{name} stream must be a PoseNet, got {type(stream).__name__}")
            if fusion != "final" and not stream.has_aux_heads:
                raise ValueError(f"fusion={fusion!r} needs the {name} stream's auxiliary heads (aux_heads=True)")
        self.color_stream = color
        self.depth_stream = depth
        self.fusion_point = fusion
        self._feat_key = FUSION_POINTS[fusion]
        dims = [s.feat_dim if fusion == "final" else s.aux_fc_dim for s in (color, depth)]
        self.concat_dim = sum(dims)
        self.fusion = FusionHead(self.concat_dim, fusion_dim, dropout, concat_dropout)
        self.fusion_dim = int(fusion_dim)
        self._streams_frozen = False
        #: ``reloc.models.build_model(model.hparams_dict)`` rebuilds the model
        self.hparams_dict: dict[str, Any] = {
            "_target_": "reloc.models.DualStream.build",
            "name": "dual_stream",
            **{s: {k: v for k, v in net.hparams_dict.items() if k not in ("_target_", "name")}
               for s, net in (("color", color), ("depth", depth))},
            "fusion": fusion,
            "fusion_dim": self.fusion_dim,
            "fusion_dropout": float(dropout),
            "concat_dropout": float(concat_dropout),
        }

    @classmethod
    def build(cls, *, color_channels: int = 3, depth_channels: int = 3, color: dict | None = None,
              depth: dict | None = None, fusion: str = "final", fusion_dim: int = 4096,
              fusion_dropout: float | None = None, concat_dropout: float = 0.0, **stream: Any) -> DualStream:
        """The dual-stream CNN of a model config (``conf/model/dual_stream.yaml``'s ``_target_``): two
        :class:`PoseNet` streams built, colour first, from the keyword arguments ``stream`` they share
        (``backbone``, ``pretrained``, ``dropout``, ...), their input channels, and ``color`` / ``depth``
        (PoseNet arguments of one stream, over the shared ones: what :attr:`hparams_dict` holds).
        ``fusion_dropout`` defaults to ``dropout``."""
        if "in_channels" in stream:
            raise ValueError("dual_stream: use color_channels / depth_channels, not in_channels")
        streams = [PoseNet(**{**stream, "in_channels": channels, **(own or {})})
                   for channels, own in ((color_channels, color), (depth_channels, depth))]
        dropout = stream.get("dropout", 0.5) if fusion_dropout is None else fusion_dropout
        return cls(*streams, fusion=fusion, fusion_dim=int(fusion_dim), dropout=float(dropout),
                   concat_dropout=float(concat_dropout))

    # -- the two halves ------------------------------------------------------------------------

    def _run_streams(self, color: Tensor, depth: Tensor, aux: bool | None) -> tuple[dict, dict]:
        features = self.fusion_point != "final"
        return (
            self.color_stream(color, aux=aux, features=features),
            self.depth_stream(depth, aux=aux, features=features),
        )

    def _concat(self, out_color: dict, out_depth: dict) -> Tensor:
        return torch.cat([out_color[self._feat_key], out_depth[self._feat_key]], dim=1)

    def stream_features(self, color: Tensor, depth: Tensor) -> Tensor:
        """The concatenated stream features at the fusion point, ``(B, concat_dim)``."""
        return self._concat(*self._run_streams(color, depth, aux=False))

    def fusion_forward(self, concat: Tensor, return_features: bool = False):
        """Fused ``(B, 7)`` pose from concatenated features (and the fused features if asked)."""
        if concat.ndim != 2 or concat.shape[1] != self.concat_dim:
            raise ValueError(f"expected concatenated features (B, {self.concat_dim}), got {tuple(concat.shape)}")
        pose, fused = self.fusion(concat)
        return (pose, fused) if return_features else pose

    def forward(self, color: Tensor, depth: Tensor, *, aux: bool | None = None) -> dict[str, Any]:
        """See the module docstring; ``aux`` (stream auxiliary poses) defaults to ``self.training``."""
        out_color, out_depth = self._run_streams(color, depth, aux)
        concat = self._concat(out_color, out_depth)
        pose, fused = self.fusion_forward(concat, return_features=True)
        return {"pose": pose, "color": out_color, "depth": out_depth, "concat": concat, "fused_feat": fused}

    @torch.no_grad()
    def predict(self, color: Tensor, depth: Tensor) -> Tensor:
        """Normalised fused ``(B, 7)`` poses (no gradient; train/eval mode left as it is)."""
        return predict_pose(self.forward(color, depth, aux=False))

    @torch.no_grad()
    def warm_start_fusion(self, weights: tuple[float, float] = (1.0, 0.0)) -> None:
        """Start the fusion layers as a blend of the two streams' own pose regressors.

        The fusion FC becomes the identity on the concatenated features (they are post-ReLU, so the ReLU
        after it passes them unchanged; extra units, when ``fusion_dim`` is larger, start at zero) and the
        fused pose layer becomes ``weights[0]`` x the colour stream's regressor plus ``weights[1]`` x the
        depth stream's, on their halves of the features. With the default ``(1, 0)`` the fused output
        starts exactly as the colour stream's pose (dropout aside), so training the fusion layers starts
        from that stream's accuracy and learns what the depth features add, instead of fitting a
        16-million-weight layer from random weights to a few hundred frames.
        """
        if self.fusion.fc.out_features < self.concat_dim:
            raise ValueError(f"warm_start_fusion needs fusion_dim >= {self.concat_dim}, got {self.fusion.fc.out_features}")
        if self.fusion_point == "final":
            regs = [s.head.pose for s in (self.color_stream, self.depth_stream)]
        else:  # regression1/2: the auxiliary heads whose FC features are concatenated
            aux = "aux1" if self.fusion_point == "regression1" else "aux2"
            regs = [getattr(s, aux).pose for s in (self.color_stream, self.depth_stream)]
        fc, pose = self.fusion.fc, self.fusion.pose
        fc.weight.zero_()
        fc.weight[: self.concat_dim].copy_(torch.eye(self.concat_dim))
        fc.bias.zero_()
        start = 0
        for layer in ("xyz", "wpqr"):
            getattr(pose, layer).weight.zero_()
            getattr(pose, layer).bias.zero_()
        for w, reg in zip(weights, regs):
            n = reg.xyz.in_features
            for layer in ("xyz", "wpqr"):
                getattr(pose, layer).weight[:, start : start + n].copy_(w * getattr(reg, layer).weight)
                getattr(pose, layer).bias.add_(w * getattr(reg, layer).bias)
            start += n
        pose.xyz_mean.copy_(regs[0].xyz_mean)
        pose.xyz_scale.copy_(regs[0].xyz_scale)
        pose.set_orientation_scale(regs[0].wpqr_scale)

    # -- freezing ------------------------------------------------------------------------------

    def freeze_streams(self, frozen: bool = True) -> DualStream:
        """Freeze (or unfreeze) both streams: no gradients, and kept in eval mode by ``train()``.

        Frozen streams stay in eval mode (BatchNorm statistics and dropout fixed) even when the
        model is put in training mode, as in stage two where only ``fusion`` is trained.
        Returns ``self``.
        """
        self._streams_frozen = bool(frozen)
        for stream in (self.color_stream, self.depth_stream):
            for p in stream.parameters():
                p.requires_grad_(not frozen)
        self.train(self.training)
        return self

    @property
    def streams_frozen(self) -> bool:
        return self._streams_frozen

    def train(self, mode: bool = True) -> DualStream:
        super().train(mode)
        if self._streams_frozen:
            self.color_stream.eval()
            self.depth_stream.eval()
        return self
