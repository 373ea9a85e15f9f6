"""The PoseNet text reader (``dataset_train.txt`` / ``dataset_test.txt``: Cambridge Landmarks and the like)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch

from reloc.common.geometry import canonical_quaternion
from reloc.data.io import DataError, image_info, parse_number
from reloc.data.readers.common import CAMBRIDGE_FOCAL, CAMBRIDGE_SIZE, SizeCheck, _as_K, _check_root
from reloc.data.schema import Frame, FrameDataset


class PoseNetText(FrameDataset):
    """PoseNet / Cambridge Landmarks text files: ``dataset_train.txt``, ``dataset_test.txt``.

    Three header lines, then one line per image: ``image x y z w p q r`` (image path relative to
    ``root``). Convention (Cambridge Landmarks, exported from VisualSFM's NVM reconstruction):
    ``(x, y, z)`` is the camera **centre** in world coordinates and ``(w, p, q, r)`` the quaternion
    (w, x, y, z order) of the **world-to-camera** rotation ``R_wc``. We convert to our
    camera-to-world pose: position = ``(x, y, z)`` and rotation ``R_cw = R_wcᵀ``, i.e. the conjugate
    quaternion ``(w, -p, -q, -r)``, normalised onto ``qw >= 0``. (Sanity check on ShopFacade: read
    this way, the camera's y axis points down the world's z axis, with the camera centre ~1.8 m
    above the ground; read as camera-to-world the cameras would stand upside down.)

    RGB only: ``has_depth = False``, samples carry all-zero depth, and
    :meth:`~reloc.data.schema.FrameDataset.require_depth` raises a clear error for depth models.
    ``K`` is ``intrinsics=`` (3x3, as is) or the default f = 744.375 px at 852x480 scaled to the
    image width, principal point at the image centre.

    ``split`` is ``train``, ``test`` or ``all`` (both files). The sequence of a frame is the first
    folder of its image path (``seq1``), or the root folder's name for images directly in root.
    """

    has_depth = False
    SPLITS = ("train", "test", "all")

    def __init__(self, root: str | os.PathLike, split: str = "train", intrinsics=None):
        root = _check_root(root, "PoseNet")
        if split not in self.SPLITS:
            raise ValueError(f"PoseNet split must be one of {self.SPLITS}, got {split!r}")
        self.root, self.split = root, split
        K_user = _as_K(intrinsics, "PoseNetText") if intrinsics is not None else None
        splits = ("train", "test") if split == "all" else (split,)

        rows: list[tuple[Path, str, np.ndarray]] = []
        for s in splits:
            rows += self._read_file(root / f"dataset_{s}.txt", root)

        checks: dict[str, SizeCheck] = {}
        frames = []
        for img, seq, vec in rows:
            size, _ = image_info(img)
            checks.setdefault(seq, SizeCheck(f"sequence {seq!r}"))(img, size, "colour")
            if K_user is not None:
                K = K_user
            else:
                f = CAMBRIDGE_FOCAL * size[0] / CAMBRIDGE_SIZE[0]
                K = np.array([[f, 0, size[0] / 2], [0, f, size[1] / 2], [0, 0, 1]], dtype=np.float64)
            q_cw = vec[3:] * np.array([1.0, -1.0, -1.0, -1.0])  # conjugate: world-to-camera → camera-to-world
            q_cw = canonical_quaternion(torch.from_numpy(q_cw)).numpy()
            frames.append(
                Frame(color_path=img, depth_path=None, pose=np.concatenate([vec[:3], q_cw]), K=K, sequence=seq,
                      condition="normal", extra={"image": img.relative_to(root).as_posix()})
            )
        super().__init__(frames, name=root.name)

    @staticmethod
    def _read_file(path: Path, root: Path) -> list[tuple[Path, str, np.ndarray]]:
        if not path.is_file():
            raise DataError(f"PoseNet split file {path} does not exist (expected dataset_train.txt / dataset_test.txt)")
        lines = path.read_text(encoding="utf-8-sig", errors="replace").splitlines()
        out = []
        for lineno, line in enumerate(lines[3:], 4):
            text = line.strip()
            if not text:
                continue
            fields = text.split()
            if len(fields) != 8:
                raise DataError(
                    f"PoseNet file {path}, line {lineno}: expected 'image x y z w p q r' (8 fields), "
                    f"got {len(fields)}: {text!r}"
                )
            try:
                vec = np.array([parse_number(v) for v in fields[1:]], dtype=np.float64)
            except ValueError as e:
                raise DataError(f"PoseNet file {path}, line {lineno}: not a number ({e})") from e
            if not np.isfinite(vec).all():
                raise DataError(f"PoseNet file {path}, line {lineno}: pose contains INF/NaN: {text!r}")
            norm = np.linalg.norm(vec[3:])
            if abs(norm - 1) > 1e-2:
                raise DataError(
                    f"PoseNet file {path}, line {lineno}: quaternion (w p q r) has norm {norm:.4f}, "
                    "expected a unit quaternion"
                )
            img = root / fields[0]
            if not img.is_file():
                raise DataError(f"PoseNet file {path}, line {lineno}: image {img} does not exist")
            parts = Path(fields[0]).parts
            seq = parts[0] if len(parts) > 1 else root.name
            out.append((img, seq, vec))
        if not out:
            raise DataError(f"PoseNet file {path} lists no images (after its 3 header lines)")
        return out
