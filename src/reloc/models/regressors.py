"""PoseNet regression heads, and dropout control for Bayesian (Monte Carlo dropout) sampling.

Heads (Kendall et al., PoseNet, ICCV 2015, on GoogLeNet):

- :class:`AuxPoseHead`, on the ``reg1`` (after inception4a, "Icp-3") and ``reg2`` (after
  inception4d, "Icp-6") taps: average pool 5x5 stride 3 → 1x1 conv 128 + ReLU → FC 1024 + ReLU
  → dropout 0.7 → FC 3 (position) and FC 4 (quaternion).
- :class:`FinalPoseHead`, on the pooled final features: FC 2048 ("place feature vector") + ReLU
  → dropout 0.5 → FC 3 and FC 4.

The returned head feature is taken after the ReLU and before the dropout, so it is
deterministic whenever the backbone is (dropout only acts on the way to the pose layers).

Pooling in the auxiliary heads: a 224x224 input gives 14x14 maps at the taps, and the paper's
5x5/3 average pool gives 4x4. For maps of at least 14x14 that pool is applied and followed by
an adaptive average pool to 4x4 (a no-op for 14-16 px maps, i.e. 224-256 px inputs). Smaller
maps (inputs below 224 px, e.g. the 112 px CPU crops) go straight through an adaptive average
pool to 4x4, so the FC layer always sees ``128·4·4 = 2048`` inputs and any input size works.

Dropout is always an ``nn.Dropout`` module: ``model.eval()`` makes every forward pass
deterministic, and :func:`set_dropout` / :func:`dropout_active` switch only the dropout modules
to train mode for Monte Carlo sampling (BatchNorm stays in eval mode).

Initialisation of the pose layers: weights ~ N(0, 0.01²); position bias 0; quaternion bias
``(1, 0, 0, 0)`` so that an untrained network predicts the identity rotation rather than a
near-zero quaternion (normalising that would be ill-conditioned).

Pose prior (:func:`set_pose_prior`, the training default ``standardize_targets: true``): every
regressor predicts the position *standardised* by the training set's statistics, and un-standardises
it itself, ``xyz = mean + scale · FC(x)`` (``mean``, ``scale``: buffers saved with the weights), so
every output of the network is in metres while the layer works at unit scale; the quaternion bias
starts at the training set's mean orientation. Without it (``mean = 0``, ``scale = 1``) a layer
trained with Adam at 1e-4 moves its outputs by about 1e-4 a step and needs thousands of steps to
reach a scene's coordinates or its cameras' typical rotation.

With ``orientation=True`` (the training option ``standardize_orientation``, off by default) the quaternion is
standardised the same way: ``wpqr = bias + wpqr_scale · (W x)``, ``wpqr_scale`` the per-component
standard deviation of the sign-aligned training quaternions (a buffer; ones: the plain linear layer).
Adam moves a weight by about the learning rate a step whatever the gradient's size, so this sets how
far one step turns the prediction: by a training-set spread's fraction rather than by a fixed
fraction of a unit quaternion (docs/results.md).
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch
from torch import Tensor, nn
from torch.nn.modules.dropout import _DropoutNd

__all__ = [
    "PoseRegressor",
    "set_pose_prior",
    "AuxPool",
    "AuxPoseHead",
    "FinalPoseHead",
    "FusionHead",
    "dropout_modules",
    "set_dropout",
    "dropout_active",
    "HEAD_LABELS",
    "head_label",
]

#: the heads' names in tables and figures (their report order and the primary one: reloc.experiment.registry)
HEAD_LABELS = {"color": "colour stream", "depth": "depth stream", "fused": "dual-stream (fused)", "pose": "PoseNet"}


def head_label(head: str) -> str:
    """A head's name in tables and figures; ``<head>/refined`` is its label followed by ``, refined``."""
    base, _, refined = head.partition("/")
    return HEAD_LABELS.get(base, base) + (f", {refined}" if refined else "")


class PoseRegressor(nn.Module):
    """Two linear layers: ``xyz`` (3, position) and ``wpqr`` (4, raw quaternion) → ``(B, 7)``."""

    def __init__(self, in_features: int) -> None:
        super().__init__()
        self.xyz = nn.Linear(in_features, 3)
        self.wpqr = nn.Linear(in_features, 4)
        # position = xyz_mean + xyz_scale * xyz(x) (the identity until set_pose_prior)
        self.register_buffer("xyz_mean", torch.zeros(3))
        self.register_buffer("xyz_scale", torch.ones(3))
        # raw quaternion = wpqr.bias + wpqr_scale * (wpqr.weight @ x) (ones until set_pose_prior(orientation=True))
        self.register_buffer("wpqr_scale", torch.ones(4))
        # whether wpqr_scale is not all ones: a Python flag (no data-dependent branch for torch.export), kept in
        # step with the buffer by set_orientation_scale and by loading a state dict
        self.orientation_scaled = False
        self.reset_parameters()

    def _load_from_state_dict(self, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs):
        # checkpoints from before the pose prior, or before its orientation scale
        for name, default, n in (("xyz_mean", 0.0, 3), ("xyz_scale", 1.0, 3), ("wpqr_scale", 1.0, 4)):
            state_dict.setdefault(prefix + name, torch.full((n,), default))
        super()._load_from_state_dict(state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs)
        self.orientation_scaled = not bool((self.wpqr_scale == 1).all())

    @torch.no_grad()
    def set_orientation_scale(self, scale: Tensor) -> None:
        """Set ``wpqr_scale`` (4 values; ones: the plain linear layer)."""
        self.wpqr_scale.copy_(scale)
        self.orientation_scaled = not bool((self.wpqr_scale == 1).all())

    def reset_parameters(self) -> None:
        nn.init.normal_(self.xyz.weight, std=0.01)
        nn.init.zeros_(self.xyz.bias)
        nn.init.normal_(self.wpqr.weight, std=0.01)
        with torch.no_grad():
            self.wpqr.bias.copy_(torch.tensor([1.0, 0.0, 0.0, 0.0]))

    def forward(self, x: Tensor) -> Tensor:
        if self.orientation_scaled:
            wpqr = nn.functional.linear(x, self.wpqr.weight) * self.wpqr_scale + self.wpqr.bias
        else:  # the plain layer, to the last bit (standardize_orientation off)
            wpqr = self.wpqr(x)
        return torch.cat([self.xyz(x) * self.xyz_scale + self.xyz_mean, wpqr], dim=-1)


@torch.no_grad()
def set_pose_prior(model: nn.Module, poses: Tensor, min_scale: float = 0.05, orientation: bool = False,
                   min_orientation_scale: float = 0.05) -> dict[str, list[float]]:
    """Set every :class:`PoseRegressor` of ``model`` to the statistics of training ``poses`` ``(N, 7)``.

    Position: ``xyz_mean`` = the mean training position, ``xyz_scale`` = its per-axis standard deviation
    (at least ``min_scale`` metres, so an axis the camera hardly moves along keeps a usable scale).
    Orientation: the quaternion bias = the sign-aligned mean training quaternion; with ``orientation``,
    ``wpqr_scale`` = the per-component standard deviation of the training quaternions, each sign-aligned
    with that mean (at least ``min_orientation_scale``; otherwise ones). Returns the values set.
    """
    from reloc.common.geometry import mean_pose

    poses = torch.as_tensor(poses, dtype=torch.float64)
    if poses.ndim != 2 or poses.shape[1] != 7 or len(poses) == 0:
        raise ValueError(f"expected training poses (N, 7) with N >= 1, got {tuple(poses.shape)}")
    mean, _, _ = mean_pose(poses)  # arithmetic mean position, sign-aligned mean quaternion
    xyz_mean = mean[:3]
    xyz_scale = poses[:, :3].std(0, unbiased=False).clamp_min(min_scale)
    q = nn.functional.normalize(poses[:, 3:], dim=1)
    q = torch.where((q @ mean[3:] < 0)[:, None], -q, q)  # q and -q are one rotation: the one nearer the mean
    wpqr_scale = q.std(0, unbiased=False).clamp_min(min_orientation_scale) if orientation else torch.ones(4)
    regressors = [m for m in model.modules() if isinstance(m, PoseRegressor)]
    for r in regressors:
        r.xyz_mean.copy_(xyz_mean)
        r.xyz_scale.copy_(xyz_scale)
        r.wpqr.bias.copy_(mean[3:])
        r.set_orientation_scale(wpqr_scale)
    return {"xyz_mean": xyz_mean.tolist(), "xyz_scale": xyz_scale.tolist(), "quaternion": mean[3:].tolist(),
            "quaternion_scale": wpqr_scale.tolist()}


class AuxPool(nn.Module):
    """PoseNet's 5x5/3 average pool for maps >= 14 px, then an adaptive average pool to ``grid``."""

    def __init__(self, grid: int = 4, kernel: int = 5, stride: int = 3, min_size: int = 14) -> None:
        super().__init__()
        self.grid, self.kernel, self.stride, self.min_size = grid, kernel, stride, min_size

    def forward(self, x: Tensor) -> Tensor:
        if min(x.shape[-2:]) >= self.min_size:
            x = nn.functional.avg_pool2d(x, self.kernel, self.stride)
        return nn.functional.adaptive_avg_pool2d(x, self.grid)

    def extra_repr(self) -> str:
        return f"kernel={self.kernel}, stride={self.stride} (maps >= {self.min_size}), then adaptive to {self.grid}x{self.grid}"


class AuxPoseHead(nn.Module):
    """Auxiliary regressor: pool → 1x1 conv + ReLU → FC + ReLU → dropout → pose.

    ``forward(x) -> (pose (B, 7), feature (B, fc_dim))``.
    """

    def __init__(
        self, in_channels: int, conv_dim: int = 128, fc_dim: int = 1024, dropout: float = 0.7, grid: int = 4
    ) -> None:
        super().__init__()
        self.pool = AuxPool(grid)
        self.conv = nn.Conv2d(in_channels, conv_dim, kernel_size=1)
        self.fc = nn.Linear(conv_dim * grid * grid, fc_dim)
        self.dropout = nn.Dropout(dropout)
        self.pose = PoseRegressor(fc_dim)
        self.out_dim = fc_dim

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        x = torch.relu(self.conv(self.pool(x)))
        feat = torch.relu(self.fc(torch.flatten(x, 1)))
        return self.pose(self.dropout(feat)), feat


class FinalPoseHead(nn.Module):
    """Final regressor: FC ``feat_dim`` (place feature vector) + ReLU → dropout → pose.

    ``forward(x) -> (pose (B, 7), feature (B, feat_dim))``.
    """

    def __init__(self, in_features: int, feat_dim: int = 2048, dropout: float = 0.5) -> None:
        super().__init__()
        self.fc = nn.Linear(in_features, feat_dim)
        self.dropout = nn.Dropout(dropout)
        self.pose = PoseRegressor(feat_dim)
        self.out_dim = feat_dim

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        feat = torch.relu(self.fc(x))
        return self.pose(self.dropout(feat)), feat


class FusionHead(nn.Module):
    """Everything after the dual-stream concatenation: [dropout] → FC + ReLU → dropout → pose.

    ``input_dropout`` (default 0, off) acts on the concatenated stream features; it is there
    for a Bayesian dual-stream network whose sampling should also perturb the streams' outputs.
    ``forward(concat) -> (pose (B, 7), fused feature (B, fusion_dim))``; the fused feature is
    taken after the ReLU and before the dropout.
    """

    def __init__(self, in_features: int, fusion_dim: int = 4096, dropout: float = 0.5, input_dropout: float = 0.0) -> None:
        super().__init__()
        self.input_dropout = nn.Dropout(input_dropout)
        self.fc = nn.Linear(in_features, fusion_dim)
        self.dropout = nn.Dropout(dropout)
        self.pose = PoseRegressor(fusion_dim)
        self.in_features = in_features
        self.out_dim = fusion_dim

    def forward(self, concat: Tensor) -> tuple[Tensor, Tensor]:
        fused = torch.relu(self.fc(self.input_dropout(concat)))
        return self.pose(self.dropout(fused)), fused


# --------------------------------------------------------------------------------------------
# dropout control


def dropout_modules(model: nn.Module) -> list[nn.Module]:
    """All dropout modules (``nn.Dropout``, ``Dropout1d/2d/3d``, ``AlphaDropout`` ...) in ``model``."""
    return [m for m in model.modules() if isinstance(m, _DropoutNd)]


def set_dropout(model: nn.Module, active: bool) -> nn.Module:
    """Put only the dropout modules of ``model`` in train (``active``) or eval mode; returns ``model``.

    Everything else (BatchNorm in particular) keeps its mode, so ``model.eval(); set_dropout(model,
    True)`` gives Monte Carlo dropout sampling with frozen BatchNorm statistics. A later
    ``model.train()`` / ``model.eval()`` overrides this.
    """
    for m in dropout_modules(model):
        m.train(bool(active))
    return model


@contextlib.contextmanager
def dropout_active(model: nn.Module, active: bool = True) -> Iterator[nn.Module]:
    """Context manager: dropout modules in train (``active``) mode inside, their old modes restored after."""
    mods = dropout_modules(model)
    before = [m.training for m in mods]
    try:
        for m in mods:
            m.train(bool(active))
        yield model
    finally:
        for m, was in zip(mods, before):
            m.train(was)
