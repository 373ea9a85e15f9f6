"""The Microsoft 7-Scenes reader (and its tsdf-fusion flat copy), and its frame listing that runs without poses
(:func:`seven_scenes_sequences`, :func:`list_seven_scenes_frames` with ``poses=False``, :func:`seven_scenes_intrinsics`:
how ``reloc.predict`` lists a folder)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch

from reloc.common.geometry import matrix_to_pose
from reloc.data.io import DataError, load_intrinsics_txt, load_pose_txt
from reloc.data.readers.common import (SEVEN_SCENES_DEPTH_K, SEVEN_SCENES_SIZE, SizeCheck, _COLOR_EXTS, _FRAME_FILE,
                                       _SEQ_DIR, _SPLIT_LINE, _as_K, _check_root, _read_condition, _warn_skipped,
                                       scale_intrinsics)
from reloc.data.schema import Frame, FrameDataset


def seven_scenes_sequences(root: Path) -> dict[int, Path]:
    """The ``seq-XX`` folders of a 7-Scenes scene folder by sequence number (empty for a sequence folder)."""
    dirs: dict[int, Path] = {}
    for e in os.scandir(root):
        m = _SEQ_DIR.match(e.name)
        if m and e.is_dir():
            n = int(m.group(1))
            if n in dirs:
                raise DataError(f"7-Scenes {root}: folders {dirs[n].name} and {e.name} are both sequence {n}")
            dirs[n] = Path(e.path)
    return dirs


#: the files of a frame besides its colour image: kind -> (name suffix, what it must hold)
_FRAME_PARTS = {"depth": ("depth.png", "a 16-bit PNG in millimetres"), "pose": ("pose.txt", "a 4x4 camera-to-world matrix")}


def list_seven_scenes_frames(folder: Path, depth: bool = True, poses: bool = True,
                             depth_hint: str = "") -> list[tuple[int, Path, Path | None, Path | None]]:
    """``(frame number, colour, depth, pose)`` of every frame of a 7-Scenes sequence folder, by frame number.

    The files are ``frame-XXXXXX.color.png`` (or ``.color.jpg``), ``.depth.png`` and ``.pose.txt``. With
    ``depth=False`` / ``poses=False`` those files are neither required nor returned (``None``): ``reloc.predict``
    reads no poses, and an RGB-only model no depth. Raises :class:`DataError` for a folder without colour
    frames, a frame with two colour files, a frame without a required depth or pose file (``depth_hint`` is
    added to the error for a depth file) and a required depth or pose file without a colour image.
    """
    files: dict[str, dict[int, Path]] = {"color": {}, "depth": {}, "pose": {}}
    for e in os.scandir(folder):
        m = _FRAME_FILE.match(e.name)
        if not m:
            continue
        num, kind, ext = int(m.group(1)), m.group(2), m.group(3).lower()
        p = Path(e.path)
        if kind == "color" and ext in _COLOR_EXTS:
            if num in files["color"]:
                raise DataError(f"frame {num} of {folder} has two colour files: {files['color'][num].name} and {p.name}")
            files["color"][num] = p
        elif (kind, ext) in (("depth", "png"), ("pose", "txt")):
            files[kind][num] = p
    color = files["color"]
    if not color:
        raise DataError(f"7-Scenes sequence folder {folder} contains no frame-XXXXXX.color.png (or .color.jpg) files")
    for kind in [k for k, wanted in (("depth", depth), ("pose", poses)) if wanted]:
        suffix, what = _FRAME_PARTS[kind]
        missing = sorted(set(color) - set(files[kind]))
        if missing:
            c = color[missing[0]]
            raise DataError(f"frame {c} has no {kind} file: expected {folder / (c.name.split('.')[0] + '.' + suffix)} "
                            f"({what})" + (depth_hint if kind == "depth" else ""))
        orphans = sorted(set(files[kind]) - set(color))
        if orphans:
            p = files[kind][orphans[0]]
            raise DataError(
                f"{kind} file {p} has no colour image (expected {folder / (p.name.split('.')[0] + '.color.png')} or "
                f".color.jpg)" + (f"; {len(orphans) - 1} more such file(s) in {folder.name}" if len(orphans) > 1 else "")
            )
    return [(n, color[n], files["depth"].get(n) if depth else None, files["pose"].get(n) if poses else None)
            for n in sorted(color)]


def seven_scenes_intrinsics(folder: Path, size: tuple[int, int], scene: Path | None = None) -> np.ndarray:
    """``K`` of the 7-Scenes sequence ``folder`` whose images are ``size = (W, H)``: its ``camera-intrinsics.txt``, else
    the scene folder's (``scene``), both as is, else the depth camera's f = 585, c = (320, 240) at 640x480 scaled to
    ``size``."""
    for where in (folder, scene):
        if where is not None and (where / "camera-intrinsics.txt").is_file():
            return load_intrinsics_txt(where / "camera-intrinsics.txt")
    return scale_intrinsics(SEVEN_SCENES_DEPTH_K, SEVEN_SCENES_SIZE, size)


class SevenScenes(FrameDataset):
    """One Microsoft 7-Scenes scene (e.g. ``chess/``), or a flat folder of 7-Scenes frames.

    Scene layout (the official release)::

        <scene>/TrainSplit.txt, TestSplit.txt     lines "sequence1" → seq-01 ('#' comments, blank lines ok)
        <scene>/seq-XX/frame-XXXXXX.color.png     (or .color.jpg) 8-bit colour
        <scene>/seq-XX/frame-XXXXXX.depth.png     uint16 millimetres, 0 and 65535 = invalid
        <scene>/seq-XX/frame-XXXXXX.pose.txt      4x4 camera-to-world, metres

    Extensions, written by reloc's rendered benchmark and optional everywhere:

    - ``<scene>/ValSplit.txt`` (same format) for ``split="val"``;
    - ``camera-intrinsics.txt`` (3 lines of 3 numbers, at the stored resolution) in the scene
      folder, or in a ``seq-XX`` folder to override the scene's for that sequence;
    - ``seq-XX/condition.txt``: one word (``normal``, ``night``, ``fast``, ``dynamic``, ...); default
      ``normal``.

    Flat layout (how tsdf-fusion redistributes 7-Scenes frames): ``frame-XXXXXX.*`` files and a
    ``camera-intrinsics.txt`` directly in ``root``. It has no split files, so only
    ``split="all"`` applies; the sequence name is the folder name of ``root`` (a
    ``condition.txt`` in ``root`` is honoured too).

    ``split="all"`` of a scene reads every ``seq-XX`` folder.

    Intrinsics: ``K`` is the **depth** camera's. 7-Scenes depth is *not* registered to colour: the
    colour camera has a focal length of about 525 px and a small offset, so colour pixels do not
    line up exactly with depth pixels. ``K`` is, in order of precedence, ``intrinsics=`` (3x3, as
    is), the sequence's or scene's ``camera-intrinsics.txt`` (as is), else f = 585, c = (320, 240)
    at 640x480 scaled to the stored depth size.

    Frames whose pose contains INF/NaN (7-Scenes' lost-tracking marker) are skipped and reported
    in one :class:`DataWarning`; ``self.skipped`` maps sequence → count. Frames are ordered by
    sequence number, then frame number.
    """

    SPLIT_FILES = {"train": "TrainSplit.txt", "test": "TestSplit.txt", "val": "ValSplit.txt"}
    SPLITS = ("train", "test", "val", "all")

    def __init__(self, root: str | os.PathLike, split: str = "train", intrinsics=None):
        root = _check_root(root, "7-Scenes")
        if split not in self.SPLITS:
            raise ValueError(f"7-Scenes split must be one of {self.SPLITS}, got {split!r}")
        self.root, self.split = root, split
        K_user = _as_K(intrinsics, "SevenScenes") if intrinsics is not None else None

        seq_dirs = seven_scenes_sequences(root)
        if seq_dirs:
            self.layout = "scene"
            if split == "all":
                chosen = sorted(seq_dirs.items())
            else:
                chosen = [(n, seq_dirs[n]) for n in self._read_split(root, split, seq_dirs)]
            folders = [(d.name, d) for _, d in chosen]
        elif any(_FRAME_FILE.match(e.name) for e in os.scandir(root)):
            self.layout = "flat"
            if split != "all":
                raise DataError(
                    f"7-Scenes folder {root} is a flat folder of frame-XXXXXX.* files without seq-XX folders "
                    f"or split files (TrainSplit.txt/TestSplit.txt), so split={split!r} cannot be resolved; "
                    "use split='all'"
                )
            folders = [(root.name, root)]
        else:
            raise DataError(
                f"7-Scenes root {root} contains neither seq-XX sequence folders nor frame-XXXXXX.color.png "
                "files; expected a 7-Scenes scene folder (e.g. chess/) or a flat tsdf-fusion frame folder"
            )

        frames_meta: list[tuple] = []
        matrices: list[np.ndarray] = []
        self.skipped: dict[str, int] = {}
        for seq, folder in folders:
            condition = _read_condition(folder)
            check = SizeCheck(f"sequence {seq!r}")
            seq_meta = []
            for num, color, depth, pose in list_seven_scenes_frames(folder):
                check.files(color, depth)
                T = load_pose_txt(pose)
                if not np.isfinite(T).all():
                    self.skipped[seq] = self.skipped.get(seq, 0) + 1
                    continue
                matrices.append(T)
                seq_meta.append((color, depth, seq, condition, num))
            K = K_user if K_user is not None else seven_scenes_intrinsics(folder, check.size, root)
            frames_meta += [(*m, K) for m in seq_meta]  # one K per sequence, shared by its frames

        if self.skipped:
            n = sum(self.skipped.values())
            detail = ", ".join(f"{s}: {c}" for s, c in self.skipped.items())
            _warn_skipped(
                f"7-Scenes {root}: skipped {n} frame(s) whose pose contains INF/NaN (lost tracking) ({detail})"
            )
        if not frames_meta:
            raise DataError(f"7-Scenes {root} (split {split!r}): no frame with a valid pose")

        poses = matrix_to_pose(torch.from_numpy(np.stack(matrices))).numpy()
        frames = [
            Frame(color_path=color, depth_path=depth, pose=p, K=K, sequence=seq, condition=cond, depth_scale=1000.0,
                  extra={"frame": num})
            for (color, depth, seq, cond, num, K), p in zip(frames_meta, poses)
        ]
        super().__init__(frames, name=root.name)

    def _read_split(self, root: Path, split: str, seq_dirs: dict[int, Path]) -> list[int]:
        path = root / self.SPLIT_FILES[split]
        if not path.is_file():
            extra = " (ValSplit.txt is reloc's extension written by the rendered benchmark)" if split == "val" else ""
            raise DataError(f"7-Scenes split {split!r} needs the split file {path}, which does not exist{extra}")
        nums: list[int] = []
        for lineno, line in enumerate(path.read_text(encoding="utf-8-sig", errors="replace").splitlines(), 1):
            text = line.split("#", 1)[0].strip()
            if not text:
                continue
            m = _SPLIT_LINE.match(text)
            if not m:
                raise DataError(
                    f"split file {path}, line {lineno}: expected 'sequenceN' (e.g. 'sequence1' for seq-01), "
                    f"got {line.strip()!r}"
                )
            n = int(m.group(1))
            if n not in seq_dirs:
                raise DataError(
                    f"split file {path}, line {lineno}: names {text!r}, but the sequence folder "
                    f"{root / f'seq-{n:02d}'} does not exist"
                )
            if n not in nums:
                nums.append(n)
        if not nums:
            raise DataError(f"split file {path} names no sequence (expected lines like 'sequence1')")
        return sorted(nums)
