"""Dataset readers: Microsoft 7-Scenes (and its tsdf-fusion flat copy), TUM RGB-D, PoseNet text files.

Every reader is a :class:`~reloc.data.schema.FrameDataset`: ``__init__`` parses the index files into
``self.frames`` and validates everything that can be checked cheaply (files exist, image sizes and
depth modes from the image headers, pose files are rigid 4x4 transforms, split files are well
formed); pixels are decoded only in ``__getitem__``. Bad input raises
:class:`~reloc.data.io.DataError` naming the file and what was expected. Nothing is skipped
silently: frames with INF/NaN poses (7-Scenes) and TUM colour frames without a depth or
ground-truth match are dropped and reported in one :class:`~reloc.data.io.DataWarning`, and
counted in ``self.skipped``.

The readers find their frames with public functions that also run without ground truth, which is how
``reloc.predict`` lists a folder to relocalize: :func:`detect_kind`, :func:`seven_scenes_sequences` and
:func:`list_seven_scenes_frames` (``poses=False``) with :func:`seven_scenes_intrinsics`, and
:func:`list_tum_frames` (``groundtruth=False``) with :func:`tum_intrinsics`.

Intrinsics: a ``K`` given explicitly (``intrinsics=`` as a 3x3 matrix) or read from a file is
taken to be at the resolution of the stored images, as is. Built-in defaults (7-Scenes depth
camera, TUM presets, the Cambridge default) are defined at a reference resolution and scaled to
the stored image size with :func:`scale_intrinsics` (``fx·W/W0``, ``(cx + ½)·W/W0 − ½``, same for y).
"""

from __future__ import annotations

import os
import re
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
from reloc.data.transforms import scale_intrinsics as _scale_K

from reloc.data.io import (
    DataError,
    DataWarning,
    check_depth_header,
    image_info,
    intrinsics_problem,
    load_intrinsics_txt,
    load_pose_txt,
    parse_number,
)
from reloc.data.schema import Frame, FrameDataset
from reloc.common.geometry import canonical_quaternion, matrix_to_pose

__all__ = [
    "SEVEN_SCENES_DEPTH_K",
    "SEVEN_SCENES_SIZE",
    "TUM_INTRINSICS",
    "TUM_SIZE",
    "CAMBRIDGE_FOCAL",
    "CAMBRIDGE_SIZE",
    "scale_intrinsics",
    "detect_kind",
    "SizeCheck",
    "seven_scenes_sequences",
    "list_seven_scenes_frames",
    "seven_scenes_intrinsics",
    "SevenScenes",
    "TUMFrame",
    "list_tum_frames",
    "tum_intrinsics",
    "TUMRGBD",
    "TUM_TIME_BLOCKS",
    "resolve_time_blocks",
    "time_block_splits",
    "hold_out_blocks",
    "PoseNetText",
    "concat_datasets",
    "build_dataset",
    "DATASET_KINDS",
]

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


# ----------------------------------------------------------------------------------- helpers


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


# ---------------------------------------------------------------------------------- 7-Scenes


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
            Frame(
                color_path=color,
                depth_path=depth,
                pose=p,
                K=K,
                sequence=seq,
                condition=cond,
                depth_scale=1000.0,
                extra={"frame": num},
            )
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


# ------------------------------------------------------------------------------------- TUM


def _read_tum_list(path: Path, ncols: int, what: str) -> tuple[np.ndarray, list[list[str]]]:
    """Parse a TUM list file (``#`` comments): timestamps (float64) and the remaining fields."""
    if not path.is_file():
        raise DataError(f"TUM {what} file {path} does not exist")
    stamps: list[float] = []
    rows: list[list[str]] = []
    for lineno, line in enumerate(path.read_text(encoding="utf-8-sig", errors="replace").splitlines(), 1):
        text = line.strip()
        if not text or text.startswith("#"):
            continue
        fields = text.split()
        if len(fields) != ncols:
            raise DataError(
                f"TUM {what} file {path}, line {lineno}: expected {ncols} fields "
                f"({_TUM_FORMATS[what]}), got {len(fields)}: {text!r}"
            )
        try:
            t = float(fields[0])
        except ValueError:
            raise DataError(f"TUM {what} file {path}, line {lineno}: timestamp {fields[0]!r} is not a number") from None
        stamps.append(t)
        rows.append(fields[1:])
    if not stamps:
        raise DataError(f"TUM {what} file {path} has no entries")
    return np.asarray(stamps, dtype=np.float64), rows


_TUM_FORMATS = {
    "rgb": "timestamp filename",
    "depth": "timestamp filename",
    "groundtruth": "timestamp tx ty tz qx qy qz qw",
}


def associate_one_to_one(a: np.ndarray, b: np.ndarray, max_dt: float) -> dict[int, int]:
    """Match timestamps ``a`` to ``b`` one-to-one, greedily by smallest ``|a_i - b_j| <= max_dt``.

    The rule of TUM's ``associate.py``: all candidate pairs within ``max_dt`` are sorted by time
    difference and accepted unless either side is already matched. Returns ``{i: j}``.
    """
    order = np.argsort(b, kind="stable")
    bs = b[order]
    lo = np.searchsorted(bs, a - max_dt, side="left")
    hi = np.searchsorted(bs, a + max_dt, side="right")
    cand = []
    for i in range(len(a)):
        for k in range(lo[i], hi[i]):
            d = abs(bs[k] - a[i])
            if d <= max_dt:
                cand.append((d, i, int(order[k])))
    cand.sort()
    used_a: dict[int, int] = {}
    used_b: set[int] = set()
    for _, i, j in cand:
        if i not in used_a and j not in used_b:
            used_a[i] = j
            used_b.add(j)
    return used_a


def associate_nearest(a: np.ndarray, b: np.ndarray, max_dt: float) -> np.ndarray:
    """Index of the nearest ``b`` for every ``a`` (``-1`` where none is within ``max_dt``)."""
    order = np.argsort(b, kind="stable")
    bs = b[order]
    k = np.searchsorted(bs, a)
    left = np.clip(k - 1, 0, len(bs) - 1)
    right = np.clip(k, 0, len(bs) - 1)
    dl = np.abs(a - bs[left])
    dr = np.abs(bs[right] - a)
    best = np.where(dr < dl, right, left)
    dist = np.minimum(dl, dr)
    return np.where(dist <= max_dt, order[best], -1)


class TUMFrame(NamedTuple):
    """A colour frame of a TUM RGB-D sequence with its matches (``None`` for a file that was not read)."""

    timestamp: float
    color: Path
    depth_timestamp: float | None = None
    depth: Path | None = None
    pose_timestamp: float | None = None
    pose: np.ndarray | None = None  # (7,) float64: groundtruth.txt's tx ty tz qx qy qz qw


def list_tum_frames(root: Path, max_dt: float = 0.02, depth: bool = True,
                    groundtruth: bool = True) -> tuple[list[TUMFrame], dict[str, int]]:
    """The colour frames (``rgb.txt``) of the TUM RGB-D sequence folder ``root`` in time order, with their matches.

    Each colour frame is matched to a depth image of ``depth.txt`` one-to-one (:func:`associate_one_to_one`)
    and to the nearest line of ``groundtruth.txt`` (:func:`associate_nearest`), both within ``max_dt``
    seconds; ``depth=False`` / ``groundtruth=False`` do not read that file (``reloc.predict`` needs no ground
    truth, an RGB-only model no depth). Colour frames without a match are dropped and reported in one
    :class:`DataWarning`; returns the frames and ``{"no_depth": n, "no_groundtruth": m}`` (the dropped
    counts). Raises :class:`DataError` for a bad list file and when no frame is left.
    """
    if not max_dt > 0:
        raise ValueError(f"max_dt must be positive, got {max_dt}")
    t_rgb, rgb_rows = _read_tum_list(root / "rgb.txt", 2, "rgb")
    if depth:
        t_depth, depth_rows = _read_tum_list(root / "depth.txt", 2, "depth")
        depth_of = associate_one_to_one(t_rgb, t_depth, max_dt)
    if groundtruth:
        gt_path = root / "groundtruth.txt"
        t_gt, gt_rows = _read_tum_list(gt_path, 8, "groundtruth")
        try:
            gt = np.array([[parse_number(v) for v in r] for r in gt_rows], dtype=np.float64)
        except ValueError as e:
            raise DataError(f"TUM groundtruth file {gt_path}: not a number ({e})") from e
        gt_of = associate_nearest(t_rgb, t_gt, max_dt)
    frames: list[TUMFrame] = []
    skipped = {"no_depth": 0, "no_groundtruth": 0}
    for i in map(int, np.argsort(t_rgb, kind="stable")):
        f = TUMFrame(float(t_rgb[i]), root / rgb_rows[i][0])
        if depth and i not in depth_of:
            skipped["no_depth"] += 1
        elif groundtruth and gt_of[i] < 0:
            skipped["no_groundtruth"] += 1
        else:
            if depth:
                f = f._replace(depth_timestamp=float(t_depth[depth_of[i]]), depth=root / depth_rows[depth_of[i]][0])
            if groundtruth:
                f = f._replace(pose_timestamp=float(t_gt[gt_of[i]]), pose=gt[gt_of[i]])
            frames.append(f)
    if len(frames) < len(t_rgb):
        why = [f"{skipped['no_depth']} without a depth image"] * depth
        why += [f"{skipped['no_groundtruth']} without ground truth"] * groundtruth
        _warn_skipped(f"TUM RGB-D {root}: dropped {len(t_rgb) - len(frames)} of {len(t_rgb)} colour frame(s) with no "
                      f"match within max_dt={max_dt}s ({', '.join(why)})")
    if not frames:
        needs = " and ".join(["a depth image"] * depth + ["a ground-truth pose"] * groundtruth)
        raise DataError(f"TUM RGB-D {root}: no colour frame has {needs} within max_dt={max_dt}s")
    return frames, skipped


def tum_intrinsics(intrinsics, root: Path, size: tuple[int, int]) -> np.ndarray:
    """``K`` of the TUM sequence folder ``root`` whose images are ``size = (W, H)``: ``intrinsics`` is ``"auto"``
    (the freiburg camera named in the folder name), a preset of :data:`TUM_INTRINSICS` (both scaled from 640x480 to
    ``size``) or a 3x3 matrix (as is)."""
    if not isinstance(intrinsics, str):
        return _as_K(intrinsics, "TUMRGBD")
    name = intrinsics.lower()
    if name == "auto":
        m = re.search(r"(?:freiburg|fr)([123])", root.name.lower())
        if not m:
            raise DataError(
                f"cannot tell the TUM camera (freiburg1/2/3) from the folder name {root.name!r} of {root}; "
                "pass intrinsics='freiburg1', 'freiburg2', 'freiburg3' or a 3x3 matrix"
            )
        name = f"freiburg{m.group(1)}"
    if name not in TUM_INTRINSICS:
        raise ValueError(
            f"unknown TUM intrinsics {intrinsics!r}: expected 'auto', {', '.join(map(repr, TUM_INTRINSICS))} "
            "or a 3x3 matrix"
        )
    fx, fy, cx, cy = TUM_INTRINSICS[name]
    return scale_intrinsics(np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=np.float64), TUM_SIZE, size)


#: defaults of :class:`TUMRGBD`'s ``time_blocks`` split (frames per block, held-out period, gap frames)
TUM_TIME_BLOCKS = {"size": 20, "period": 4, "gap": 2}


def resolve_time_blocks(time_blocks, name: str = "time_blocks") -> dict[str, int] | None:
    """Validate a time-block split (``None`` or a mapping ``{size, period, gap}``): :class:`TUMRGBD`'s
    ``time_blocks``, or the data module's ``val_blocks`` (``name``: the key the messages name).

    Missing keys take :data:`TUM_TIME_BLOCKS`; returns the resolved plain ``dict`` (or ``None``).
    Raises ``ValueError`` naming ``<name>.<key>`` and the value for an unknown key, a value
    that is not an integer, ``size < 1``, ``period < 2``, ``gap < 0`` or ``2 * gap >= size``.
    """
    if time_blocks is None:
        return None
    if not isinstance(time_blocks, Mapping):
        raise ValueError(f"{name} must be a mapping {{size: N, period: P, gap: G}} or null, got {time_blocks!r}")
    unknown = [str(k) for k in time_blocks if k not in TUM_TIME_BLOCKS]
    if unknown:
        raise ValueError(
            f"{name}.{unknown[0]}: unknown key (value {time_blocks[unknown[0]]!r}); "
            f"valid keys: {', '.join(TUM_TIME_BLOCKS)}"
        )
    out = dict(TUM_TIME_BLOCKS)
    for key in TUM_TIME_BLOCKS:
        if key not in time_blocks:
            continue
        v = time_blocks[key]
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
            raise ValueError(f"{name}.{key} must be an integer, got {v!r}")
        out[key] = int(v)
    size, period, gap = out["size"], out["period"], out["gap"]
    if size < 1:
        raise ValueError(f"{name}.size must be >= 1 (frames per block), got {size}")
    if period < 2:
        raise ValueError(f"{name}.period must be >= 2 (every period-th block is held out), got {period}")
    if gap < 0:
        raise ValueError(f"{name}.gap must be >= 0, got {gap}")
    if 2 * gap >= size:
        raise ValueError(
            f"{name}.gap must be less than half of {name}.size={size} (2*gap < size, so a "
            f"training block between two held-out blocks keeps a frame), got {gap}"
        )
    return out


def time_block_splits(n: int, size: int, period: int, gap: int) -> dict[str, list[int]]:
    """The ``train`` / ``test`` / ``val`` / ``all`` frame indices of :class:`TUMRGBD`'s time-block split.

    Frames ``0 .. n-1`` (in time order) are cut into blocks of ``size`` (block ``b`` = frames
    ``b*size .. b*size+size-1``, the last may be shorter); block ``b`` is held out when
    ``b % period == period - 1``. Held-out frames are ``test`` (and ``val``, the same list); the
    other frames are ``train``, less the ``gap`` frames of a training block nearest each held-out
    neighbour (its last ``gap`` before one, its first ``gap`` after one).
    """
    held = [(i // size) % period == period - 1 for i in range(n)]
    n_blocks = -(-n // size)
    train = []
    for i in range(n):
        if held[i]:
            continue
        b, pos = divmod(i, size)
        length = min(size, n - b * size)
        before_held = b + 1 < n_blocks and (b + 1) % period == period - 1
        after_held = b >= 1 and (b - 1) % period == period - 1
        if (before_held and pos >= length - gap) or (after_held and pos < gap):
            continue
        train.append(i)
    test = [i for i in range(n) if held[i]]
    return {"train": train, "test": test, "val": list(test), "all": list(range(n))}


class TUMRGBD(FrameDataset):
    """One TUM RGB-D sequence folder (e.g. ``rgbd_dataset_freiburg2_xyz/``).

    Reads ``rgb.txt`` and ``depth.txt`` (``timestamp filename``, paths relative to ``root``) and
    ``groundtruth.txt`` (``timestamp tx ty tz qx qy qz qw``: camera-to-world, the quaternion in
    x-y-z-w order, converted here to our w-x-y-z on the ``qw >= 0`` hemisphere); ``#`` lines are
    comments. Each colour frame is matched to a depth image one-to-one (greedy by smallest time
    difference, as TUM's ``associate.py``) and to the nearest ground-truth pose, both within
    ``max_dt`` seconds (:func:`list_tum_frames`); colour frames without a match are dropped and reported in one
    :class:`DataWarning` (``self.skipped = {"no_depth": n, "no_groundtruth": m}``).

    ``intrinsics``: ``"auto"`` picks ``freiburg1/2/3`` from the folder name, or name the preset, or
    pass a 3x3 matrix (used as is). Presets are defined at 640x480 and scaled to the stored size.
    TUM depth is registered to colour, so ``K`` is the colour camera's (and the depth camera's).
    Depth PNGs store ``depth_scale`` units per metre (5000).

    Splits: a TUM sequence has no split files. By default (``time_blocks=None``) the folder *is* the
    split: ``split`` (``all``, ``train``, ``val`` or ``test``) only labels the reader
    (``self.split``) and every associated frame of the folder is read whatever its value, so pick a
    different sequence folder for each split (e.g. train on ``freiburg1_room``, test on
    ``freiburg1_xyz``). To put several sequences into one split, build one reader per folder and
    join them with :func:`concat_datasets`, or pass a list of folders to :func:`build_dataset`.

    ``time_blocks={size: N, period: P, gap: G}`` (defaults 20, 4, 2 for missing keys; ``N >= 1``,
    ``P >= 2``, ``0 <= G`` and ``2G < N``, else ``ValueError`` naming ``time_blocks.<key>``)
    splits the one recording by time instead (:func:`time_block_splits`): the associated frames, in
    time order, are cut into consecutive blocks of ``N`` frames (block ``b`` = frames
    ``bN .. bN+N-1``; the last block may be shorter), and block ``b`` is *held out* when
    ``b % P == P - 1``. Held-out blocks are the ``test`` split and also the ``val`` split (a
    development split: val = test, there is no third set of frames). The other blocks are
    ``train``, except that the ``G`` frames of a training block nearest each held-out block (its
    ``G`` last frames before one, its ``G`` first after one) are dropped, so that no training frame
    is a near-duplicate of a neighbouring test frame. ``split="all"`` keeps every frame. A split
    that ends up empty (e.g. ``test`` of a recording shorter than ``(P-1)N + 1`` frames) raises
    :class:`DataError`. Frames then carry ``extra["frame"]`` (position among the associated frames,
    in time order) and ``extra["time_block"]``; ``self.time_blocks`` is the resolved dict (``None``
    without).

    An optional ``condition.txt`` in ``root`` (one word) sets the condition, else ``normal``. The
    sequence name is the folder name (for every split).
    """

    SPLITS = ("all", "train", "val", "test")

    def __init__(
        self,
        root: str | os.PathLike,
        intrinsics="auto",
        max_dt: float = 0.02,
        depth_scale: float = 5000.0,
        split: str = "all",
        time_blocks=None,
    ):
        root = _check_root(root, "TUM RGB-D")
        if split not in self.SPLITS:
            raise ValueError(
                f"TUM RGB-D split must be one of {self.SPLITS} (got {split!r}); a TUM sequence folder is one "
                "split as a whole (choose the folder per split), or is split by time with time_blocks="
            )
        self.time_blocks = resolve_time_blocks(time_blocks)
        self.root, self.split, self.max_dt = root, split, max_dt
        seq = root.name

        keep, self.skipped = list_tum_frames(root, max_dt)
        check = SizeCheck(f"sequence {seq!r}")
        for f in keep:
            check.files(f.color, f.depth)
        gt_path = root / "groundtruth.txt"
        g = np.stack([f.pose for f in keep])
        if not np.isfinite(g).all():
            bad = keep[int(np.where(~np.isfinite(g).all(1))[0][0])]
            raise DataError(f"TUM groundtruth file {gt_path}: non-finite values at timestamp {bad.pose_timestamp:.6f}")
        q_xyzw = g[:, 3:7]
        norms = np.linalg.norm(q_xyzw, axis=1)
        if np.abs(norms - 1).max() > 1e-2:
            bad = int(np.argmax(np.abs(norms - 1)))
            raise DataError(
                f"TUM groundtruth file {gt_path}: quaternion (qx qy qz qw) at timestamp {keep[bad].pose_timestamp:.6f} "
                f"has norm {norms[bad]:.4f}, expected a unit quaternion"
            )
        q_wxyz = canonical_quaternion(torch.from_numpy(q_xyzw[:, [3, 0, 1, 2]])).numpy()
        poses = np.concatenate([g[:, :3], q_wxyz], axis=1)

        K = tum_intrinsics(intrinsics, root, check.size)
        condition = _read_condition(root)
        frames = [
            Frame(
                color_path=f.color,
                depth_path=f.depth,
                pose=p,
                K=K,
                sequence=seq,
                condition=condition,
                depth_scale=float(depth_scale),
                extra={"timestamp": f.timestamp, "depth_timestamp": f.depth_timestamp, "pose_timestamp": f.pose_timestamp},
            )
            for f, p in zip(keep, poses)
        ]
        if self.time_blocks is not None:
            frames = self._time_block_split(frames, root, split, self.time_blocks)
        super().__init__(frames, name=seq)

    @staticmethod
    def _time_block_split(frames: list[Frame], root: Path, split: str, tb: dict[str, int]) -> list[Frame]:
        """The frames (in time order) of ``split`` under the time-block split ``tb``; see the class doc."""
        size = tb["size"]
        for n, f in enumerate(frames):
            f.extra.update(frame=n, time_block=n // size)
        chosen = time_block_splits(len(frames), size, tb["period"], tb["gap"])[split]
        if not chosen:
            n_blocks = -(-len(frames) // size)
            raise DataError(
                f"TUM RGB-D {root}: split {split!r} is empty under time_blocks={tb} ({len(frames)} associated "
                f"frame(s) = {n_blocks} block(s) of {size}; block b is held out when b % {tb['period']} == "
                f"{tb['period'] - 1}); use a smaller time_blocks.size or time_blocks.period, or a longer sequence"
            )
        return [frames[n] for n in chosen]


# --------------------------------------------------------------------------------- PoseNet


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
                Frame(
                    color_path=img,
                    depth_path=None,
                    pose=np.concatenate([vec[:3], q_cw]),
                    K=K,
                    sequence=seq,
                    condition="normal",
                    extra={"image": img.relative_to(root).as_posix()},
                )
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


def hold_out_blocks(frames: Sequence[Frame], blocks: Mapping) -> tuple[list[Frame], list[Frame]]:
    """Cut a validation split out of training frames by time: ``(kept, held)``.

    The frames (in reader order) are taken sequence by sequence (each run of consecutive frames with one
    ``sequence``), and each sequence is split by :func:`time_block_splits` with ``blocks`` (a resolved
    ``{size, period, gap}``): its held-out blocks go to ``held``, its other frames, less the ``gap`` frames
    next to each held-out block, to ``kept``. A sequence of at most ``(period - 1) * size`` frames has no held-out
    block and is kept whole. Both lists keep the reader's order.
    """
    from itertools import groupby

    kept: list[Frame] = []
    held: list[Frame] = []
    for _, run in groupby(frames, key=lambda f: f.sequence):
        run = list(run)
        split = time_block_splits(len(run), blocks["size"], blocks["period"], blocks["gap"])
        kept += [run[i] for i in split["train"]]
        held += [run[i] for i in split["test"]]
    return kept, held


# --------------------------------------------------------------------------------- factory


def concat_datasets(datasets: Sequence[FrameDataset], name: str | None = None) -> FrameDataset:
    """Join readers into one :class:`FrameDataset` (frames in the given order).

    ``has_depth`` is true only if every part has depth. Used for several TUM sequences in one split.
    """
    datasets = list(datasets)
    if not datasets:
        raise ValueError("concat_datasets needs at least one dataset")
    out = FrameDataset([f for d in datasets for f in d.frames], name or "+".join(d.name for d in datasets))
    out.has_depth = all(d.has_depth for d in datasets)
    out.parts = datasets
    return out


DATASET_KINDS = {"7scenes": SevenScenes, "tum": TUMRGBD, "posenet": PoseNetText}


def build_dataset(kind: str, root, split: str, **kwargs) -> FrameDataset:
    """Build a reader: ``kind`` is ``7scenes``, ``tum`` or ``posenet``; ``kwargs`` go to its class.

    ``root`` may also be a list of folders: one reader per folder, joined with
    :func:`concat_datasets` (the way to put several TUM sequences into one split).
    """
    key = str(kind).lower()
    if key not in DATASET_KINDS:
        raise ValueError(f"unknown dataset kind {kind!r}; valid kinds: {', '.join(DATASET_KINDS)}")
    cls = DATASET_KINDS[key]
    if isinstance(root, (list, tuple)):
        return concat_datasets([cls(r, split=split, **kwargs) for r in root])
    return cls(root, split=split, **kwargs)
