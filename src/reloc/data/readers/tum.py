"""The TUM RGB-D reader, and its frame listing that runs without ground truth (:func:`list_tum_frames` with
``groundtruth=False``, :func:`tum_intrinsics`: how ``reloc.predict`` lists a folder)."""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch

from reloc.common.geometry import canonical_quaternion
from reloc.data.io import DataError, parse_number
from reloc.data.readers.common import (SizeCheck, TUM_INTRINSICS, TUM_SIZE, _as_K, _check_root, _read_condition,
                                       _warn_skipped, scale_intrinsics)
from reloc.data.readers.splits import resolve_time_blocks, time_block_splits
from reloc.data.schema import Frame, FrameDataset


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
            Frame(color_path=f.color, depth_path=f.depth, pose=p, K=K, sequence=seq, condition=condition,
                  depth_scale=float(depth_scale),
                  extra={"timestamp": f.timestamp, "depth_timestamp": f.depth_timestamp, "pose_timestamp": f.pose_timestamp})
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
