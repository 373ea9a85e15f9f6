"""A metric map of a scene from its training frames: depth back-projected, posed, voxel-downsampled.

Every training frame of an RGB-D dataset carries a depth image, intrinsics and a ground-truth camera pose;
together they are a point map of the place, against which a network's pose is refined
(:mod:`reloc.refine.refiner`). :func:`build_map` takes the frames of a reader
(:class:`reloc.data.schema.Frame`): every ``frame_step``-th frame's depth at a ``stride``-pixel grid is
back-projected along Kornia's pixel rays (``kornia.geometry.depth.unproject_meshgrid``), moved into the world
frame by its pose (camera-to-world), and the union is voxel-downsampled (``small_gicp.voxelgrid_sampling``,
``voxel`` metres); the per-point covariances and the k-d tree of generalized ICP are computed by small_gicp when
the map is loaded. Frames whose pose is not finite or whose depth has no valid pixel are skipped and counted
(``skipped`` in the metadata, logged). With ``color`` the map also holds the ORB keypoints of the frames as world
points with their descriptors (:mod:`reloc.refine.features`), the refiner's visual starts; that needs colour
registered to depth (the rendered benchmark, TUM RGB-D; not 7-Scenes, whose colour camera is another camera), so
``color: auto`` keeps them for those sources only (:func:`color_registered`).

A map is saved as one ``.npz`` (points ``(N, 3)`` float32 metres in the world frame, the keypoints, the training
camera poses ``(M, 7)`` ``(x, y, z, qw, qx, qy, qz)`` of the frames used, and a JSON ``meta``: the dataset's
identity, the settings, frames used and skipped, the depth scales), written atomically. :func:`map_for_frames`
keeps maps in ``$RELOC_CACHE/maps/map-<dataset>-<settings>.npz``, the key hashing the frames (depth paths, sizes,
modification times, poses, intrinsics, depth scales) and the settings, so other frames or settings build a new
map and the same ones reuse it. :meth:`SceneMap.load` refuses a map built for another dataset or with other
settings, naming both.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import logging
import os
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from reloc.common.atomic import atomic_path
from reloc.common.geometry import pose_to_matrix
from reloc.common.paths import cache_root

log = logging.getLogger(__name__)

__all__ = ["MAP_VERSION", "MapError", "MapSettings", "SceneMap", "backproject", "build_map", "dataset_identity",
           "map_for_frames"]

#: bump when the arithmetic of a map changes (cached maps of an older version are rebuilt)
MAP_VERSION = 1
#: the fewest points a map must hold to be registered against
MIN_MAP_POINTS = 500


class MapError(ValueError):
    """A map cannot be built, or one on disk is not the map asked for."""


@dataclasses.dataclass(frozen=True)
class MapSettings:
    """How a map is built from training frames (``refine.map`` in ``conf/refine/*.yaml``)."""

    frame_step: int = 2  # every frame_step-th training frame
    stride: int = 4  # back-project every stride-th pixel of each row and column (of a 640-pixel-wide image; scaled)
    voxel: float = 0.02  # voxel size of the downsampled map (m)
    max_depth: float = 6.0  # depth beyond this (m) is left out of the map
    color: bool | str = "auto"  # keep the frames' ORB keypoints: true, false, or auto (colour registered to depth)
    keypoints: int = 500  # ORB keypoints detected per training frame (with color)
    neighbors: int = 10  # neighbours of each point for its covariance (generalized ICP)

    def __post_init__(self):
        problems = []
        if not (isinstance(self.frame_step, int) and self.frame_step >= 1):
            problems.append(f"frame_step={self.frame_step!r}: expected an integer >= 1")
        if not (isinstance(self.stride, int) and self.stride >= 1):
            problems.append(f"stride={self.stride!r}: expected an integer >= 1")
        if not (isinstance(self.voxel, (int, float)) and self.voxel > 0):
            problems.append(f"voxel={self.voxel!r}: expected a size in metres > 0")
        if not (isinstance(self.max_depth, (int, float)) and self.max_depth > 0):
            problems.append(f"max_depth={self.max_depth!r}: expected metres > 0")
        if self.color not in (True, False, "auto"):
            problems.append(f"color={self.color!r}: expected true, false or auto")
        if not (isinstance(self.keypoints, int) and self.keypoints >= 1):
            problems.append(f"keypoints={self.keypoints!r}: expected an integer >= 1")
        if not (isinstance(self.neighbors, int) and self.neighbors >= 3):
            problems.append(f"neighbors={self.neighbors!r}: expected an integer >= 3")
        if problems:
            raise MapError("refine.map: " + "; ".join(problems))

    @classmethod
    def coerce(cls, value: Any) -> MapSettings:
        """Settings from a mapping (a config node) or settings; unknown keys are an error naming them."""
        if isinstance(value, MapSettings):
            return value
        d = dict(value or {})
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise MapError(f"refine.map: unknown key(s) {', '.join(unknown)}; expected {', '.join(sorted(names))}")
        return cls(**d)

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def dataset_identity(frames: Sequence) -> str:
    """A hash of the frames a map is built from: their depth files (path, size, modification time), poses,
    intrinsics and depth scales."""
    h = hashlib.sha1(f"map-v{MAP_VERSION}|{len(frames)}".encode())
    for f in frames:
        p = f.depth_path
        if p is None:
            h.update(b"-")
        else:
            st = os.stat(p)
            h.update(f"{os.path.abspath(p)}|{st.st_size}|{st.st_mtime_ns}|{f.depth_scale}|".encode())
        h.update(np.asarray(f.pose, np.float64).tobytes())
        h.update(np.asarray(f.K, np.float64).tobytes())
    return h.hexdigest()[:16]


def _settings_key(settings: MapSettings) -> str:
    return hashlib.sha1(json.dumps(settings.as_dict(), sort_keys=True).encode()).hexdigest()[:8]


def backproject(depth: torch.Tensor | np.ndarray, K: torch.Tensor | np.ndarray, stride: int = 1,
                max_depth: float | None = None, grids: dict | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The valid pixels of a depth image ``(H, W)`` or ``(1, H, W)`` (metres, 0 invalid) at every ``stride``-th
    row and column as camera-frame points ``(N, 3)`` float64 (x right, y down, z forward), with their flat indices
    into the strided grid ``(N,)``.

    The pixel rays are Kornia's (``kornia.geometry.depth.unproject_meshgrid``, the rays of ``depth_to_3d_v2``) for
    ``K`` scaled to the grid (pixel ``s·u`` of the image is pixel ``u`` of the grid: ``fx/s``, ``cx/s``); each ray
    is scaled by its depth in numpy (on a loaded CPU torch's thread pool costs a frame more than the arithmetic).
    ``grids``: a dict that keeps the rays of each camera and size for the next frame.
    """
    from kornia.geometry.depth import unproject_meshgrid

    d = depth.detach().cpu().numpy() if isinstance(depth, torch.Tensor) else np.asarray(depth)
    d = np.ascontiguousarray(d.reshape(d.shape[-2:])[::stride, ::stride], dtype=np.float64)
    k = np.array(K.detach().cpu() if isinstance(K, torch.Tensor) else K, dtype=np.float64)
    k[:2] /= stride
    k[2] = (0.0, 0.0, 1.0)
    key = (*d.shape, *k.flatten().tolist())
    rays = grids.get(key) if grids is not None else None
    if rays is None:
        rays = unproject_meshgrid(d.shape[0], d.shape[1], torch.from_numpy(k)[None], normalize_points=False,
                                  dtype=torch.float64)[0].numpy().reshape(-1, 3)
        if grids is not None:
            grids[key] = rays
    flat = d.reshape(-1)
    valid = np.isfinite(flat) & (flat > 0)
    if max_depth is not None:
        valid &= flat <= max_depth
    idx = np.flatnonzero(valid)
    return rays[idx] * flat[idx, None], idx


def color_registered(frames: Sequence, source: str | None = None) -> bool:
    """Whether the colour images of ``frames`` are registered to their depth images: ``source`` (``data.source``)
    ``rendered`` or ``tum`` (one camera, or depth registered to colour), with colour and depth of the same size;
    7-Scenes' colour camera is another camera than its depth camera (f = 525 against 585 pixels)."""
    from reloc.data.io import image_size

    f = frames[0]
    if source not in ("rendered", "tum") or f.depth_path is None:
        return False
    return image_size(f.color_path) == image_size(f.depth_path)


@dataclasses.dataclass
class SceneMap:
    """Points of a scene in its world frame, with what they were built from.

    ``points`` ``(N, 3)`` float32 metres; ``train_poses`` ``(M, 7)`` float64 camera-to-world poses of the frames
    used (the refiner's nearest-pose starts); ``keypoints``: with colour, ``{"xyz": (K, 3) float32 world points,
    "desc": (K, 32) uint8 ORB descriptors, "frame": (K,) int32 index into train_poses}``, else ``None``; ``meta``:
    ``version``, ``dataset`` (:func:`dataset_identity`), ``settings`` (:class:`MapSettings` as a dict), ``frames``
    (used), ``skipped`` (``{"pose": n, "depth": n}``), ``depth_scales``, ``points``, ``build_s``.
    """

    points: np.ndarray
    train_poses: np.ndarray
    meta: dict
    keypoints: dict[str, np.ndarray] | None = None
    _cloud: Any = dataclasses.field(default=None, repr=False)
    _tree: Any = dataclasses.field(default=None, repr=False)

    def __len__(self) -> int:
        return len(self.points)

    @property
    def settings(self) -> MapSettings:
        return MapSettings.coerce(self.meta["settings"])

    def prepare(self):
        """small_gicp's point cloud (with per-point covariances) and k-d tree of the map, built once."""
        if self._cloud is None:
            import small_gicp

            cloud = small_gicp.PointCloud(self.points.astype(np.float64))
            tree = small_gicp.KdTree(cloud)
            small_gicp.estimate_covariances(cloud, tree, num_neighbors=self.settings.neighbors)
            self._cloud, self._tree = cloud, tree
        return self._cloud, self._tree

    # ---------------------------------------------------------------------------- files
    def save(self, path: str | Path) -> Path:
        """Write the map to ``path`` (``.npz``) atomically."""
        path = Path(path)
        arrays = {"points": self.points.astype(np.float32), "train_poses": self.train_poses.astype(np.float64),
                  "meta": np.frombuffer(json.dumps(self.meta).encode(), dtype=np.uint8)}
        if self.keypoints is not None:
            arrays.update({f"kp_{k}": v for k, v in self.keypoints.items()})
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        with atomic_path(path) as tmp:
            tmp.write_bytes(buf.getvalue())
        return path

    @classmethod
    def load(cls, path: str | Path, dataset: str | None = None, settings: MapSettings | dict | None = None) -> SceneMap:
        """Read a map; with ``dataset`` (:func:`dataset_identity`) or ``settings`` given, a map built for other
        frames or with other settings is refused, naming both."""
        path = Path(path)
        if not path.is_file():
            raise MapError(f"{path}: no such map file (build one with python -m reloc.map data=...)")
        try:
            with np.load(path, allow_pickle=False) as z:
                meta = json.loads(bytes(z["meta"]).decode())
                points, poses = z["points"], z["train_poses"]
                kp = {k: z[f"kp_{k}"] for k in ("xyz", "desc", "frame")} if "kp_xyz" in z.files else None
        except (OSError, ValueError, KeyError, json.JSONDecodeError) as e:
            raise MapError(f"{path}: not a reloc scene map ({type(e).__name__}: {e})") from None
        if meta.get("version") != MAP_VERSION:
            raise MapError(f"{path}: a map of version {meta.get('version')}, this reloc reads version {MAP_VERSION}; "
                           "build it again (python -m reloc.map)")
        if dataset is not None and meta.get("dataset") != dataset:
            raise MapError(f"{path}: the map was built from the frames of dataset {meta.get('dataset')} "
                           f"({meta.get('name', '?')}), not from those of dataset {dataset} it is used for")
        if settings is not None:
            want = MapSettings.coerce(settings).as_dict()
            if meta.get("settings") != want:
                diff = {k: (meta.get("settings", {}).get(k), v) for k, v in want.items()
                        if meta.get("settings", {}).get(k) != v}
                raise MapError(f"{path}: the map was built with other settings than refine.map asks for: "
                               + ", ".join(f"{k} {a!r} (map) vs {b!r} (asked)" for k, (a, b) in diff.items()))
        if len(points) < MIN_MAP_POINTS:
            raise MapError(f"{path}: the map has {len(points)} points, fewer than the {MIN_MAP_POINTS} registration "
                           "needs")
        return cls(points=points, train_poses=poses, meta=meta, keypoints=kp)


def build_map(frames: Sequence, settings: MapSettings | dict | None = None, name: str = "",
              source: str | None = None) -> SceneMap:
    """Build a :class:`SceneMap` from ``frames`` (:class:`reloc.data.schema.Frame` with depth and poses).

    ``source``: the dataset's ``data.source`` (``rendered``, ``7scenes``, ``tum``), for ``color: auto``. Raises :class:`MapError` when no
    frame has depth, or the map ends with fewer than :data:`MIN_MAP_POINTS` points (naming why).
    """
    import small_gicp

    from reloc.data.io import image_size, load_color, load_depth
    from reloc.refine.features import keypoints_in_world

    settings = MapSettings.coerce(settings)
    frames = list(frames)
    if not frames:
        raise MapError(f"cannot build a map of {name or 'the dataset'}: it has no training frames")
    if any(f.depth_path is None for f in frames):
        raise MapError(f"cannot build a map of {name or 'the dataset'}: its frames have no depth images "
                       "(an RGB-only dataset); refinement needs depth (refine=none)")
    t0 = time.perf_counter()
    use_color = color_registered(frames, source) if settings.color == "auto" else bool(settings.color)
    chunks, kps, poses, grids = [], [], [], {}
    skipped = {"pose": 0, "depth": 0}
    for f in frames[:: settings.frame_step]:
        pose = np.asarray(f.pose, np.float64)
        if not (np.isfinite(pose).all() and np.linalg.norm(pose[3:]) > 1e-6):
            skipped["pose"] += 1
            continue
        depth = load_depth(f.depth_path, scale=f.depth_scale)[0]
        # the stride is of a 640-pixel-wide image: a 320-pixel one is sampled at half of it
        stride = max(1, int(round(settings.stride * image_size(f.depth_path)[0] / 640.0)))
        xyz, idx = backproject(depth, f.K, stride, settings.max_depth, grids=grids)
        if len(xyz) == 0:
            skipped["depth"] += 1
            continue
        T = pose_to_matrix(torch.from_numpy(pose)).numpy()
        chunks.append(xyz @ T[:3, :3].T + T[:3, 3])
        poses.append(pose)
        if use_color:
            xyz_kp, desc = keypoints_in_world(load_color(f.color_path), depth, f.K, pose, settings.keypoints)
            kps.append((xyz_kp, desc, np.full(len(desc), len(poses) - 1, np.int32)))
    if skipped["pose"] or skipped["depth"]:
        log.warning("map of %s: skipped %d frame(s) with a non-finite pose and %d without valid depth", name or "dataset",
                    skipped["pose"], skipped["depth"])
    if not chunks:
        raise MapError(f"cannot build a map of {name or 'the dataset'}: none of its {len(frames[:: settings.frame_step])}"
                       f" frames has a finite pose and valid depth (skipped: {skipped})")
    pts = np.concatenate(chunks)
    points = small_gicp.voxelgrid_sampling(pts, settings.voxel).points()[:, :3]  # each voxel's mean point
    keypoints = None
    if use_color:
        keypoints = {"xyz": np.concatenate([k[0] for k in kps]), "desc": np.concatenate([k[1] for k in kps]),
                     "frame": np.concatenate([k[2] for k in kps])}
    if len(points) < MIN_MAP_POINTS:
        raise MapError(f"cannot build a map of {name or 'the dataset'}: {len(points)} points after {settings.voxel} m "
                       f"voxels from {len(chunks)} frames, fewer than the {MIN_MAP_POINTS} registration needs (too "
                       "little valid depth within refine.map.max_depth, or too few frames)")
    meta = {"version": MAP_VERSION, "dataset": dataset_identity(frames), "name": name, "source": source,
            "settings": settings.as_dict(), "frames": len(chunks), "frames_total": len(frames), "skipped": skipped,
            "color": bool(use_color), "keypoints": 0 if keypoints is None else int(len(keypoints["xyz"])), "depth_scales": sorted({float(f.depth_scale) for f in frames}),
            "points": int(len(points)), "build_s": round(time.perf_counter() - t0, 3)}
    log.info("map of %s: %d points from %d frames (%.3g m voxels) in %.1fs", name or "dataset", len(points),
             len(chunks), settings.voxel, meta["build_s"])
    return SceneMap(points=points.astype(np.float32), train_poses=np.stack(poses), meta=meta,
                    keypoints=keypoints)


def map_path(frames: Sequence, settings: MapSettings, cache_dir: str | Path | None = None) -> Path:
    """Where :func:`map_for_frames` keeps the map of ``frames`` built with ``settings``."""
    folder = Path(cache_dir) if cache_dir else cache_root() / "maps"
    return folder / f"map-{dataset_identity(frames)}-{_settings_key(settings)}.npz"


def map_for_frames(frames: Sequence, settings: MapSettings | dict | None = None, name: str = "",
                   source: str | None = None, cache_dir: str | Path | None = None) -> tuple[SceneMap, Path]:
    """The map of ``frames`` from the cache (``$RELOC_CACHE/maps``), built and saved there first when missing;
    returns ``(map, its file)``."""
    settings = MapSettings.coerce(settings)
    path = map_path(frames, settings, cache_dir)
    if path.is_file():
        try:
            m = SceneMap.load(path, dataset=dataset_identity(frames), settings=settings)
            log.info("map of %s: %d points, from the cache %s", name or "dataset", len(m), path)
            return m, path
        except MapError as e:  # a damaged or outdated cache file is rebuilt
            log.warning("rebuilding the map: %s", e)
    m = build_map(frames, settings, name=name, source=source)
    m.save(path)
    return m, path
