"""What the dataset readers share: the built-in cameras, intrinsics scaling, root and condition checks, the image
size check and the format detection of a folder.

Intrinsics: a ``K`` given explicitly (``intrinsics=`` as a 3x3 matrix) or read from a file is taken to be at the
resolution of the stored images, as is. Built-in defaults (7-Scenes depth camera, TUM presets, the Cambridge
default) are defined at a reference resolution and scaled to the stored image size with :func:`scale_intrinsics`
(``fx·W/W0``, ``(cx + ½)·W/W0 − ½``, same for y).
"""

from __future__ import annotations

import os
import re
import warnings
from pathlib import Path

import numpy as np
import torch

from reloc.data.transforms import scale_intrinsics as _scale_K
from reloc.data.io import DataError, DataWarning, check_depth_header, image_info, intrinsics_problem

#: 7-Scenes depth camera (Kinect v1 IR): f = 585, c = (320, 240), at 640x480
SEVEN_SCENES_DEPTH_K = np.array([[585.0, 0.0, 320.0], [0.0, 585.0, 240.0], [0.0, 0.0, 1.0]])
SEVEN_SCENES_SIZE = (640, 480)

#: TUM RGB-D colour cameras (fx, fy, cx, cy) at 640x480, from the TUM benchmark's camera page
TUM_INTRINSICS = {
    "freiburg1": (517.3, 516.5, 318.6, 255.3),
    "freiburg2": (520.9, 521.0, 325.1, 249.7),
    "freiburg3": (535.4, 539.2, 320.1, 247.6),
}
TUM_SIZE = (640, 480)

#: default PoseNet/Cambridge focal length: 744.375 px at 852x480 (DSAC/LessMore's Cambridge config;
#: the true focal length varies slightly per image), principal point at the image centre
CAMBRIDGE_FOCAL = 744.375
CAMBRIDGE_SIZE = (852, 480)

_SEQ_DIR = re.compile(r"^seq-(\d+)$")
_SPLIT_LINE = re.compile(r"^sequence(\d+)$")
_FRAME_FILE = re.compile(r"^frame-(\d+)\.(color|depth|pose)\.([A-Za-z]+)$")
_COLOR_EXTS = ("png", "jpg", "jpeg")
_CONDITION = re.compile(r"^[A-Za-z0-9_\-]+$")


def scale_intrinsics(K: np.ndarray, from_size: tuple[int, int], to_size: tuple[int, int]) -> np.ndarray:
    """A 3x3 ``K`` defined for images of ``from_size = (W0, H0)``, for images of ``to_size = (W, H)``: the one
    convention of :func:`reloc.data.transforms.scale_intrinsics` (pixel centres on the half-pixel grid)."""
    sx, sy = to_size[0] / from_size[0], to_size[1] / from_size[1]
    return _scale_K(torch.as_tensor(np.asarray(K, dtype=np.float64)), sx, sy).numpy()


def detect_kind(root: Path) -> str | None:
    """``"tum"`` for a TUM RGB-D sequence folder (it has an ``rgb.txt``), ``"7scenes"`` for a 7-Scenes sequence or
    scene folder (``frame-XXXXXX.*`` files or ``seq-XX`` folders), else ``None``."""
    names = [e.name for e in os.scandir(root)]
    if "rgb.txt" in names:
        return "tum"
    return "7scenes" if any(_FRAME_FILE.match(n) or _SEQ_DIR.match(n) for n in names) else None


def _check_root(root: str | os.PathLike, what: str) -> Path:
    root = Path(root).expanduser()
    if not root.exists():
        raise DataError(f"{what} root folder {root} does not exist")
    if not root.is_dir():
        raise DataError(f"{what} root {root} is not a folder")
    return root


def _as_K(intrinsics, who: str) -> np.ndarray:
    K = np.asarray(intrinsics, dtype=np.float64)
    problem = intrinsics_problem(K)
    if problem is not None:
        raise ValueError(f"{who}: intrinsics= must be a 3x3 pinhole matrix: {problem}")
    return K


def _read_condition(folder: Path) -> str:
    """The optional ``condition.txt`` of a sequence folder: one word (default ``normal``)."""
    path = folder / "condition.txt"
    if not path.is_file():
        return "normal"
    words = path.read_text(encoding="utf-8-sig", errors="replace").split()
    if len(words) != 1 or not _CONDITION.match(words[0]):
        raise DataError(
            f"condition file {path}: expected one word such as 'normal', 'night', 'fast' or 'dynamic', "
            f"got {' '.join(words)!r}"
        )
    return words[0]


def _warn_skipped(msg: str) -> None:
    warnings.warn(msg, DataWarning, stacklevel=3)


def _fmt_size(s: tuple[int, int]) -> str:
    return f"{s[0]}x{s[1]}"


class SizeCheck:
    """The one image size every colour and depth image of ``scope`` (a sequence; for ``reloc.predict`` the
    whole input, which is batched) must have: ``check(path, (W, H), "colour" | "depth")``."""

    def __init__(self, scope: str):
        self.scope = scope
        self.size: tuple[int, int] | None = None
        self.first: Path | None = None

    def __call__(self, path: Path, size: tuple[int, int], kind: str) -> None:
        if self.size is None:
            self.size, self.first = size, path
        elif size != self.size:
            raise DataError(
                f"{kind} file {path} is {_fmt_size(size)} (WxH), expected {_fmt_size(self.size)} like the "
                f"rest of {self.scope} (e.g. {self.first}); colour and depth images of {self.scope} must all "
                "have the same size"
            )

    def files(self, color: Path, depth: Path | None = None) -> None:
        """Check a colour image (and its depth image, a 16-bit PNG) from their headers."""
        self(color, image_info(color)[0], "colour")
        if depth is not None:
            self(depth, check_depth_header(depth), "depth")
