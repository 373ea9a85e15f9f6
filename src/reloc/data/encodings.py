"""Depth-image encodings for the depth stream (Li et al., section III-C and Table I).

``encode_depth(depth, K, method)`` turns a metric depth map ``(B, 1, H, W)`` (metres, ``0`` = invalid)
into a ``(B, C, H, W)`` image with values in ``[0, 1]`` that a CNN pretrained on colour images can take:

========== === ==========================================================================================
method      C   channels
========== === ==========================================================================================
``single``  1   ``d / max_depth`` (the paper's "single layer scaled depth", 0–10000 mm → 0–255)
``triple``  3   three copies of ``single`` (ImageNet-pretrained first layers want three channels)
``normals`` 3   ``(n + 1) / 2`` of the unit surface normal ``n = (n_x, n_y, n_z)`` facing the camera
``jet``     3   the jet colormap of ``d / max_depth`` (0 → dark blue, 1 → dark red), 256 colours
``mnd``     3   ``((n_x + 1) / 2, (n_y + 1) / 2, d / max_depth)``: the paper's minimised normal + depth
========== === ==========================================================================================

Conventions:

- Camera axes are OpenCV's (x right, y down, z forward), as everywhere in reloc. Normals come from
  :func:`kornia.geometry.depth.depth_to_normals` (Sobel tangents of the back-projected points), which
  returns them pointing *away* from the camera; here they are flipped to face it, ``n · ray < 0``, so a
  fronto-parallel wall is ``n = (0, 0, -1)`` → ``(0.5, 0.5, 0)`` in ``normals`` and
  ``(0.5, 0.5, d / max_depth)`` in ``mnd``. A pixel whose normal still points away after the flip (a
  depth discontinuity, noise) is flipped individually, so every encoded normal faces the camera.
- Invalid depth (``0``, negative, NaN or inf) encodes as ``0`` in every channel, for every method. Note that
  a *valid* depth near 0 m is dark blue in ``jet`` and ~0 in ``single``: the network cannot tell a very near
  surface from a hole there, as in the paper.
- A normal is only trusted where the whole 3x3 neighbourhood its Sobel tangents read is valid (the valid
  mask eroded by a 3x3 square, the image border not counting as invalid); Kornia's normals on the rim of
  a hole are wrong, not NaN. ``normals`` and ``mnd`` are ``0`` in every channel on that rim (an ``mnd``
  pixel is either fully valid or fully zero).
- ``normal_sigma > 0`` (default ``0``: Kornia's normals of the raw depth) smooths the depth used for the
  normals only, by a validity-weighted Gaussian (``blur(d·valid) / blur(valid)``, so holes do not bleed
  in). Kinect depth is quantised (about 8 mm steps at 1.6 m, 2.5 cm at 3 m), which makes 3x3 normals
  grainy; a sigma of 1–2 pixels gives uniform walls and floors. The depth channels are never smoothed.
- Depth beyond ``max_depth`` stays valid: its depth channel (``single``, ``triple``, ``jet``, ``mnd``) is
  clamped to ``1`` (jet: dark red), and its normal is computed from the true depth.
- Every method works on any device and floating dtype (the result has ``depth``'s dtype; ``K`` is cast to
  it), and treats the batch in one go, each sample with its own ``K``.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from typing import Any

import torch
from kornia.color import ColorMap, apply_colormap
from kornia.filters import gaussian_blur2d
from kornia.geometry.depth import depth_to_normals
from kornia.morphology import erosion
from torch import nn

__all__ = [
    "CHANNELS",
    "ENCODING_VERSION",
    "EncodingSpec",
    "build_encoding",
    "METHODS",
    "DepthEncoder",
    "channels",
    "check_method",
    "encode_depth",
    "smooth_valid_depth",
    "valid_depth_mask",
]

#: output channels of each encoding method
CHANNELS: dict[str, int] = {"single": 1, "triple": 3, "normals": 3, "jet": 3, "mnd": 3}
METHODS: tuple[str, ...] = tuple(CHANNELS)

#: bump when an encoding's arithmetic changes: encodings cached by an older version are then not read
ENCODING_VERSION = 1

#: palette size of the ``jet`` encoding (the paper colours 8-bit intensities)
JET_COLORS = 256


def check_method(method: str) -> str:
    """Return ``method`` if it is a known encoding, else raise ``ValueError`` listing the valid ones."""
    if method not in CHANNELS:
        raise ValueError(f"unknown depth encoding {method!r}; expected one of {', '.join(METHODS)}")
    return method


def channels(method: str) -> int:
    """Number of channels ``encode_depth(..., method)`` returns."""
    return CHANNELS[check_method(method)]


def _check_inputs(depth: torch.Tensor, K: torch.Tensor, max_depth: float) -> None:
    if not isinstance(depth, torch.Tensor):
        raise TypeError(f"expected depth to be a torch.Tensor, got {type(depth).__name__}")
    if not isinstance(K, torch.Tensor):
        raise TypeError(f"expected K to be a torch.Tensor, got {type(K).__name__}")
    if depth.dim() != 4 or depth.shape[1] != 1:
        raise ValueError(f"expected depth (B, 1, H, W), got {tuple(depth.shape)}")
    if K.dim() != 3 or K.shape[1:] != (3, 3) or K.shape[0] != depth.shape[0]:
        raise ValueError(f"expected K (B, 3, 3) with B = {depth.shape[0]} (depth's batch), got {tuple(K.shape)}")
    if not depth.is_floating_point():
        raise TypeError(
            f"expected depth as a floating tensor in metres, got {depth.dtype} "
            "(raw sensor units? divide by the depth scale first, e.g. 1000 for millimetres)"
        )
    if depth.shape[-2] < 3 or depth.shape[-1] < 3:
        raise ValueError(f"expected depth (B, 1, H, W) with H, W >= 3, got {tuple(depth.shape)}")
    if not max_depth > 0:
        raise ValueError(f"expected max_depth > 0, got {max_depth}")


def valid_depth_mask(depth: torch.Tensor) -> torch.Tensor:
    """``(B, 1, H, W)`` bool: depth that is finite and positive."""
    return torch.isfinite(depth) & (depth > 0)


@functools.lru_cache(maxsize=16)
def _jet_palette(device: torch.device, dtype: torch.dtype) -> ColorMap:
    return ColorMap("jet", num_colors=JET_COLORS, device=device, dtype=dtype)


def smooth_valid_depth(depth: torch.Tensor, valid: torch.Tensor, sigma: float) -> torch.Tensor:
    """Validity-weighted Gaussian smoothing of ``depth`` (invalid pixels neither contribute nor change)."""
    work = depth.float() if depth.dtype in (torch.float16, torch.bfloat16) else depth
    v = valid.to(work.dtype)
    k = 2 * math.ceil(3 * sigma) + 1
    k = min(k, 2 * ((min(depth.shape[-2:]) - 1) // 2) + 1)  # reflect padding needs k // 2 < H, W
    num = gaussian_blur2d(work * v, (k, k), (sigma, sigma))
    den = gaussian_blur2d(v, (k, k), (sigma, sigma))
    out = torch.where(valid, num / den.clamp_min(1e-6), torch.zeros_like(work))
    return out.to(depth.dtype)


def _unit_normals(
    depth: torch.Tensor, K: torch.Tensor, valid: torch.Tensor, sigma: float = 0.0
) -> tuple[torch.Tensor, torch.Tensor]:
    """Unit normals ``(B, 3, H, W)`` facing the camera, and where they are trustworthy ``(B, 1, H, W)`` bool."""
    if sigma > 0:
        depth = smooth_valid_depth(depth, valid, sigma)
    n = -depth_to_normals(depth, K).to(depth.dtype)  # Kornia's point away from the camera: flip
    # Rays through the pixels (z = 1), to orient every normal towards the camera: n · ray < 0.
    u = torch.arange(depth.shape[-1], device=depth.device, dtype=depth.dtype)
    v = torch.arange(depth.shape[-2], device=depth.device, dtype=depth.dtype)
    fx, fy = K[:, 0, 0].view(-1, 1, 1), K[:, 1, 1].view(-1, 1, 1)
    cx, cy = K[:, 0, 2].view(-1, 1, 1), K[:, 1, 2].view(-1, 1, 1)
    rx = (u.view(1, 1, -1) - cx) / fx  # (B, 1, W)
    ry = (v.view(1, -1, 1) - cy) / fy  # (B, H, 1)
    dot = n[:, 0] * rx + n[:, 1] * ry + n[:, 2]  # (B, H, W)
    n = torch.where((dot > 0).unsqueeze(1), -n, n)
    # Sobel reads the 3x3 neighbourhood: only trust normals whose neighbourhood is all valid. Kornia's
    # geodesic border ignores pixels outside the image, so the image border is not treated as a hole.
    kernel = torch.ones(3, 3, device=depth.device, dtype=depth.dtype)
    trusted = erosion(valid.to(depth.dtype), kernel) > 0.5
    return n, trusted


def encode_depth(
    depth: torch.Tensor, K: torch.Tensor, method: str, max_depth: float = 10.0, normal_sigma: float = 0.0
) -> torch.Tensor:
    """Encode metric depth ``(B, 1, H, W)`` with intrinsics ``K`` ``(B, 3, 3)`` as ``(B, C, H, W)`` in ``[0, 1]``.

    See the module docstring for the methods, the normal convention and the handling of invalid depth and of
    depth beyond ``max_depth``.
    """
    check_method(method)
    _check_inputs(depth, K, max_depth)
    if not normal_sigma >= 0:
        raise ValueError(f"expected normal_sigma >= 0, got {normal_sigma}")
    valid = valid_depth_mask(depth)
    depth = torch.where(valid, depth, torch.zeros_like(depth))  # NaN/inf/negative → 0 before any arithmetic
    K = K.to(device=depth.device, dtype=depth.dtype)
    scaled = (depth / max_depth).clamp(0.0, 1.0)  # 0 already where invalid

    if method == "single":
        return scaled
    if method == "triple":
        return scaled.expand(-1, 3, -1, -1).contiguous()
    if method == "jet":
        # apply_colormap reads a float channel as [0, 1] when all its values are <= 1 and as [0, 255] otherwise
        # (kornia 0.9.2, per sample and channel). Feeding it raw metres would switch scale with the map's
        # maximum (a room under 1 m vs one beyond); `scaled` is clamped to [0, 1], so it is always read as [0, 1].
        palette = _jet_palette(depth.device, depth.dtype)
        jet = apply_colormap(scaled, palette).to(depth.dtype)
        return torch.where(valid, jet, torch.zeros_like(jet))

    # normals / mnd
    n, trusted = _unit_normals(depth, K, valid, normal_sigma)
    mapped = (n + 1.0) * 0.5
    if method == "normals":
        out = mapped
    else:  # mnd
        out = torch.cat([mapped[:, :2], scaled], dim=1)
    return torch.where(trusted, out, torch.zeros_like(out)).clamp(0.0, 1.0)


@dataclass(frozen=True)
class EncodingSpec:
    """Everything that determines a frame's encoded depth besides the frame: what a cached encoding is
    keyed by (:meth:`reloc.data.cache.CachedFrames.use_encoding`). ``key`` is the spec as text, e.g.
    ``mnd-max10-sigma1``; two specs with the same key give the same encoding of every frame."""

    method: str
    max_depth: float = 10.0
    normal_sigma: float = 0.0
    #: whether a data module encodes each frame once into its frame cache (``encoding.precompute``); not part
    #: of what the encoding is (not compared, not in :attr:`key`)
    precompute: bool = field(default=True, compare=False)

    def __post_init__(self):
        check_method(self.method)
        if not self.max_depth > 0:
            raise ValueError(f"expected max_depth > 0, got {self.max_depth}")
        if not self.normal_sigma >= 0:
            raise ValueError(f"expected normal_sigma >= 0, got {self.normal_sigma}")
        object.__setattr__(self, "max_depth", float(self.max_depth))
        object.__setattr__(self, "normal_sigma", float(self.normal_sigma))

    @property
    def key(self) -> str:
        return f"{self.method}-max{self.max_depth:g}-sigma{self.normal_sigma:g}"

    @property
    def channels(self) -> int:
        return CHANNELS[self.method]

    def encode(self, depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
        """:func:`encode_depth` with these settings."""
        return encode_depth(depth, K, self.method, self.max_depth, self.normal_sigma)


def build_encoding(cfg: Any, method: str | None = None) -> EncodingSpec:
    """The :class:`EncodingSpec` of an encoding config (``conf/encoding/*.yaml``), instantiated by Hydra from its
    ``_target_`` (a config without one names :class:`EncodingSpec`); ``method``
    overrides the config's (a PoseNet's own ``model.depth_encoding``)."""
    from hydra.utils import instantiate

    from reloc.common.config import to_plain

    cfg = dict(to_plain(cfg))
    cfg.setdefault("_target_", f"{__name__}.EncodingSpec")
    return instantiate(cfg, **({"method": method} if method else {}))


class DepthEncoder(nn.Module):
    """Module form of :func:`encode_depth`, for configs: ``DepthEncoder("mnd", max_depth=10.0)(depth, K)``."""

    def __init__(self, method: str = "mnd", max_depth: float = 10.0, normal_sigma: float = 0.0):
        super().__init__()
        self.spec = EncodingSpec(method, max_depth, normal_sigma)
        self.method, self.max_depth, self.normal_sigma = self.spec.method, self.spec.max_depth, self.spec.normal_sigma

    @property
    def out_channels(self) -> int:
        return self.spec.channels

    def forward(self, depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
        return self.spec.encode(depth, K)

    def extra_repr(self) -> str:
        return f"method={self.method!r}, max_depth={self.max_depth}, normal_sigma={self.normal_sigma}"
