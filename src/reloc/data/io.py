"""Low-level file readers shared by the dataset readers: images, depth, poses, intrinsics.

Every problem with the files on disk raises :class:`DataError` (a ``ValueError``) whose message
names the file and says what was expected. Header checks (:func:`image_info`,
:func:`image_size`, :func:`check_depth_header`) use PIL's lazy open and never decode pixels, so a
reader can validate thousands of frames in well under a second.

Depth conventions: depth PNGs are single-channel 16-bit; both ``0`` and ``65535`` mean "no
measurement" (the tsdf-fusion copy of 7-Scenes stores 0, the original release 65535) and decode to
``0.0``; the stored value is divided by ``scale`` (units per metre: 1000 for 7-Scenes millimetres,
5000 for TUM RGB-D).
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import torch
from PIL import Image, UnidentifiedImageError

from reloc.common.geometry import check_rigid

__all__ = [
    "DataError",
    "DataWarning",
    "DEPTH_MODES",
    "INVALID_DEPTH_VALUES",
    "load_color",
    "load_depth",
    "image_size",
    "image_info",
    "check_depth_header",
    "load_pose_txt",
    "load_intrinsics_txt",
    "parse_number",
    "intrinsics_problem",
]

#: PIL modes of a single-channel 16-bit image ("I" is how some Pillow versions open 16-bit PNGs)
DEPTH_MODES = ("I;16", "I;16L", "I;16B", "I;16N", "I")

#: raw 16-bit depth values that mean "no measurement"
INVALID_DEPTH_VALUES = (0, 65535)


class DataError(ValueError):
    """A dataset file is missing, unreadable or not in the expected format."""


class DataWarning(UserWarning):
    """Frames were skipped while indexing a dataset (INF poses, unmatched TUM timestamps)."""


# ------------------------------------------------------------------------------------ images


def _open(path: Path | str, what: str) -> Image.Image:
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{what} file {path} does not exist")
    try:
        return Image.open(path)
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as e:
        raise DataError(f"{what} file {path} is unreadable (not a valid image: {e})") from e


def _decode(im: Image.Image, path: Path | str, what: str) -> None:
    try:
        im.load()
    except (OSError, SyntaxError, ValueError, EOFError) as e:
        raise DataError(f"{what} file {path} is unreadable or truncated ({e})") from e


def image_info(path: Path | str) -> tuple[tuple[int, int], str]:
    """``((W, H), PIL mode)`` of an image, read from its header without decoding."""
    with _open(path, "image") as im:
        return (int(im.size[0]), int(im.size[1])), im.mode


def image_size(path: Path | str) -> tuple[int, int]:
    """``(W, H)`` of an image, read from its header without decoding."""
    return image_info(path)[0]


def _depth_mode_error(path: Path | str, mode: str) -> DataError:
    return DataError(
        f"depth file {path} has PIL mode {mode!r}, expected a single-channel 16-bit image "
        f"(mode 'I;16', e.g. a 16-bit greyscale PNG); 8-bit or colour depth images are not supported"
    )


def _check_16bit(im: Image.Image, path: Path | str) -> None:
    # mode "I" is 32-bit in general; it only means 16-bit when it comes from a PNG (PNG has no
    # 32-bit greyscale), which is how older Pillow versions open 16-bit PNGs.
    if not (im.mode.startswith("I;16") or (im.mode == "I" and im.format == "PNG")):
        raise _depth_mode_error(path, im.mode)


def check_depth_header(path: Path | str) -> tuple[int, int]:
    """Check from the header that ``path`` is a single-channel 16-bit image; return ``(W, H)``."""
    with _open(path, "depth") as im:
        _check_16bit(im, path)
        return int(im.size[0]), int(im.size[1])


def load_color(path: Path | str) -> np.ndarray:
    """Decode a PNG/JPEG colour image to uint8 ``(3, H, W)`` RGB (grey, palette, RGBA → RGB)."""
    with _open(path, "colour") as im:
        _decode(im, path, "colour")
        if im.mode != "RGB":
            if im.mode.startswith("I"):  # 16/32-bit grey: keep the top 8 bits
                a = np.asarray(im, dtype=np.uint32)
                a = (a >> 8).clip(0, 255).astype(np.uint8) if a.max() > 255 else a.astype(np.uint8)
                im = Image.fromarray(a, mode="L")
            im = im.convert("RGB")
        arr = np.asarray(im, dtype=np.uint8)
    return np.ascontiguousarray(arr.transpose(2, 0, 1))


def load_depth(path: Path | str, scale: float) -> np.ndarray:
    """Decode a 16-bit depth PNG to float32 ``(1, H, W)`` metres; 0 and 65535 → 0.0 (invalid).

    ``scale`` is the number of stored units per metre (1000 for millimetres, 5000 for TUM).
    """
    if not scale > 0:
        raise ValueError(f"depth scale must be positive, got {scale}")
    with _open(path, "depth") as im:
        _check_16bit(im, path)
        _decode(im, path, "depth")
        raw = np.asarray(im)
    if raw.ndim != 2:
        raise _depth_mode_error(path, f"{im.mode} with shape {raw.shape}")
    invalid = (raw <= 0) | (raw >= 65535)
    depth = raw.astype(np.float32) / np.float32(scale)
    depth[invalid] = 0.0
    return depth[None]


# ------------------------------------------------------------------------------- text files

# Visual C++ prints non-finite numbers as 1.#INF, -1.#INF, 1.#QNAN, -1.#IND (7-Scenes was written on
# Windows): accept those spellings next to Python's inf / nan.
_MSVC_INF = re.compile(r"^([+-]?)\d*\.?#INF", re.IGNORECASE)
_MSVC_NAN = re.compile(r"^[+-]?\d*\.?#(QNAN|SNAN|IND|NAN)", re.IGNORECASE)


def parse_number(token: str) -> float:
    """``float(token)``, also accepting Visual C++'s ``1.#INF`` / ``-1.#IND`` spellings."""
    try:
        return float(token)
    except ValueError:
        m = _MSVC_INF.match(token)
        if m:
            return -math.inf if m.group(1) == "-" else math.inf
        if _MSVC_NAN.match(token):
            return math.nan
        raise


def _read_matrix(path: Path | str, rows: int, cols: int, what: str) -> np.ndarray:
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{what} file {path} does not exist")
    try:
        text = path.read_text(encoding="utf-8-sig", errors="replace")
    except OSError as e:
        raise DataError(f"{what} file {path} is unreadable ({e})") from e
    lines = [ln.split() for ln in text.splitlines() if ln.split()]  # tolerate blank (e.g. trailing) lines
    if len(lines) != rows or any(len(ln) != cols for ln in lines):
        raise DataError(
            f"{what} file {path}: expected {rows} lines of {cols} numbers ({rows * cols} in all), "
            f"got {len(lines)} non-blank line(s) with {sum(map(len, lines))} value(s)"
        )
    try:
        values = [[parse_number(t) for t in ln] for ln in lines]
    except ValueError as e:
        raise DataError(f"{what} file {path}: not a number ({e})") from e
    return np.asarray(values, dtype=np.float64)


def load_pose_txt(path: Path | str) -> np.ndarray:
    """Read a 7-Scenes ``frame-XXXXXX.pose.txt``: a 4x4 camera-to-world matrix, float64.

    A matrix with INF/NaN entries is returned as is (7-Scenes marks lost tracking that way;
    readers skip such frames and report them). A finite matrix that is not a rigid transform
    raises :class:`DataError`.
    """
    T = _read_matrix(path, 4, 4, "pose")
    if np.isfinite(T).all():
        problem = check_rigid(torch.from_numpy(T))
        if problem is not None:
            raise DataError(f"pose file {path} is not a rigid 4x4 camera-to-world transform: {problem}")
    return T


def load_intrinsics_txt(path: Path | str) -> np.ndarray:
    """Read a tsdf-fusion ``camera-intrinsics.txt`` (3 lines of 3 numbers) as a (3, 3) float64 K."""
    K = _read_matrix(path, 3, 3, "intrinsics")
    problem = intrinsics_problem(K)
    if problem is not None:
        raise DataError(f"intrinsics file {path}: {problem}")
    return K


def intrinsics_problem(K: np.ndarray) -> str | None:
    """``None`` if ``K`` is a plausible pinhole matrix ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]``."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        return f"expected a 3x3 matrix, got shape {K.shape}"
    if not np.isfinite(K).all():
        return "matrix contains INF or NaN"
    if np.abs(K[2] - [0, 0, 1]).max() > 1e-6 or abs(K[1, 0]) > 1e-9:
        return f"expected [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], got {K.tolist()}"
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        return f"focal lengths must be positive, got fx={K[0, 0]}, fy={K[1, 1]}"
    return None
