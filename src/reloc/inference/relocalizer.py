"""Relocalization as a function: a trained checkpoint in, camera poses of RGB-D frames out.

::

    from reloc.inference.relocalizer import Relocalizer

    reloc = Relocalizer.from_checkpoint("outputs/default/finetune_all/final.ckpt")
    p = reloc.predict(color, depth, K)      # color (H, W, 3) uint8, depth (H, W) metres, K (3, 3)
    p.pose       # (7,) float64: x y z qw qx qy qz, camera-to-world, unit quaternion with qw >= 0
    p.matrix     # (4, 4) camera-to-world
    ps = reloc.predict(colors, depths, K)   # a batch: (B, H, W, 3), (B, H, W), K (3, 3) shared or (B, 3, 3)
    ps.pose      # (B, 7)

    bayes = Relocalizer.from_checkpoint(path, samples=30)   # Bayesian: MC dropout over 30 random crops
    p = bayes.predict(color, depth, K)
    p.position_std_m, p.orientation_std_deg                 # the per-frame uncertainty

Inputs of :meth:`Relocalizer.predict` (one frame, or a batch with a leading ``B``):

- ``color``: RGB ``uint8``, a numpy array ``(H, W, 3)`` / ``(B, H, W, 3)`` (channel-last, as PIL and
  OpenCV give it; convert BGR to RGB first), a torch tensor ``(3, H, W)`` / ``(B, 3, H, W)``
  (channel-first, as torchvision gives it), or a PIL image.
- ``depth``: floating metres, ``0`` = invalid, ``(H, W)`` (or ``(1, H, W)``) / ``(B, H, W)`` (or
  ``(B, 1, H, W)``), numpy or torch, the same ``H, W`` as the colour (register or resize it first).
  NaN and Inf count as invalid, exactly as the data pipeline treats them. Integer depth (raw sensor
  units) is refused: divide it by the depth scale first (1000 for millimetres, 5000 for TUM).
  Needed by every model with a depth input (the dual-stream network, PoseNet on depth or RGB-D);
  ignored by an RGB-only PoseNet.
- ``K``: the depth camera's 3x3 intrinsics at the resolution of the frames given, shared ``(3, 3)``
  or per frame ``(B, 3, 3)``. Needed by the encodings that compute surface normals (``normals`` and
  the paper's ``mnd``); the others (``single``, ``triple``, ``jet``, RGB) do not use it.

Preprocessing is exactly what evaluation does (``python -m reloc.evaluate``), so the API and
``predictions.csv`` agree for the same frames: every frame is resized to the checkpoint's
``short_side`` by :func:`reloc.data.cache.resize_frame` (PIL bilinear colour, nearest depth, ``K`` scaled
on the half-pixel grid), as the data module's cache does; then the stage module's
:class:`~reloc.data.transforms.BatchPreprocessor` (``train=False``: Kornia depth encoding of the whole
frame, the centre crop, colour normalisation), then the network, run by a backend (:mod:`reloc.inference.backends`;
``backend=``): ``eager`` has the same arithmetic as :func:`reloc.scoring.scorer.run_model` (bit for bit), ``onnx``
(ONNX Runtime, what ``auto`` picks on a CPU: about 3x faster there) and ``torchscript`` (frozen, batch norm
folded) agree with it within float32 rounding. ``samples > 1`` is :func:`reloc.experiment.stages.sampling.predict`
(dropout active when ``dropout``, that many random crops per frame, averaged; the random crops and
dropout masks come from torch's global RNG, so ``torch.manual_seed`` makes them reproducible).

Which head: the one ``predictions.csv`` of ``reloc.evaluate`` reports (:data:`reloc.experiment.registry.PRIMARY_ORDER`):
``fused`` for the dual-stream stages two and three, ``pose`` for a PoseNet, and for a stage-one
(``separate``) checkpoint, whose fusion layers are untrained, the colour stream. ``head="depth"``
(or ``"color"``) picks a stream of a dual-stream checkpoint instead. Both streams always run:
a dual-stream checkpoint needs depth whichever head is reported.

**Refinement** (:mod:`reloc.refine`): a checkpoint whose folder holds the scene map of its training frames
(``map.npz``, with ``refine.json``: what every training stage writes) is loaded with a
:class:`~reloc.refine.refiner.Refiner`; :meth:`Relocalizer.predict` then aligns each frame's own depth (at the
resolution given, with ``K``) to the map from the network's pose, and returns the refined pose where the alignment
is accepted (``Prediction.refined``; the network's pose in ``Prediction.network_pose``, the fitness measures in
``Prediction.fitness``). ``from_checkpoint(path, refine="none")`` returns the network's poses only; the
TorchScript / ONNX exports are the network alone.

Bad input raises ``ValueError`` / ``TypeError`` naming the argument and what was expected; a file that
is not a reloc checkpoint raises :class:`reloc.experiment.checkpoints.CheckpointError`.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from PIL import Image

from reloc.inference.backends import EagerBackend, build_backend, resolve_backend
from reloc.common.config import check_samples
from reloc.experiment.stages.sampling import predict as bayesian_predict, run_batches
from reloc.inference.networks import choose_head, example_inputs, module_heads, placeholder_K
from reloc.experiment.checkpoints import load_module, resolve_checkpoint
from reloc.data.cache import resize_frame
from reloc.data.io import intrinsics_problem
from reloc.data.encodings import valid_depth_mask
from reloc.models import pick_device
from reloc.common.geometry import pose_to_matrix

log = logging.getLogger(__name__)

__all__ = ["INTRINSICS_ENCODINGS", "Prediction", "Relocalizer", "choose_head", "module_heads", "placeholder_K",
           "resize_inputs"]

#: depth encodings that compute surface normals from the depth and the intrinsics (reloc.data.encodings)
INTRINSICS_ENCODINGS = ("normals", "mnd")


@dataclass(frozen=True)
class Prediction:
    """The poses :meth:`Relocalizer.predict` returns (one frame: no leading ``B``).

    ``pose``: ``(7,)`` / ``(B, 7)`` float64, ``x y z qw qx qy qz``, camera-to-world, metres, unit
    quaternion with ``qw >= 0``. ``matrix``: ``(4, 4)`` / ``(B, 4, 4)`` camera-to-world.
    ``position_std_m`` / ``orientation_std_deg``: the Bayesian uncertainty (a float / ``(B,)``),
    only when sampling (``samples > 1``), else ``None``. ``head``: the head that gave the poses.
    ``depth_valid_fraction``: the fraction of the frame's pixels with a valid depth (``None`` for a model
    without depth input); ``depth_fallback``: ``True`` where that fraction was below ``min_valid_depth`` and the
    dual-stream network's colour stream gave the pose instead of ``head`` (see :class:`Relocalizer`).
    """

    pose: np.ndarray
    matrix: np.ndarray
    position_std_m: np.ndarray | float | None = None
    orientation_std_deg: np.ndarray | float | None = None
    head: str = ""
    depth_valid_fraction: np.ndarray | float | None = None
    depth_fallback: np.ndarray | bool | None = None
    #: with a map (refinement, :mod:`reloc.refine`): whether the pose is the map-refined one (else the network's);
    #: the network's pose; the refinement's fitness measures (``inlier_fraction``, ``rmse_m``, ``degeneracy``,
    #: ``visual_inliers``, ``margin``: a float / ``(B,)`` each, NaN where not registered), the start it came from
    #: and its status (``accepted``, ``rejected`` or why it did not run)
    refined: np.ndarray | bool | None = None
    network_pose: np.ndarray | None = None
    fitness: dict | None = None
    refine_start: list | str | None = None
    refine_status: list | str | None = None

    @property
    def position(self) -> np.ndarray:
        """``(3,)`` / ``(B, 3)`` camera centre in world coordinates, metres."""
        return self.pose[..., :3]

    @property
    def quaternion(self) -> np.ndarray:
        """``(4,)`` / ``(B, 4)`` camera-to-world rotation ``(qw, qx, qy, qz)``, ``qw >= 0``."""
        return self.pose[..., 3:]


def resize_inputs(
    color: torch.Tensor, depth: torch.Tensor | None, K: torch.Tensor | None, short_side: int | None
) -> dict[str, torch.Tensor]:
    """One checked frame (``color`` uint8 ``(3, H, W)``, ``depth`` float32 ``(1, H, W)`` or ``None``,
    ``K`` float32 ``(3, 3)`` or ``None``) resized like the data module's cache (:func:`resize_frame`).

    Returns ``{"color", "depth", "K"}`` at the working resolution; a missing depth becomes all zeros
    (invalid) and a missing ``K`` :func:`placeholder_K`, for the models that use neither.
    """
    H, W = color.shape[-2:]
    if depth is None:
        depth = torch.zeros((1, H, W), dtype=torch.float32)
    if K is None:
        K = placeholder_K(H, W)
    c, d, k = resize_frame(color, depth, K, short_side)
    return {"color": c.contiguous(), "depth": d.contiguous(), "K": k}


# ------------------------------------------------------------------------------ input checks


def _is_array(x: Any) -> bool:
    return isinstance(x, (np.ndarray, torch.Tensor))


def _shape(x: Any) -> str:
    if _is_array(x):
        return f"shape {tuple(x.shape)} ({x.dtype})"
    return f"a {type(x).__name__}"


def _as_color(color: Any) -> tuple[torch.Tensor, bool]:
    """``(B, 3, H, W)`` uint8 tensor and whether a batch was given."""
    if isinstance(color, Image.Image):
        color = np.asarray(color.convert("RGB"))
    if not _is_array(color):
        raise TypeError(f"color: expected an RGB uint8 numpy array (H, W, 3), a torch tensor (3, H, W) or a PIL "
                        f"image, got {_shape(color)}")
    numpy = isinstance(color, np.ndarray)
    layout = "(H, W, 3) / (B, H, W, 3) (numpy arrays are channel-last)" if numpy else \
        "(3, H, W) / (B, 3, H, W) (torch tensors are channel-first)"
    if color.ndim not in (3, 4) or color.shape[-1 if numpy else -3] != 3:
        raise ValueError(f"color: expected an RGB image {layout}, got {_shape(color)}")
    t = torch.from_numpy(np.ascontiguousarray(color)) if numpy else color.detach().cpu()
    if t.dtype != torch.uint8:
        if t.is_floating_point() and not torch.isfinite(t).all():
            raise ValueError(f"color: contains NaN or Inf ({_shape(color)}); expected uint8 RGB values 0-255")
        hint = (" (for floats in [0, 1] pass (img * 255).round() as uint8)" if t.is_floating_point() else "")
        raise TypeError(f"color: expected uint8 RGB values 0-255, got {t.dtype}{hint}")
    batched = t.ndim == 4
    t = t if batched else t.unsqueeze(0)
    if numpy:
        t = t.permute(0, 3, 1, 2)
    if t.shape[0] == 0:
        raise ValueError("color: expected at least one frame, got an empty batch (B = 0)")
    if min(t.shape[-2:]) < 3:
        raise ValueError(f"color: expected an image of at least 3x3 pixels, got {tuple(t.shape[-2:])} (H, W)")
    return t.contiguous(), batched


def _as_depth(depth: Any, B: int, H: int, W: int, batched: bool, max_plausible: float | None) -> torch.Tensor:
    """``(B, 1, H, W)`` float32 metres with non-finite values set to 0 (invalid)."""
    if not _is_array(depth):
        raise TypeError(f"depth: expected a numpy array or torch tensor of metres, got {_shape(depth)}")
    t = torch.from_numpy(np.asarray(depth)) if isinstance(depth, np.ndarray) else depth.detach().cpu()
    want = f"({B}, {H}, {W}) or ({B}, 1, {H}, {W})" if batched else f"({H}, {W}) or (1, {H}, {W})"
    if batched:
        ok = (t.ndim == 3 and t.shape[0] == B) or (t.ndim == 4 and t.shape[:2] == (B, 1))
    else:
        ok = t.ndim == 2 or (t.ndim == 3 and t.shape[0] == 1)
    if not ok:
        raise ValueError(f"depth: expected {want} (like color), got {_shape(depth)}")
    if tuple(t.shape[-2:]) != (H, W):
        raise ValueError(
            f"depth: is {t.shape[-2]}x{t.shape[-1]} (H x W) but color is {H}x{W}; colour and depth must have "
            "the same size (resize or register the depth to the colour image first)"
        )
    if not t.is_floating_point():
        raise TypeError(
            f"depth: expected metric depth as floats (metres, 0 = invalid), got {t.dtype}; divide raw sensor "
            "values by the depth scale first (e.g. depth / 1000 for millimetres, / 5000 for TUM RGB-D)"
        )
    t = t.reshape(B, 1, H, W).float()
    t = torch.where(torch.isfinite(t), t, torch.zeros_like(t))  # NaN / Inf: invalid, as the data pipeline does
    lo, hi = float(t.min()), float(t.max())
    if lo < 0:
        raise ValueError(f"depth: expected metres >= 0 (0 = invalid), got a minimum of {lo:g}")
    if max_plausible is not None and hi > max_plausible:
        raise ValueError(
            f"depth: reaches {hi:g}, beyond {max_plausible:g} m: is it in millimetres or other sensor units? "
            "Divide by the depth scale (e.g. 1000) to get metres"
        )
    return t.contiguous()


def _as_K(K: Any, B: int) -> torch.Tensor:
    """``(B, 3, 3)`` float32, every matrix a plausible pinhole K."""
    if not _is_array(K):
        if isinstance(K, Sequence) and not isinstance(K, str):
            K = np.asarray(K, dtype=np.float64)
        else:
            raise TypeError(f"K: expected a 3x3 matrix (numpy, torch or nested lists), got {_shape(K)}")
    a = K.detach().cpu().numpy() if isinstance(K, torch.Tensor) else np.asarray(K)
    if a.dtype == bool or not np.issubdtype(a.dtype, np.number):
        raise TypeError(f"K: expected a numeric 3x3 matrix, got dtype {a.dtype}")
    a = a.astype(np.float64)
    if a.shape == (3, 3):
        a = np.broadcast_to(a, (B, 3, 3))
    elif a.shape != (B, 3, 3):
        raise ValueError(f"K: expected a 3x3 matrix (shared) or ({B}, 3, 3) (one per frame), got shape {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError("K: contains NaN or Inf; expected finite intrinsics [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]")
    for i, k in enumerate(a):
        problem = intrinsics_problem(k)
        if problem is not None:
            where = "K" if B == 1 else f"K[{i}]"
            raise ValueError(f"{where}: not a pinhole intrinsics matrix: {problem}")
    return torch.from_numpy(np.array(a, dtype=np.float32))


# ------------------------------------------------------------------------------ the API


class Relocalizer:
    """A trained stage module as a pose function (see the module docstring).

    Args:
        module: a stage LightningModule (``reloc.experiment.stages``), e.g. from :func:`reloc.experiment.checkpoints.load_module`.
        short_side: the short image side in pixels frames are resized to before the crop (the training run's
            ``data.short_side``; ``None``: as given).
        samples: ``0``/``1``: deterministic (centre crop, dropout off); ``N > 1``: Bayesian sampling.
        dropout: keep dropout active while sampling (``False``: random crops only).
        head: which head's poses (default: the primary head, see the module docstring).
        device: ``"auto"`` (CUDA, then MPS, then the CPU), ``"cpu"``, ``"cuda"``, a ``torch.device``.
        max_rows: at most this many rows (frames x samples) per network pass when sampling.
        checkpoint: where the module came from (for messages and provenance; the ONNX backend caches its
            export by this file).
        backend: what runs the network after the PyTorch preprocessing (:mod:`reloc.inference.backends`): ``auto``
            (default: ONNX Runtime for deterministic prediction on the CPU when ``onnxruntime`` is installed,
            else eager PyTorch), ``eager`` (the arithmetic of ``reloc.evaluate``, bit for bit), ``torchscript``
            or ``onnx``; sampling (``samples > 1``) needs ``eager``.
        min_valid_depth: the fraction of a frame's pixels that must have a valid depth (finite, > 0) for the
            depth to be used (default 0.1). Below it (the sensor covered, unplugged, too close) a dual-stream
            network reports its **colour stream's** pose for that frame, flagged in
            ``Prediction.depth_fallback`` (its fused and depth heads would read an empty depth image); a
            PoseNet on depth or RGB-D, which has no colour-only head, refuses the frame with ``ValueError``,
            as ``head="depth"`` does. ``0`` turns the check off.
        refiner: a :class:`reloc.refine.Refiner` with its map: every pose is refined against it (``None``: none).

    The module is moved to ``device`` and put in eval mode.
    """

    def __init__(
        self,
        module,
        short_side: int | None,
        samples: int = 0,
        dropout: bool = True,
        head: str | None = None,
        device: str | torch.device = "auto",
        max_rows: int | None = 512,
        checkpoint: str | Path | None = None,
        backend: str = "auto",
        min_valid_depth: float = 0.1,
        refiner=None,
    ):
        if not 0.0 <= float(min_valid_depth) <= 1.0:
            raise ValueError(f"min_valid_depth: expected a fraction of the frame's pixels in [0, 1], got {min_valid_depth!r}")
        self.min_valid_depth = float(min_valid_depth)
        check_samples(samples, least=0)
        if short_side is not None and (isinstance(short_side, bool) or int(short_side) != short_side or short_side < 1):
            raise ValueError(f"short_side: expected a positive number of pixels, got {short_side!r}")
        self.module = module
        #: a :class:`reloc.refine.Refiner` with its map: the network's pose of every frame is refined against it
        self.refiner = refiner
        self.checkpoint = str(checkpoint) if checkpoint is not None else None
        self.short_side = None if short_side is None else int(short_side)
        self.samples = int(samples)
        self.dropout = bool(dropout)
        self.max_rows = max_rows
        crop = min(module.preprocess.crop_size)
        if self.short_side is not None and self.short_side < crop:
            raise ValueError(f"short_side={self.short_side} is smaller than the model's {crop}-pixel crop")
        self.heads = module_heads(module)
        self.head = choose_head(module, head)
        self.device = pick_device(device) if isinstance(device, str) and device.lower() in ("auto", "gpu") \
            else torch.device(device)
        self.module.to(self.device).eval()
        self.backend_name = resolve_backend(str(backend), self.samples, self.device)
        self.backend = None
        if self.samples <= 1:
            example: tuple = ()
            if self.backend_name != "eager":  # tracing and export need inputs of the right shapes
                example = tuple(t.to(self.device) for t in example_inputs(self.module.cpu(), 2, seed=0))
                self.module.to(self.device)
            self.backend = build_backend(self.backend_name, self.module, self.head, self.device, example,
                                         checkpoint=self.checkpoint)

    @classmethod
    def from_checkpoint(cls, path: str | Path, device: str | torch.device = "auto", *, short_side: int | None = None,
                        refine: Any = "auto", **kwargs: Any) -> Relocalizer:
        """Load a reloc checkpoint (any stage) with :func:`reloc.experiment.checkpoints.load_module`. ``path``: the checkpoint
        file, a stage folder (its ``final.ckpt``) or an experiment folder (the ``final.ckpt`` of its last trained
        stage: ``finetune_all``, else ``finetune_fc``, ``separate``, ``single``; :func:`reloc.experiment.checkpoints.resolve_checkpoint`).

        ``short_side``: ``None`` takes the one the checkpoint records (``data.short_side`` of its
        training run); a checkpoint that records none needs it here. ``kwargs``: the other arguments of
        :class:`Relocalizer` (``samples``, ``dropout``, ``head``, ``max_rows``, ``backend``, ``min_valid_depth``).

        ``refine``: ``"auto"`` (default) refines every pose against the scene map saved beside the checkpoint when
        there is one (``map.npz`` and ``refine.json``, written when the stage trained; the settings and thresholds
        recorded there); ``"none"`` (or ``None``) returns the network's poses; a ``refine`` config mapping (the keys
        of ``conf/refine/gicp.yaml``) uses those settings with the saved map.
        """
        path = resolve_checkpoint(path)
        module = load_module(path)
        if short_side is None:
            short_side = module.hparams.get("short_side")
            if short_side is None:
                raise ValueError(
                    f"{path}: the checkpoint records no short_side (the data.short_side its frames were resized to "
                    "before cropping); pass short_side= (e.g. 128 for the CPU default, 256 for experiment=paper)"
                )
        refiner = None
        if refine not in (None, "none", False):
            from reloc.scoring.refinement import load_stage_refiner

            refiner = load_stage_refiner(None if refine == "auto" else refine, Path(path).parent)
        return cls(module, short_side, device=device, checkpoint=path, refiner=refiner, **kwargs)

    # -- what the model needs ---------------------------------------------------------------
    @property
    def encoding(self) -> str | None:
        """The depth encoding the model uses (``None``: RGB only)."""
        return self.module.inputs.get("encoding")

    @property
    def needs_depth(self) -> bool:
        return self.encoding is not None

    @property
    def needs_intrinsics(self) -> bool:
        return self.encoding in INTRINSICS_ENCODINGS

    @property
    def crop(self) -> tuple[int, int]:
        return tuple(self.module.preprocess.crop_size)  # type: ignore[return-value]

    @property
    def stage(self) -> str:
        return self.module.stage_name

    def describe(self) -> dict:
        """What this relocalizer runs (for provenance files)."""
        model = self.module.hparams["model"]
        return {"checkpoint": self.checkpoint, "stage": self.stage, "model": model.get("name"),
                "backbone": model.get("backbone"), "inputs": dict(self.module.inputs), "head": self.head,
                "short_side": self.short_side, "crop": list(self.crop), "samples": self.samples,
                "dropout": self.dropout if self.samples > 1 else False, "device": str(self.device),
                "backend": self.backend_name}

    def __repr__(self) -> str:
        return (f"Relocalizer(stage={self.stage!r}, head={self.head!r}, encoding={self.encoding!r}, "
                f"short_side={self.short_side}, crop={self.crop}, samples={self.samples}, device={self.device}, "
                f"backend={self.backend_name!r})")

    # -- steps ------------------------------------------------------------------------------
    def prepare(self, color: Any, depth: Any = None, K: Any = None) -> tuple[dict[str, torch.Tensor], bool]:
        """Check and resize raw frames into a collated batch on the CPU; returns ``(batch, batched)``."""
        c, d, k, batched = self.check_inputs(color, depth, K)
        return self.resize(c, d, k), batched

    def check_inputs(self, color: Any, depth: Any = None, K: Any = None):
        """The raw frames checked and collated: ``(color (B, 3, H, W) uint8, depth (B, 1, H, W) or None, K (B, 3, 3)
        or None, batched)``."""
        c, batched = _as_color(color)
        B, _, H, W = c.shape
        d = None
        if depth is not None:
            d = _as_depth(depth, B, H, W, batched, self.module.preprocess.max_plausible_depth)
        elif self.needs_depth:
            raise ValueError(
                f"depth: this {self.stage!r} checkpoint's model ({self.module.hparams['model'].get('name')}, depth "
                f"encoding {self.encoding!r}) needs a depth image ({'B, ' if batched else ''}H, W) in metres; got None"
            )
        k = None
        if K is not None:
            k = _as_K(K, B)
        elif self.needs_intrinsics:
            raise ValueError(
                f"K: the {self.encoding!r} depth encoding computes surface normals and needs the depth camera's 3x3 "
                f"intrinsics at the {W}x{H} resolution of the frames given; got None"
            )
        return c, d, k, batched

    def resize(self, c: torch.Tensor, d: torch.Tensor | None, k: torch.Tensor | None) -> dict[str, torch.Tensor]:
        """Checked frames resized to the checkpoint's short side, as a batch (see :meth:`prepare`)."""
        B = c.shape[0]
        frames = [resize_inputs(c[i], None if d is None else d[i], None if k is None else k[i], self.short_side)
                  for i in range(B)]
        batch = {key: torch.stack([f[key] for f in frames]) for key in ("color", "depth", "K")}
        if d is None:
            batch.pop("depth")  # an RGB model: nothing to crop
        return batch

    def run(self, batch: dict[str, torch.Tensor]) -> dict[str, np.ndarray]:
        """Poses of a prepared (resized, collated) batch, :meth:`step` in the loop (``sampling.run_batches``):
        ``{"pose": (B, 7)[, "position_std_m": (B,), "orientation_std_deg": (B,)][, "depth_valid_fraction": (B,),
        "depth_fallback": (B,) bool]}`` numpy arrays (float64); the last two for models with a depth input."""
        return run_batches(self.step, [batch], self.device)[0]

    def step(self, batch: dict[str, torch.Tensor]) -> dict[str, np.ndarray]:
        """:meth:`run` of a batch on :attr:`device` in ``torch.inference_mode``: sampling or the backend."""
        fallback = None
        res: dict[str, np.ndarray] = {}
        if self.needs_depth:
            frac = valid_depth_mask(batch["depth"]).flatten(1).float().mean(1).cpu().numpy().astype(np.float64)
            low = frac < self.min_valid_depth
            if self.head != "color":
                if low.any() and (self.head == "depth" or "color" not in self.heads):
                    bad = ", ".join(f"{i} ({100 * frac[i]:.1f}%)" for i in np.flatnonzero(low)[:10])
                    raise ValueError(
                        f"depth: frame(s) {bad} of the batch have a valid depth in less than min_valid_depth="
                        f"{self.min_valid_depth:g} of their pixels, and the {self.head!r} head of this "
                        f"{self.module.hparams['model'].get('name')} model cannot do without it (no colour-only head "
                        "to fall back to); check the depth sensor, or lower min_valid_depth"
                    )
                fallback = low if low.any() else None
            res["depth_valid_fraction"] = frac
            res["depth_fallback"] = low & (self.head != "color")
        if self.samples > 1:
            heads = bayesian_predict(self.module, batch, self.samples, dropout=self.dropout, max_rows=self.max_rows)
            pose, pos_std, ori_std = heads[self.head]
            if fallback is not None:
                rows = torch.from_numpy(fallback).to(pose.device)
                c_pose, c_pos, c_ori = heads["color"]
                pose = torch.where(rows[:, None], c_pose, pose)
                pos_std, ori_std = torch.where(rows, c_pos, pos_std), torch.where(rows, c_ori, ori_std)
            res.update({"pose": pose.cpu().numpy(), "position_std_m": pos_std.cpu().numpy(),
                        "orientation_std_deg": ori_std.cpu().numpy()})
            return res
        inputs = self.module.net_inputs(self.module.preprocess(batch, train=False))
        pose = self.backend(*inputs).cpu()
        if fallback is not None:  # the colour stream's pose for the frames without usable depth (eager)
            rows = torch.from_numpy(np.flatnonzero(fallback))
            color = EagerBackend(self.module, "color")(*(t.index_select(0, rows.to(t.device)) for t in inputs))
            pose = pose.clone()
            pose[rows] = color.cpu().to(pose.dtype)
        res["pose"] = pose.numpy()
        return res

    def predict(self, color: Any, depth: Any = None, K: Any = None) -> Prediction:
        """The camera pose of one frame or a batch: ``color`` uint8 RGB ``(H, W, 3)`` / ``(B, H, W, 3)`` (numpy) or
        ``(3, H, W)`` / ``(B, 3, H, W)`` (torch), ``depth`` metres ``(H, W)`` / ``(B, H, W)``, ``K`` ``(3, 3)`` or
        ``(B, 3, 3)`` pixels (see the module docstring); a :class:`Prediction` (``pose`` ``(7,)`` / ``(B, 7)``)."""
        c, d, k, batched = self.check_inputs(color, depth, K)
        res = self.run(self.resize(c, d, k))
        refined = self.refine(res["pose"], c, d, k) if self.refiner is not None else {}
        pose = refined.get("pose", res["pose"])
        matrix = pose_to_matrix(torch.from_numpy(pose)).numpy()
        extra = {k: res.get(k) for k in ("position_std_m", "orientation_std_deg", "depth_valid_fraction",
                                          "depth_fallback")}
        ref = {k: refined.get(k) for k in ("refined", "network_pose", "fitness", "refine_start", "refine_status")}
        if not batched:  # one frame: scalars (bool for the fallback flag)
            pose, matrix = pose[0], matrix[0]
            extra = {k: None if v is None else (bool if k == "depth_fallback" else float)(v[0]) for k, v in extra.items()}
            if refined:
                ref = {"refined": bool(ref["refined"][0]), "network_pose": ref["network_pose"][0],
                       "fitness": {k: float(v[0]) for k, v in ref["fitness"].items()},
                       "refine_start": ref["refine_start"][0], "refine_status": ref["refine_status"][0]}
        return Prediction(pose=pose, matrix=matrix, head=self.head, **extra, **ref)

    def refine(self, pose: np.ndarray, c, d, k) -> dict:
        """The network's poses ``(B, 7)`` refined against the map (:attr:`refiner`) with the frames' own depth and
        intrinsics at their full resolution (and their colour, for the visual start): ``c`` ``(B, 3, H, W)`` uint8,
        ``d`` ``(B, 1, H, W)`` metres, ``k`` ``(B, 3, 3)``, or sequences of one frame's each (of its own size; a
        ``None`` depth); returns ``{"pose", "refined", "network_pose", "fitness", "refine_start", "refine_status"}``.
        A frame without depth or intrinsics is not refined (``refine_status`` says why)."""
        from reloc.refine.refiner import FITNESS_FIELDS

        out_pose, flags, starts, status = pose.copy(), [], [], []
        fitness = {f: np.full(len(pose), np.nan) for f in FITNESS_FIELDS}
        for i in range(len(pose)):
            if d is None or k is None or d[i] is None:
                flags.append(False), starts.append(""), status.append("no depth or intrinsics given")
                continue
            color = c[i].numpy() if self.refiner.matcher is not None else None
            r = self.refiner.refine(d[i][0].numpy(), k[i].numpy().astype(np.float64), {self.head: pose[i]},
                                    color=color)
            out_pose[i] = r.pose
            flags.append(r.refined), starts.append(r.start), status.append(r.status)
            for f in FITNESS_FIELDS:
                fitness[f][i] = r.fitness.get(f, np.nan)
        return {"pose": out_pose, "refined": np.array(flags, bool), "network_pose": pose, "fitness": fitness,
                "refine_start": starts, "refine_status": status}

    __call__ = predict
