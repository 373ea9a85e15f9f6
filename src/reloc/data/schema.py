"""The one sample schema every reader returns, and the frame record readers are built from.

A reader is a ``FrameDataset``: it parses its dataset's index files into a list of ``Frame``
records (paths, ground truth, intrinsics, sequence, condition) and validates them; decoding
happens in ``__getitem__`` (or once, in the cache, see ``reloc.data.cache``).

Sample (a dict):

- ``color``: uint8 ``(3, H, W)``
- ``depth``: float32 ``(1, H, W)``, metres, ``0`` = invalid (all zeros when the dataset has no depth)
- ``pose``: float32 ``(7,)`` = ``(x, y, z, qw, qx, qy, qz)``, camera-to-world, ``qw >= 0``
- ``K``: float32 ``(3, 3)``, intrinsics of the depth camera at this ``(H, W)``
- ``path``: str, the colour file
- ``sequence``: str, the sequence the frame belongs to (e.g. ``seq-01``)
- ``condition``: str, ``normal`` unless the dataset says otherwise (``night``, ``fast``, ``dynamic``)
- ``index``: int, the frame's position in its dataset (DDP validation drops the frames its sampler repeats by it)
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

SAMPLE_KEYS = ("color", "depth", "pose", "K", "path", "sequence", "condition", "index")


@dataclass(frozen=True)
class Frame:
    """One RGB-D frame on disk with its ground truth."""

    color_path: Path
    depth_path: Path | None  # None for RGB-only datasets
    pose: np.ndarray  # (7,) float64, (x, y, z, qw, qx, qy, qz), camera-to-world
    K: np.ndarray  # (3, 3) float64, depth-camera intrinsics at the stored resolution
    sequence: str
    condition: str = "normal"
    depth_scale: float = 1000.0  # stored depth units per metre (7-Scenes mm: 1000, TUM: 5000)
    extra: dict = field(default_factory=dict, compare=False)


class FrameDataset(Dataset):
    """Base class of the readers: a list of ``Frame`` records, decoded on access."""

    #: whether the dataset provides depth images (PoseNet/Cambridge text files do not)
    has_depth: bool = True

    def __init__(self, frames: list[Frame], name: str):
        self.frames = frames
        self.name = name

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, i: int) -> dict:
        from reloc.data.io import load_color, load_depth

        f = self.frames[i]
        color = load_color(f.color_path)
        if f.depth_path is not None:
            depth = load_depth(f.depth_path, scale=f.depth_scale)
        else:
            depth = np.zeros((1, *color.shape[1:]), np.float32)
        s = make_sample(color, depth, f)
        s["index"] = i
        return s

    @property
    def conditions(self) -> list[str]:
        return sorted({f.condition for f in self.frames})

    def require_depth(self, who: str) -> None:
        """Raise a clear error when a depth-using model is asked to use an RGB-only dataset."""
        if not self.has_depth:
            raise ValueError(
                f"{who} needs depth images, but dataset {self.name!r} ({type(self).__name__}) has none "
                "(PoseNet/Cambridge text files are RGB only); use an RGB-only model such as model=posenet_rgb"
            )


def make_sample(color: np.ndarray, depth: np.ndarray, f: Frame) -> dict:
    return {
        "color": torch.from_numpy(np.ascontiguousarray(color)),
        "depth": torch.from_numpy(np.ascontiguousarray(depth, dtype=np.float32)),
        "pose": torch.from_numpy(np.asarray(f.pose, np.float32)),
        "K": torch.from_numpy(np.asarray(f.K, np.float32)),
        "path": str(f.color_path),
        "sequence": f.sequence,
        "condition": f.condition,
    }
