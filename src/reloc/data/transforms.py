"""On-device batch preprocessing: resize, depth encoding, crops, colour normalisation.

This runs *after* a collated batch (see :mod:`reloc.data.schema`) has reached the training device, so the
crops and the depth encoding run on the GPU when there is one::

    pre = BatchPreprocessor(crop_size=224, encoding="mnd", max_depth=10.0)
    out = pre(batch, train=True)            # random crop per sample
    out = pre(batch, train=False)           # centre crop
    out = pre(batch, train=False, n_crops=32)  # 32 random crops per frame (Bayesian test-time sampling)

Pipeline, per batch:

1. check the raw inputs: ``color`` uint8 ``(B, 3, H, W)``, ``depth`` floating ``(B, 1, H, W)`` in metres
   (``0`` = invalid; non-finite values are treated as invalid too), ``K`` ``(B, 3, 3)``. Integer depth,
   negative depth, or depth beyond ``max_plausible_depth`` (millimetres passed as metres) raise.
2. optional resize so that the short side is ``resize_short_side``, the long side rounded (the paper resizes
   640x480 to 341x256 before cropping 224x224; :mod:`reloc.data.cache` usually did this already, with the
   same size rule, depth resampling and ``K`` convention): colour bilinear with Kornia's antialiasing,
   depth nearest (``nearest-exact``, no new depth values), ``K`` scaled on the half-pixel grid of that
   resampling:
   ``fx' = sx·fx``, ``cx' = sx·(cx + 0.5) - 0.5`` (likewise ``y``), ``sx = W'/W``, ``sy = H'/H``.
   Training only: with ``occlude``, an upright box of a frame (probability ``p``) shows something in front of the scene, in the
   colour and the depth of the same pixels (:meth:`BatchPreprocessor.occlude_frames`); then, with ``depth_aug``,
   the depth alone gets sensor faults (:meth:`BatchPreprocessor.corrupt_depth`).
3. encode the depth of the **full** (resized) frame with the full-frame ``K``
   (:func:`reloc.data.encodings.encode_depth`), *then* crop the encoded map. When the batch already carries that
   encoding (``depth_enc``, uint16 ``(B, C, H, W)`` scaled by :data:`ENC_LEVELS`, with ``depth_enc_spec`` =
   this preprocessor's :attr:`encoding_spec` key: the frame cache's encode-once arrays,
   :meth:`reloc.data.cache.CachedFrames.use_encoding`), it is used instead of encoding again, except in
   training with ``depth_aug`` or ``occlude`` (the corrupted depth must be encoded); a batch whose ``depth_enc_spec`` is
   another encoding's raises ``ValueError``. Encoding before cropping means the
   normals at the crop border see their real neighbours (no Sobel border artefacts, and the hole-rim mask
   is right there too), and with ``n_crops > 1`` each frame is encoded once rather than once per crop.
4. crop with Kornia: a :class:`kornia.augmentation.AugmentationSequential` of ``RandomCrop`` (training, or
   ``n_crops > 1``) or ``CenterCrop`` (evaluation), with the colour as ``input`` and the metric depth and the
   encoded depth concatenated as one ``mask``. Masks are cut by the same window as the colour (integer
   slicing, so nothing is interpolated) and are never touched by intensity augmentations, so an enabled
   colour jitter (training only, applied after the crop) changes the colour only. Each sample of a batch
   gets its own random window.
5. ``K`` is updated for the crop, ``cx -= x0``, ``cy -= y0``, so it describes the output pixels. With
   ``crop_pose``, a crop off the centre is read as the view of the centre crop's camera turned towards that crop's
   centre (a shift of ``dx`` pixels turns it by about ``atan(dx / fx)``): ``crop_rotation`` is that turn and, in
   training, the pose label turns with it (the colour pixels of a turned camera are a homography of the crop's,
   within a pixel for the few degrees a crop turns; the depth values and the normals of the encoding keep the
   centre camera's axes, off by the cosine of that angle).
6. training only, when ``color_aug`` is set: photometric augmentation of the colour crops alone (the
   depth stream never sees it), what a dark or a fast sequence does to a camera, each sample drawn on
   its own: motion blur (``blur_p``, a ``blur_kernel`` line at a random angle), exposure
   ``gain · x^gamma`` (:class:`kornia.augmentation.RandomGamma`, probability ``p``), saturation
   (``saturation``), then sensor noise (Gaussian, ``noise_std``, probability ``noise_p``).
7. colour to float, ``/255``, then normalised with ``mean``/``std`` (ImageNet by default).

Output dict (``N = n_crops``; rows are ordered frame-major: frame 0's N crops, then frame 1's, ...):

- ``color``: float32 ``(B·N, 3, h, w)``, normalised
- ``depth``: float32 ``(B·N, 1, h, w)``, metres, cropped (only if the batch has ``depth``)
- ``depth_enc``: float32 ``(B·N, C, h, w)`` in ``[0, 1]`` (only when ``encoding`` is set)
- ``K``: float32 ``(B·N, 3, 3)``, intrinsics of the output pixels
- ``pose``: ``(B·N, 7)``, passed through (repeated per crop); with ``crop_pose`` in training, turned by
  ``crop_rotation``
- ``crop_rotation``: float32 ``(B·N, 3, 3)``, only with ``crop_pose``: the turn of each crop's camera from the
  centre crop's, in camera axes (the identity for the centre crop); a prediction for a crop turned back by its
  transpose is one for the centre crop (:func:`reloc.experiment.stages.sampling.aggregate`)
- ``crop_box``: int64 ``(B·N, 4)`` = ``(x0, y0, x1, y1)``, ``x1``/``y1`` exclusive, in pixels of the
  (resized) frame
- ``frame_index``: int64 ``(B·N,)``, the row of the input batch each output row came from
- every other key (``path``, ``sequence``, ``condition``, ...): a tensor or list with one entry per frame is
  repeated per crop; anything else is passed through unchanged.

Randomness comes from torch's global RNG (Kornia samples the crop windows and jitter factors with it), so
``torch.manual_seed`` makes runs reproducible.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import kornia.augmentation as KA
import torch
from kornia.enhance import normalize
from kornia.geometry.transform import resize
from torch import nn

from reloc.common.geometry import rotate_camera, rotation_between
from reloc.data.encodings import CHANNELS, EncodingSpec, check_method

__all__ = [
    "ENC_LEVELS",
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "BatchPreprocessor",
    "COLOR_AUG_KEYS",
    "build_color_aug",
    "crop_intrinsics",
    "resized_shape",
    "scale_intrinsics",
]

#: a precomputed encoding ``v`` in ``[0, 1]`` is stored as ``round(v · ENC_LEVELS)`` in uint16
ENC_LEVELS = 65535
#: batch keys of a precomputed encoding (consumed here, never passed through)
PRECOMPUTED_KEYS = ("depth_enc", "depth_enc_spec")

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def scale_intrinsics(K: torch.Tensor, sx: float, sy: float) -> torch.Tensor:
    """Intrinsics ``(..., 3, 3)`` of an image resampled by ``(sx, sy)`` on the half-pixel grid.

    A pixel centre ``u`` of the source lands on ``sx·(u + 0.5) - 0.5`` in the resized image (the grid of
    ``F.interpolate`` with ``align_corners=False``), so ``fx' = sx·fx`` and ``cx' = sx·(cx + 0.5) - 0.5``.
    """
    K = K.clone()
    K[..., 0, 0] = K[..., 0, 0] * sx
    K[..., 0, 1] = K[..., 0, 1] * sx
    K[..., 0, 2] = (K[..., 0, 2] + 0.5) * sx - 0.5
    K[..., 1, 1] = K[..., 1, 1] * sy
    K[..., 1, 2] = (K[..., 1, 2] + 0.5) * sy - 0.5
    return K


def crop_intrinsics(K: torch.Tensor, x0: torch.Tensor, y0: torch.Tensor) -> torch.Tensor:
    """Intrinsics ``(B, 3, 3)`` of crops whose top-left corners are ``(x0, y0)`` (each ``(B,)``)."""
    K = K.clone()
    K[:, 0, 2] = K[:, 0, 2] - x0.to(K)
    K[:, 1, 2] = K[:, 1, 2] - y0.to(K)
    return K


def resized_shape(h: int, w: int, short_side: int | None) -> tuple[int, int]:
    """``(h, w)`` once the shorter side is ``short_side`` (``None``: unchanged), the other side rounded."""
    if not short_side:
        return h, w
    s = short_side / min(h, w)
    return (short_side, max(1, round(w * s))) if h <= w else (max(1, round(h * s)), short_side)


def _pair(size: int | Sequence[int], name: str) -> tuple[int, int]:
    if isinstance(size, int):
        size = (size, size)
    size = tuple(int(s) for s in size)
    if len(size) != 2 or min(size) < 1:
        raise ValueError(f"expected {name} as an int or (h, w) of positive ints, got {size}")
    return size  # type: ignore[return-value]


#: keys of ``color_aug`` (BatchPreprocessor) and what each does
COLOR_AUG_KEYS = ("p", "gain", "gamma", "saturation", "noise_std", "noise_p", "blur_p", "blur_kernel")
#: keys of ``depth_aug``: holes (``hole_p``, boxes of ``hole_scale`` of the frame set invalid), near occluders
#: (``occluder_p``, boxes at ``occluder_depth`` metres) and per-pixel dropout (``dropout``)
DEPTH_AUG_KEYS = ("hole_p", "hole_scale", "occluder_p", "occluder_depth", "dropout")
#: keys of ``occlude``: with probability ``p`` a box of ``scale`` of the frame's area and ``aspect`` (width / height)
#: shows something at ``depth`` metres in front of the scene, in the colour and the depth at once
OCCLUDE_KEYS = ("p", "scale", "aspect", "depth")


def _aug_settings(cfg, keys: tuple[str, ...], what: str) -> dict | None:
    """``cfg`` as a plain dict (None when empty), every key one of ``keys`` (else a ValueError naming ``what``)."""
    if not cfg:
        return None
    cfg = dict(cfg)
    unknown = sorted(set(cfg) - set(keys))
    if unknown:
        raise ValueError(f"{what}: unknown keys {unknown}; expected some of {list(keys)}")
    return cfg


def build_depth_aug(cfg) -> dict | None:
    """The checked ``depth_aug`` settings (see :meth:`BatchPreprocessor.corrupt_depth`), or None (off)."""
    cfg = _aug_settings(cfg, DEPTH_AUG_KEYS, "depth_augment")
    if cfg is None:
        return None
    out = {"hole_p": float(cfg.get("hole_p", 0.0)), "occluder_p": float(cfg.get("occluder_p", 0.0)),
           "dropout": float(cfg.get("dropout", 0.0)),
           "hole_scale": tuple(float(v) for v in cfg.get("hole_scale", (0.02, 0.15))),
           "occluder_depth": tuple(float(v) for v in cfg.get("occluder_depth", (0.6, 2.0)))}
    for k in ("hole_p", "occluder_p", "dropout"):
        if not 0 <= out[k] <= 1:
            raise ValueError(f"depth_augment.{k} must be a probability in [0, 1], got {out[k]}")
    for k in ("hole_scale", "occluder_depth"):
        lo_hi = out[k]
        if len(lo_hi) != 2 or not 0 < lo_hi[0] <= lo_hi[1]:
            raise ValueError(f"depth_augment.{k} must be [low, high] with 0 < low <= high, got {list(lo_hi)}")
    return out


def build_occlusion(cfg) -> dict | None:
    """The checked ``occlude`` settings (see :meth:`BatchPreprocessor.occlude_frames`), or None (off)."""
    cfg = _aug_settings(cfg, OCCLUDE_KEYS, "occlude")
    if cfg is None:
        return None
    out = {"p": float(cfg.get("p", 0.5)),
           **{k: tuple(float(v) for v in cfg.get(k, default))
              for k, default in (("scale", (0.05, 0.3)), ("aspect", (0.25, 0.8)), ("depth", (1.0, 2.6)))}}
    if not 0 <= out["p"] <= 1:
        raise ValueError(f"occlude.p must be a probability in [0, 1], got {out['p']}")
    for k in ("scale", "aspect", "depth"):
        lo_hi = out[k]
        if len(lo_hi) != 2 or not 0 < lo_hi[0] <= lo_hi[1]:
            raise ValueError(f"occlude.{k} must be [low, high] with 0 < low <= high, got {list(lo_hi)}")
    if out["scale"][1] > 1:
        raise ValueError(f"occlude.scale is a fraction of the frame's area (at most 1), got {list(out['scale'])}")
    return out


def build_color_aug(cfg) -> KA.AugmentationSequential | None:
    """The colour-only photometric augmentation of ``color_aug`` (see the module docstring), or None."""
    cfg = _aug_settings(cfg, COLOR_AUG_KEYS, "augment")
    if cfg is None:
        return None
    ops: list[nn.Module] = []
    blur_p = float(cfg.get("blur_p", 0.0))
    if blur_p > 0:
        k = int(cfg.get("blur_kernel", 5))
        if k < 3 or k % 2 == 0:
            raise ValueError(f"augment.blur_kernel must be an odd int >= 3, got {k}")
        ops.append(KA.RandomMotionBlur(k, angle=(-180.0, 180.0), direction=(-1.0, 1.0), p=blur_p))
    gain = tuple(float(v) for v in cfg.get("gain", (1.0, 1.0)))
    gamma = tuple(float(v) for v in cfg.get("gamma", (1.0, 1.0)))
    if len(gain) != 2 or len(gamma) != 2 or min(gain) <= 0 or min(gamma) <= 0:
        raise ValueError(f"augment.gain and augment.gamma must be [low, high] of positive numbers, got {gain}, {gamma}")
    if gain != (1.0, 1.0) or gamma != (1.0, 1.0):
        ops.append(KA.RandomGamma(gamma=gamma, gain=gain, p=float(cfg.get("p", 1.0))))
    sat = float(cfg.get("saturation", 0.0))
    if sat > 0:
        ops.append(KA.ColorJiggle(saturation=sat, p=float(cfg.get("p", 1.0))))
    noise = float(cfg.get("noise_std", 0.0))
    if noise > 0:
        ops.append(KA.RandomGaussianNoise(std=noise, p=float(cfg.get("noise_p", 0.5))))
    if not ops:
        return None
    aug = KA.AugmentationSequential(*ops, data_keys=["input"])
    for m in aug.modules():  # Kornia keeps its sampling ranges as buffers: not part of a checkpoint's weights
        m._non_persistent_buffers_set.update(m._buffers)
    return aug


def _jitter_args(color_jitter) -> tuple[float, float, float, float] | None:
    if color_jitter is None or color_jitter is False:
        return None
    if isinstance(color_jitter, (int, float)):
        v = float(color_jitter)
        return (v, v, v, min(v, 0.5) / 4)
    vals = tuple(float(v) for v in color_jitter)
    if len(vals) != 4:
        raise ValueError(f"expected color_jitter as (brightness, contrast, saturation, hue), got {vals}")
    return vals  # type: ignore[return-value]


class BatchPreprocessor(nn.Module):
    """Turn a raw collated batch into network inputs on the batch's device (see the module docstring).

    Args:
        crop_size: output size, ``int`` (square) or ``(h, w)``; the paper uses 224.
        encoding: depth encoding method (``single``, ``triple``, ``normals``, ``jet``, ``mnd``), or ``None``
            for RGB-only models (no ``depth_enc`` in the output).
        max_depth: metres mapped to 1 in the depth channels of the encodings.
        mean, std: colour normalisation after scaling to ``[0, 1]``.
        color_jitter: ``None`` (default: off), a strength ``s`` (brightness, contrast, saturation ``s``, hue
            ``min(s, 0.5)/4``) or ``(brightness, contrast, saturation, hue)`` for
            :class:`kornia.augmentation.ColorJitter`; training only, colour only.
        color_jitter_p: probability of jittering each sample.
        resize_short_side: resize raw frames so that their short side has this length before cropping
            (``None``: the batch is already at its working size, e.g. from the cached data module).
        max_plausible_depth: raise if a finite depth exceeds this many metres (depth in millimetres passed
            as metres); ``None`` skips the check (it costs one device sync per batch).
        normal_sigma: Gaussian smoothing (pixels) of the depth used for normals (``normals``, ``mnd``);
            see :func:`reloc.data.encodings.encode_depth`. ``0`` (default) uses the raw depth.
        color_aug: photometric augmentation of the colour crops in training (step 6 of the module
            docstring; keys :data:`COLOR_AUG_KEYS`), or ``None`` (off).
        depth_aug: sensor faults of the metric depth in training, before it is encoded (holes, near
            occluders, pixel dropout; keys :data:`DEPTH_AUG_KEYS`), or ``None`` (off).
        occlude: something passing in front of the camera in training (a person in a dynamic sequence), in
            the colour and the depth of the same pixels (keys :data:`OCCLUDE_KEYS`;
            :meth:`occlude_frames`), or ``None`` (off).
        crop_pose: a crop is the view of a camera turned towards its centre: output ``crop_rotation`` and turn
            the training pose labels with it (step 5 of the module docstring); ``False``: every crop of a frame
            has the frame's pose.
    """

    def __init__(
        self,
        crop_size: int | Sequence[int] = 224,
        encoding: str | None = "mnd",
        max_depth: float = 10.0,
        mean: Sequence[float] = IMAGENET_MEAN,
        std: Sequence[float] = IMAGENET_STD,
        color_jitter: float | Sequence[float] | None = None,
        color_jitter_p: float = 1.0,
        resize_short_side: int | None = None,
        max_plausible_depth: float | None = 100.0,
        normal_sigma: float = 0.0,
        color_aug=None,
        depth_aug=None,
        crop_pose: bool = False,
        occlude=None,
    ):
        super().__init__()
        self.crop_pose = bool(crop_pose)
        self.color_aug = build_color_aug(color_aug)
        self.depth_aug = build_depth_aug(depth_aug)
        self.occlude = build_occlusion(occlude)
        self.crop_size = _pair(crop_size, "crop_size")
        self.encoding = None if encoding is None else check_method(encoding)
        if not max_depth > 0:
            raise ValueError(f"expected max_depth > 0, got {max_depth}")
        self.max_depth = float(max_depth)
        if not normal_sigma >= 0:
            raise ValueError(f"expected normal_sigma >= 0, got {normal_sigma}")
        self.normal_sigma = float(normal_sigma)
        #: what this preprocessor encodes (``None``: RGB only); a precomputed ``depth_enc`` must have its key
        self.encoding_spec = None if encoding is None else EncodingSpec(encoding, max_depth, normal_sigma)
        if len(mean) != 3 or len(std) != 3:
            raise ValueError(f"expected 3 values each for mean and std, got {list(mean)} and {list(std)}")
        if min(std) <= 0:
            raise ValueError(f"expected std > 0, got {list(std)}")
        self.register_buffer("mean", torch.tensor([float(m) for m in mean]), persistent=False)
        self.register_buffer("std", torch.tensor([float(s) for s in std]), persistent=False)
        self.resize_short_side = None if resize_short_side is None else int(resize_short_side)
        if self.resize_short_side is not None and self.resize_short_side < 1:
            raise ValueError(f"expected resize_short_side >= 1 or None, got {resize_short_side}")
        self.max_plausible_depth = max_plausible_depth

        self.color_jitter = _jitter_args(color_jitter)
        train_ops: list[nn.Module] = [KA.RandomCrop(self.crop_size)]
        if self.color_jitter is not None:
            train_ops.append(KA.ColorJitter(*self.color_jitter, p=color_jitter_p))
        self.train_aug = KA.AugmentationSequential(*train_ops, data_keys=["input", "mask"])
        self.sample_aug = KA.AugmentationSequential(KA.RandomCrop(self.crop_size), data_keys=["input", "mask"])
        self.eval_aug = KA.AugmentationSequential(KA.CenterCrop(self.crop_size), data_keys=["input", "mask"])

    def corrupt_depth(self, depth: torch.Tensor) -> torch.Tensor:
        """Training-time depth faults (``depth_aug``), per sample: with probability ``hole_p`` a box of
        ``hole_scale`` of the frame loses its depth (0, as a Kinect's holes), with ``occluder_p`` a box gets
        a constant depth in ``occluder_depth`` metres (something close in front of the sensor), and a
        ``dropout`` fraction of the pixels is lost. What a fast or a crowded sequence does to the depth."""
        a = self.depth_aug
        B, _, H, W = depth.shape
        out = depth.clone()
        dev = depth.device
        if a["hole_p"] > 0:
            hole = _boxes(B, H, W, a["hole_scale"], dev) & (torch.rand(B, device=dev) < a["hole_p"])[:, None, None]
            out[:, 0][hole] = 0.0
        if a["occluder_p"] > 0:
            occ = _boxes(B, H, W, a["hole_scale"], dev) & (torch.rand(B, device=dev) < a["occluder_p"])[:, None, None]
            near = torch.empty(B, device=dev).uniform_(*a["occluder_depth"])[:, None, None].expand(B, H, W)
            out[:, 0][occ] = near[occ].to(out.dtype)
        if a["dropout"] > 0:
            out[:, 0][torch.rand(B, H, W, device=dev) < a["dropout"]] = 0.0
        return out

    def occlude_frames(self, color: torch.Tensor, depth: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Training-time occluders (``occlude``), per sample: with probability ``p`` an axis-aligned box
        (``scale`` of the frame's area, ``aspect`` = width / height: upright, as a person walking past) shows a
        surface at one depth in ``depth`` metres, in the depth and in the colour of the same pixels. Its
        colour is a random hue shaded by a coarse random texture (a 4x6 grid of brightness factors in
        [0.6, 1], bilinearly upsampled), so neither stream can tell it by one colour. Frames: ``color``
        float ``(B, 3, H, W)`` in [0, 1], ``depth`` metres ``(B, 1, H, W)`` or None; returns new tensors."""
        a = self.occlude
        B, _, H, W = color.shape
        dev = color.device
        box = _boxes(B, H, W, a["scale"], dev, aspect=a["aspect"]) & (torch.rand(B, device=dev) < a["p"])[:, None, None]
        shade = 0.6 + 0.4 * torch.rand(B, 1, 4, 6, device=dev)
        shade = torch.nn.functional.interpolate(shade, size=(H, W), mode="bilinear", align_corners=False)
        fill = torch.rand(B, 3, 1, 1, device=dev) * shade
        color = torch.where(box[:, None], fill.to(color.dtype), color)
        if depth is not None:
            near = torch.empty(B, 1, 1, 1, device=dev).uniform_(*a["depth"]).to(depth.dtype)
            depth = torch.where(box[:, None], near, depth)
        return color, depth

    @property
    def depth_channels(self) -> int:
        """Channels of ``depth_enc`` (0 for RGB-only)."""
        return 0 if self.encoding is None else CHANNELS[self.encoding]

    def extra_repr(self) -> str:
        return (
            f"crop_size={self.crop_size}, encoding={self.encoding!r}, max_depth={self.max_depth}, "
            f"color_jitter={self.color_jitter}, resize_short_side={self.resize_short_side}, "
            f"normal_sigma={self.normal_sigma}"
        )

    # ------------------------------------------------------------------ checks
    def _check(self, batch: dict) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor]:
        if not isinstance(batch, dict):
            raise TypeError(f"expected a batch dict, got {type(batch).__name__}")
        for key in ("color", "K"):
            if key not in batch:
                raise KeyError(f"batch has no {key!r} (keys: {sorted(batch)})")
        color, K = batch["color"], batch["K"]
        if not isinstance(color, torch.Tensor) or color.dim() != 4 or color.shape[1] != 3:
            raise ValueError(f"expected color (B, 3, H, W), got {_desc(color)}")
        if color.dtype != torch.uint8:
            raise TypeError(f"expected raw color as uint8 (B, 3, H, W), got {color.dtype}")
        B, _, H, W = color.shape
        if B == 0:
            raise ValueError("expected a non-empty batch, got B = 0")
        if not isinstance(K, torch.Tensor) or tuple(K.shape) != (B, 3, 3):
            raise ValueError(f"expected K ({B}, 3, 3), got {_desc(K)}")
        if not K.is_floating_point():
            raise TypeError(f"expected floating K, got {K.dtype}")
        depth = batch.get("depth")
        if depth is None:
            if self.encoding is not None:
                raise KeyError(f"encoding={self.encoding!r} needs batch['depth'], which is missing")
            return color, None, K
        if not isinstance(depth, torch.Tensor) or tuple(depth.shape) != (B, 1, H, W):
            raise ValueError(f"expected depth ({B}, 1, {H}, {W}) (like color), got {_desc(depth)}")
        if not depth.is_floating_point():
            raise TypeError(
                f"expected metric depth as a floating tensor (metres, 0 = invalid), got {depth.dtype}; "
                "raw sensor units must be divided by the depth scale (e.g. 1000 for millimetres) first"
            )
        if self.max_plausible_depth is not None:
            # non-finite values count as 0 (invalid); one sync
            lo, hi = torch.stack(torch.aminmax(depth.nan_to_num(0.0, posinf=0.0, neginf=0.0))).tolist()
            if lo < 0:
                raise ValueError(f"expected depth >= 0 (metres, 0 = invalid), got a minimum of {lo:g}")
            if hi > self.max_plausible_depth:
                raise ValueError(
                    f"depth reaches {hi:g}, beyond max_plausible_depth={self.max_plausible_depth:g} m: "
                    "is it in millimetres (or other sensor units) rather than metres?"
                )
        return color, depth, K

    def _precomputed(self, batch: dict, depth_shape: torch.Size, train: bool) -> torch.Tensor | None:
        """The batch's precomputed encoding as float ``(B, C, H, W)`` in ``[0, 1]``, or ``None`` to encode here."""
        enc = batch.get("depth_enc")
        if enc is None:
            return None
        spec = batch.get("depth_enc_spec")
        spec = spec[0] if isinstance(spec, (list, tuple)) and spec else spec
        if spec != self.encoding_spec.key:
            raise ValueError(
                f"the batch's precomputed depth encoding is {spec!r}, but this model encodes {self.encoding_spec.key!r}; "
                "the data module's cache must be set to the model's encoding (RelocDataModule.use_encoding)"
            )
        B, _, H, W = depth_shape
        C = self.encoding_spec.channels
        if not isinstance(enc, torch.Tensor) or enc.dtype != torch.uint16 or tuple(enc.shape) != (B, C, H, W):
            raise ValueError(f"expected a precomputed depth_enc uint16 ({B}, {C}, {H}, {W}) (the frames' size; "
                             f"not combinable with resize_short_side), got {_desc(enc)}")
        if train and (self.depth_aug is not None or self.occlude is not None):
            return None  # the depth is corrupted or occluded before encoding: encode it here
        return enc.to(torch.float32) * (1.0 / ENC_LEVELS)

    # ----------------------------------------------------------------- forward
    def forward(self, batch: dict, train: bool | None = None, n_crops: int = 1) -> dict:
        """Preprocess ``batch``; ``train=None`` follows ``self.training``. See the module docstring."""
        if train is None:
            train = self.training
        if not isinstance(n_crops, int) or n_crops < 1:
            raise ValueError(f"expected n_crops >= 1, got {n_crops!r}")
        color, depth, K = self._check(batch)
        B = color.shape[0]
        K = K.float()
        color = color.float() / 255.0
        if depth is not None:
            depth = depth.float()

        if self.resize_short_side is not None:
            H, W = color.shape[-2:]
            h2, w2 = resized_shape(H, W, self.resize_short_side)
            color = resize(color, (h2, w2), interpolation="bilinear", antialias=True).clamp(0.0, 1.0)
            if depth is not None:
                depth = resize(depth, (h2, w2), interpolation="nearest-exact")
            K = scale_intrinsics(K, w2 / W, h2 / H)

        H, W = color.shape[-2:]
        ch, cw = self.crop_size
        if ch > H or cw > W:
            raise ValueError(f"crop_size {self.crop_size} does not fit in the {H}x{W} frame")

        if train and self.occlude is not None:
            color, depth = self.occlude_frames(color, depth)
        if train and depth is not None and self.depth_aug is not None:
            depth = self.corrupt_depth(depth)

        # Encode the full frame (or take its precomputed encoding), then crop (see the module docstring).
        masks = None
        if depth is not None:
            parts = [depth]
            if self.encoding is not None:
                cached = self._precomputed(batch, depth.shape, train)
                parts.append(self.encoding_spec.encode(depth, K) if cached is None else cached)
            masks = torch.cat(parts, dim=1)

        frame_index, color, K, masks = (_repeat_rows(t, B, n_crops)
                                        for t in (torch.arange(B, device=color.device), color, K, masks))

        aug = self.train_aug if train else self.sample_aug if n_crops > 1 else self.eval_aug
        params = aug.forward_parameters(color.shape)
        if masks is not None:
            color, masks = aug(color, masks, params=params, data_keys=["input", "mask"])
        else:
            color = aug(color, params=params, data_keys=["input"])
        src = next(p.data["src"] for p in params if p.name.startswith(("RandomCrop", "CenterCrop")))
        x0, y0 = src[:, 0].round().long().to(color.device).unbind(1)

        out: dict = {}
        for key, value in batch.items():  # pass-through keys first; the processed ones overwrite them
            if key not in ("color", "depth", "K", *PRECOMPUTED_KEYS):
                out[key] = _repeat_rows(value, B, n_crops)
        if train and self.color_aug is not None:
            color = self.color_aug(color.clamp(0.0, 1.0))
        out["color"] = normalize(color.clamp(0.0, 1.0), self.mean.to(color), self.std.to(color))
        if masks is not None:
            out["depth"] = masks[:, :1]
            if self.encoding is not None:
                out["depth_enc"] = masks[:, 1:]
        out.update(K=crop_intrinsics(K, x0, y0), crop_box=torch.stack([x0, y0, x0 + cw, y0 + ch], dim=1),
                   frame_index=frame_index)
        if self.crop_pose:
            out["crop_rotation"] = self.crop_rotation(K, x0, y0, (H, W))
            if train and "pose" in out:
                out["pose"] = rotate_camera(out["pose"], out["crop_rotation"]).to(out["pose"].dtype)
        return out

    def crop_rotation(self, K: torch.Tensor, x0: torch.Tensor, y0: torch.Tensor, frame: tuple[int, int]) -> torch.Tensor:
        """``(N, 3, 3)``: the turn from the camera of the centre crop of a ``frame`` (H, W) to one looking through
        the centre of the crops at ``(x0, y0)`` (intrinsics ``K`` of the frame), in camera axes."""
        ref = self.eval_aug.forward_parameters((1, 3, *frame))
        ref = next(p.data["src"] for p in ref if p.name.startswith("CenterCrop"))[0, 0].round().to(K)
        half = torch.tensor([(self.crop_size[1] - 1) / 2, (self.crop_size[0] - 1) / 2], device=K.device, dtype=K.dtype)
        centres = torch.stack([x0, y0], dim=1).to(K) + half
        rays = torch.linalg.solve(K, torch.cat([centres, torch.ones_like(centres[:, :1])], dim=1).unsqueeze(-1))
        ref_ray = torch.linalg.solve(K, torch.cat([ref + half, torch.ones_like(half[:1])]).expand(len(K), 3).unsqueeze(-1))
        return rotation_between(ref_ray.squeeze(-1), rays.squeeze(-1))


def _boxes(n: int, H: int, W: int, scale: tuple[float, float], device,
           aspect: tuple[float, float] = (math.exp(-1.0), math.exp(1.0))) -> torch.Tensor:
    """``(n, H, W)`` bool masks of one random axis-aligned box each, covering ``scale`` of the frame's area, its
    width / height log-uniform in ``aspect``."""
    area = torch.empty(n, device=device).uniform_(*scale) * H * W
    aspect = torch.exp(torch.empty(n, device=device).uniform_(math.log(aspect[0]), math.log(aspect[1])))
    h = (area / aspect).sqrt().clamp(1, H)
    w = (area * aspect).sqrt().clamp(1, W)
    y0 = torch.rand(n, device=device) * (H - h)
    x0 = torch.rand(n, device=device) * (W - w)
    ys = torch.arange(H, device=device)[None, :, None]
    xs = torch.arange(W, device=device)[None, None, :]
    return ((ys >= y0[:, None, None]) & (ys < (y0 + h)[:, None, None])
            & (xs >= x0[:, None, None]) & (xs < (x0 + w)[:, None, None]))


def _repeat_rows(value, B: int, n: int):
    """Repeat a per-frame tensor or list ``n`` times per frame (frame-major); pass anything else through."""
    if n == 1:
        return value
    if isinstance(value, torch.Tensor) and value.dim() > 0 and value.shape[0] == B:
        return value.repeat_interleave(n, dim=0)
    if isinstance(value, (list, tuple)) and len(value) == B:
        return [v for v in value for _ in range(n)]
    return value


def _desc(x) -> str:
    if isinstance(x, torch.Tensor):
        return f"{tuple(x.shape)} {x.dtype}"
    return type(x).__name__
