"""Refining a network's pose against a scene map: multi-start, coarse-to-fine generalized ICP of the frame's depth.

A network regresses a camera pose to a few decimetres and degrees; the frame's own depth, aligned to the scene's
map (:mod:`reloc.refine.scene_map`), pins it to millimetres where the geometry constrains it. :class:`Refiner`
does, for one frame:

1. **Source points**: the frame's valid depth at every ``stride``-th pixel (of a 640-pixel-wide image, scaled),
   back-projected (Kornia), voxel-downsampled to ``coarse_voxel`` and ``fine_voxel`` with per-point covariances
   (small_gicp).
2. **Starts**: each candidate camera pose — the network's heads (fused, colour, depth: whichever the caller
   gives), the ``nearest_train`` training poses nearest to the first of them (distance + ``0.01 m/°`` × angle),
   the ``global_starts`` training poses at which the frame's depth, unaligned, has the most points within
   ``global_voxel`` of the map (found without the network: a frame whose heads are in the wrong part of the room
   still gets a start near its view), and, where the map holds ORB keypoints (colour registered to depth), a PnP
   pose from the keypoints of the training frames nearest to those starts (``visual``).
3. **Scoring**: every start is aligned through the ``coarse`` levels (``coarse_method: gicp``: GICP on the map's
   points at ``coarse_map_voxel`` with those correspondence distances; ``vgicp``: the map's Gaussian voxel maps of
   those sizes) and scored by its inlier fraction: the share of source points within ``inlier_distance`` of a map
   point after that alignment (one look-up in a hash of the map's dilated voxels).
4. **Refinement**: the best start (the visual one where it scores within ``visual_tolerance`` of the best, and
   then keeping its PnP pose along the directions the geometry leaves free) goes on through the ``fine`` levels:
   shrinking correspondence distances are the robust kernel, a truncated quadratic whose cut-off is lowered as the
   pose converges.
5. **Fitness** of the result: ``inlier_fraction`` (as in 3.), ``rmse_m`` (of the inliers' distances), the
   geometry's weakest direction, ``degeneracy``: the smallest eigenvalue of the translation block of GICP's
   Hessian (its Schur complement, per inlier) over the largest, near 0 where the frame's surfaces leave a direction
   of motion free (a single wall, a floor); ``visual_inliers``: the PnP inliers of a visual start that ends at the
   result; ``margin``: the best start's inlier fraction minus that of the best start that ended elsewhere (more
   than 5 cm / 5° away), low where the scene offers two fits; and ``free_space_violation``: the share of the map's
   points in view that lie in front of the surface the frame sees (the frame looks through the map's furniture:
   a pose slid along a wall or in the wrong corner; occluders such as people do not count).
6. **Acceptance**: ``refined`` is true when ``inlier_fraction >= accept.inlier_fraction``, ``margin >=
   accept.margin``, ``free_space_violation <= accept.free_space_violation`` and ``degeneracy >= accept.degeneracy``
   or ``visual_inliers >= accept.visual_inliers``. The thresholds are chosen on the validation split by
   :func:`choose_thresholds` (``accept: auto``; the inlier threshold at most ``max_inlier_threshold``, the
   violation threshold at most the largest violation of a right validation pose); a frame not
   accepted keeps the network's pose, flagged ``refined = false``. A frame with less than ``min_valid_depth`` of
   its pixels valid is not registered at all (``status: "too little depth"``).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import time
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch

from reloc.common.geometry import matrix_to_pose, pose_to_matrix
from reloc.refine.scene_map import MapError, MapSettings, SceneMap, backproject

log = logging.getLogger(__name__)

__all__ = ["AcceptRule", "FITNESS_FIELDS", "RefineResult", "Refiner", "choose_thresholds"]

#: the fitness measures every refinement result carries (``predictions.csv`` columns ``refine_<name>``)
FITNESS_FIELDS = ("inlier_fraction", "rmse_m", "degeneracy", "visual_inliers", "margin", "free_space_violation")


@dataclasses.dataclass(frozen=True)
class AcceptRule:
    """When a refined pose is accepted: ``inlier_fraction`` and ``margin`` at least their thresholds,
    ``free_space_violation`` at most its threshold, and the geometry constraining every direction (``degeneracy``
    at least its threshold) or the visual start agreeing with at least ``visual_inliers`` PnP inliers."""

    inlier_fraction: float = 0.6
    degeneracy: float = 0.0
    visual_inliers: float = math.inf
    margin: float = 0.0
    free_space_violation: float = 1.0
    chosen_on: str = "config"  # "config", or the split the thresholds were chosen on ("val")

    def accepts(self, fitness: Mapping[str, float]) -> bool:
        f = {k: fitness.get(k, math.nan) for k in FITNESS_FIELDS}
        if not (math.isfinite(f["inlier_fraction"]) and f["inlier_fraction"] >= self.inlier_fraction
                and f["margin"] >= self.margin
                and (self.free_space_violation >= 1.0 or f["free_space_violation"] <= self.free_space_violation)):
            return False
        return f["degeneracy"] >= self.degeneracy or f["visual_inliers"] >= self.visual_inliers

    def as_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["visual_inliers"] = None if math.isinf(self.visual_inliers) else self.visual_inliers
        return d


@dataclasses.dataclass
class RefineResult:
    """One frame's refinement: the refined camera-to-world ``pose`` ``(7,)`` (the network's pose when
    ``refined`` is false), its fitness measures, the start it came from and the time it took."""

    pose: np.ndarray
    refined: bool
    fitness: dict[str, float]
    start: str
    status: str  # "accepted", "rejected" (registered, not accepted) or why it was not registered
    time_s: float = 0.0
    registered: np.ndarray | None = None  # the aligned pose (7,), accepted or not; None when not registered
    network: np.ndarray | None = None  # the network's pose (7,) that an unaccepted frame keeps

    def judged(self, rule: AcceptRule) -> RefineResult:
        """This result under another acceptance rule (the alignment is not run again)."""
        if self.registered is None:
            return self
        ok = rule.accepts(self.fitness)
        return dataclasses.replace(self, refined=ok, pose=(self.registered if ok else self.network).copy(),
                                   status="accepted" if ok else "rejected")


def _angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    c = (np.trace(Ra.T @ Rb) - 1.0) / 2.0
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


def _as_matrix(pose: np.ndarray | torch.Tensor) -> np.ndarray:
    p = torch.from_numpy(np.array(pose, np.float64))
    return pose_to_matrix(p).numpy()


def _as_pose(T: np.ndarray) -> np.ndarray:
    return matrix_to_pose(torch.from_numpy(np.ascontiguousarray(T))).numpy()


class Refiner:
    """Refines camera poses against a :class:`SceneMap` (``conf/refine/gicp.yaml``; ``_target_`` instantiated).

    ``refine(depth, K, starts)`` with ``depth`` ``(H, W)`` metres (0 invalid), ``K`` ``(3, 3)`` of that image and
    ``starts`` an ordered mapping ``name -> (7,)`` camera-to-world pose (the first is the network's pose that an
    unaccepted frame keeps) returns a :class:`RefineResult`.
    """

    def __init__(self, map: Mapping | MapSettings | None = None, stride: int = 4, coarse_voxel: float = 0.08,
                 fine_voxel: float = 0.04, coarse: Sequence[float] = (0.5, 0.25, 0.1),
                 fine: Sequence[float] = (0.1, 0.04),
                 iterations: int = 15, inlier_distance: float = 0.03, nearest_train: int = 0, global_starts: int = 3,
                 global_voxel: float = 0.1, min_valid_depth: float = 0.1, neighbors: int = 10, threads: int = 1,
                 visual: Mapping | bool | None = None, visual_from: int = 2, visual_tolerance: float = 0.05,
                 free_ratio: float = 0.01, min_inliers: float = 0.2, fine_method: str = "vgicp",
                 coarse_method: str = "gicp", coarse_map_voxel: float = 0.1,
                 free_space: float = 0.05, free_space_voxel: float = 0.08, free_space_floor: float = 0.0,
                 free_space_retry: float = 0.03,
                 retries: int = 2, confident: float = 0.9, confident_degeneracy: float = 0.02,
                 max_inlier_threshold: float = 1.0, workers: int | str = "auto",
                 fallback_accept: Mapping | None = None, accept: Mapping | str | None = "auto",
                 precision: float = 0.99):
        problems = []
        if not (isinstance(stride, int) and stride >= 1):
            problems.append(f"stride={stride!r}: expected an integer >= 1")
        for key, v in (("coarse_voxel", coarse_voxel), ("fine_voxel", fine_voxel)):
            if not (isinstance(v, (int, float)) and v > 0):
                problems.append(f"{key}={v!r}: expected metres > 0")
        coarse, fine = [float(x) for x in coarse], [float(x) for x in fine]
        for key, v in (("coarse", coarse), ("fine", fine)):
            if not v or any(not x > 0 for x in v) or v != sorted(v, reverse=True):
                problems.append(f"{key}={v!r}: expected a list of sizes (m) > 0, largest first")
        if not (isinstance(iterations, int) and iterations >= 1):
            problems.append(f"iterations={iterations!r}: expected an integer >= 1")
        for key, v in (("free_space", free_space), ("free_space_voxel", free_space_voxel),
                       ("coarse_map_voxel", coarse_map_voxel)):
            if not (isinstance(v, (int, float)) and v > 0):
                problems.append(f"{key}={v!r}: expected metres > 0")
        if not inlier_distance > 0:
            problems.append(f"inlier_distance={inlier_distance!r}: expected metres > 0")
        if not (isinstance(nearest_train, int) and nearest_train >= 0):
            problems.append(f"nearest_train={nearest_train!r}: expected an integer >= 0")
        if not 0 <= min_valid_depth < 1:
            problems.append(f"min_valid_depth={min_valid_depth!r}: expected a fraction in [0, 1)")
        if not 0 < precision <= 1:
            problems.append(f"precision={precision!r}: expected a fraction in (0, 1]")
        if not 0 < max_inlier_threshold <= 1:
            problems.append(f"max_inlier_threshold={max_inlier_threshold!r}: expected a fraction in (0, 1]")
        if coarse_method not in ("vgicp", "gicp"):
            problems.append(f"coarse_method={coarse_method!r}: expected vgicp or gicp")
        for key, v in (("global_starts", global_starts), ("visual_from", visual_from), ("retries", retries)):
            if not (isinstance(v, int) and not isinstance(v, bool) and v >= 0):
                problems.append(f"{key}={v!r}: expected an integer >= 0")
        if workers == "auto":
            workers = min(8, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1)
        elif not (isinstance(workers, int) and not isinstance(workers, bool) and workers >= 1):
            problems.append(f"workers={workers!r}: expected auto or an integer >= 1")
        if problems:
            raise ValueError("refine: " + "; ".join(problems))
        #: processes that register a dataset's frames (:func:`reloc.refine.frames.refine_frames`; not a setting of
        #: the registration: the results are the same)
        self.workers = workers
        self.precision = float(precision)
        self.map_settings = MapSettings.coerce(map)
        self.stride, self.coarse_voxel, self.fine_voxel = stride, float(coarse_voxel), float(fine_voxel)
        self.coarse, self.fine = coarse, fine
        self.iterations, self.inlier_distance = iterations, float(inlier_distance)
        self.nearest_train, self.min_valid_depth = nearest_train, float(min_valid_depth)
        self.neighbors, self.threads = int(neighbors), int(threads)
        self.visual = None if visual in (None, False) else ({} if visual is True else dict(visual))
        self.visual_tolerance, self.free_ratio = float(visual_tolerance), float(free_ratio)
        self.min_inliers = float(min_inliers)
        self.free_space, self.free_space_voxel = float(free_space), float(free_space_voxel)
        self.free_space_floor = float(free_space_floor)
        self.global_starts, self.global_voxel = int(global_starts), float(global_voxel)
        self.visual_from = int(visual_from)
        self.free_space_retry, self.retries = float(free_space_retry), int(retries)
        self.confident, self.confident_degeneracy = float(confident), float(confident_degeneracy)
        self.max_inlier_threshold = float(max_inlier_threshold)
        self.coarse_method, self.coarse_map_voxel = coarse_method, float(coarse_map_voxel)
        if fine_method not in ("vgicp", "gicp"):
            raise ValueError(f"refine: fine_method={fine_method!r}: expected vgicp or gicp")
        self.fine_method = fine_method
        self.matcher = None
        self.auto_accept = accept in ("auto", None)
        #: the rule of ``accept: auto`` where no validation split can choose one (it is the test split)
        self.fallback_accept = self._rule(fallback_accept or {}, "config")
        if self.auto_accept:
            self.accept = self.fallback_accept
        else:
            self.accept = self._rule(accept, "config")
        self.scene: SceneMap | None = None
        self._voxelmaps: dict[float, Any] = {}
        self._coarse_target: Any = None  # (cloud, k-d tree) of the map at coarse_map_voxel, for coarse_method gicp
        self._grids: dict[tuple, torch.Tensor] = {}

    @staticmethod
    def _rule(d: Mapping, chosen_on: str) -> AcceptRule:
        d = dict(d)
        names = {f.name for f in dataclasses.fields(AcceptRule)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"refine.accept: unknown key(s) {', '.join(unknown)}; expected {', '.join(sorted(names))}")
        rule = {k: (math.inf if v is None else float(v)) for k, v in d.items() if k != "chosen_on"}
        return AcceptRule(**rule, chosen_on=str(d.get("chosen_on", chosen_on)))

    # --------------------------------------------------------------------------- setup
    def use_map(self, scene: SceneMap) -> Refiner:
        """Register against ``scene`` (its cloud, covariances and k-d tree are built once here)."""
        if MapSettings.coerce(scene.meta["settings"]) != self.map_settings:
            raise MapError(f"the map {scene.meta.get('name') or scene.meta.get('dataset')} was built with "
                           f"{scene.meta['settings']}, refine.map asks for {self.map_settings.as_dict()}")
        import small_gicp

        target, _ = scene.prepare()
        self.scene = scene
        self._voxelmaps = {}
        self._occupied = self._occupancy(np.asarray(scene.points, np.float64))
        self._occupied_global = self._occupancy(np.asarray(scene.points, np.float64), self.global_voxel)
        self._train_T = np.stack([_as_matrix(p) for p in scene.train_poses]) if len(scene.train_poses) else None
        self._check_points = small_gicp.voxelgrid_sampling(np.asarray(scene.points, np.float64),
                                                           self.free_space_voxel).points()[:, :3].astype(np.float32)
        self.matcher = None
        if self.visual is not None and scene.keypoints is not None:
            from reloc.refine.features import FeatureMatcher

            kp = scene.keypoints
            self.matcher = FeatureMatcher(kp["xyz"], kp["desc"], kp["frame"], **self.visual)
        self._coarse_target = None
        if self.coarse_method == "gicp":
            self._coarse_target = small_gicp.preprocess_points(np.asarray(scene.points, np.float64),
                                                               downsampling_resolution=self.coarse_map_voxel,
                                                               num_neighbors=self.neighbors, num_threads=self.threads)
        levels = ((self.coarse if self.coarse_method == "vgicp" else [])
                  + (self.fine if self.fine_method == "vgicp" else []))
        for res in levels:  # VGICP's Gaussian voxel maps
            vm = small_gicp.GaussianVoxelMap(res)
            vm.insert(target)
            self._voxelmaps[res] = vm
        return self

    def settings(self) -> dict:
        """What this refiner does, for metrics.json."""
        return {"stride": self.stride, "coarse_voxel": self.coarse_voxel, "fine_voxel": self.fine_voxel,
                "coarse": self.coarse, "fine": self.fine,
                "iterations": self.iterations, "inlier_distance": self.inlier_distance,
                "nearest_train": self.nearest_train, "min_valid_depth": self.min_valid_depth,
                "visual": self.visual, "visual_tolerance": self.visual_tolerance, "free_ratio": self.free_ratio,
                "neighbors": self.neighbors, "threads": self.threads, "precision": self.precision,
                "min_inliers": self.min_inliers, "fine_method": self.fine_method, "coarse_method": self.coarse_method,
                "coarse_map_voxel": self.coarse_map_voxel, "free_space": self.free_space,
                "free_space_voxel": self.free_space_voxel, "free_space_floor": self.free_space_floor,
                "global_starts": self.global_starts, "global_voxel": self.global_voxel,
                "visual_from": self.visual_from, "free_space_retry": self.free_space_retry, "retries": self.retries,
                "confident": self.confident, "confident_degeneracy": self.confident_degeneracy,
                "max_inlier_threshold": self.max_inlier_threshold,
                "fallback_accept": self.fallback_accept.as_dict(),
                "accept": self.accept.as_dict(), "map": self.map_settings.as_dict()}

    # ---------------------------------------------------------------------------- steps
    def source(self, depth: np.ndarray | torch.Tensor, K: np.ndarray | torch.Tensor):
        """The frame's source clouds for registration (small_gicp ``PointCloud``s with covariances, downsampled to
        ``coarse_voxel`` and ``fine_voxel``) and its valid-depth fraction; ``(None, None)`` for the clouds when too
        little depth is valid."""
        import small_gicp

        d = self._depth_array(depth)
        valid = float(np.mean((d > 0) & np.isfinite(d)))
        if valid < max(self.min_valid_depth, 1e-9):
            return (None, None), valid
        stride = max(1, int(round(self.stride * d.shape[1] / 640.0)))
        xyz, _ = backproject(d, K, stride, self.map_settings.max_depth, grids=self._grids)
        clouds = []
        for voxel in (self.coarse_voxel, self.fine_voxel):
            cloud, _ = small_gicp.preprocess_points(xyz, downsampling_resolution=voxel, num_neighbors=self.neighbors,
                                                    num_threads=self.threads)
            clouds.append(cloud if cloud.size() >= 3 * self.neighbors else None)
        return (tuple(clouds) if all(c is not None for c in clouds) else (None, None)), valid

    @staticmethod
    def _depth_array(depth) -> np.ndarray:
        d = np.asarray(depth.detach().cpu() if isinstance(depth, torch.Tensor) else depth, np.float32)
        return d.reshape(d.shape[-2:])

    def _levels(self, cloud, T: np.ndarray, method: str, sizes: Sequence[float], target=None):
        """``cloud`` aligned from ``T`` through ``sizes``, each level starting where the last ended: ``vgicp``,
        VGICP on the map's Gaussian voxel maps of those sizes (correspondences within twice the size); ``gicp``,
        GICP on ``target`` (a ``(cloud, k-d tree)`` of the map) with those correspondence distances. Returns
        small_gicp's result of the last level."""
        import small_gicp

        r = None
        for size in sizes:
            if method == "vgicp":
                r = small_gicp.align(self._voxelmaps[size], cloud, T, max_correspondence_distance=2 * size,
                                     num_threads=self.threads, max_iterations=self.iterations)
            else:
                r = small_gicp.align(target[0], cloud, target[1], init_T_target_source=T, registration_type="GICP",
                                     max_correspondence_distance=size, num_threads=self.threads,
                                     max_iterations=self.iterations)
            T = r.T_target_source
        return r

    def _coarse(self, cloud, T: np.ndarray):
        """``cloud`` aligned from ``T`` through the coarse levels: GICP on the map's points at ``coarse_map_voxel``
        with those correspondence distances (``coarse_method: gicp``), or VGICP on Gaussian voxel maps of those
        sizes (``vgicp``). Voxels of 0.25-0.5 m merge the surfaces of a corner into one Gaussian and move the
        minimum away from the true pose, which the fine levels do not always undo (docs/results.md)."""
        return self._levels(cloud, T, self.coarse_method, self.coarse, self._coarse_target)

    def _fine(self, cloud, T: np.ndarray):
        """``cloud`` aligned from ``T`` through the fine levels: VGICP on Gaussian voxel maps of those sizes
        (``fine_method: vgicp``), or GICP on the map's points and k-d tree with those correspondence distances
        (``gicp``; a k-d tree search is slow for points far from the map)."""
        target = self.scene.prepare() if self.fine_method == "gicp" else None
        return self._levels(cloud, T, self.fine_method, self.fine, target)

    def _occupancy(self, points: np.ndarray, size: float | None = None) -> np.ndarray:
        """Sorted keys of the ``size``-sized voxels (default ``inlier_distance``) that hold map points or touch one
        that does."""
        ijk = np.unique(np.floor(points / (size or self.inlier_distance)).astype(np.int64), axis=0)
        offsets = np.stack(np.meshgrid([-1, 0, 1], [-1, 0, 1], [-1, 0, 1], indexing="ij"), -1).reshape(-1, 3)
        return np.unique(np.concatenate([self._keys(ijk + o) for o in offsets]))

    def global_search(self, cloud, k: int) -> np.ndarray:
        """Indices of the ``k`` training poses of the map at which ``cloud`` (unaligned) has the most points within
        ``global_voxel`` of the map: starts found without the network, for frames whose heads are in another
        part of the room."""
        pts = cloud.points()[:, :3]
        pts = pts[:: max(1, len(pts) // 256)]
        world = np.einsum("nij,pj->npi", self._train_T[:, :3, :3], pts) + self._train_T[:, None, :3, 3]
        keys = self._keys(np.floor(world.reshape(-1, 3) / self.global_voxel).astype(np.int64))
        pos = np.searchsorted(self._occupied_global, keys).clip(0, len(self._occupied_global) - 1)
        hits = (self._occupied_global[pos] == keys).reshape(len(self._train_T), -1).mean(axis=1)
        return np.argsort(-hits, kind="stable")[:k]

    @staticmethod
    def _keys(ijk: np.ndarray) -> np.ndarray:
        ijk = ijk + (1 << 20)  # 21 bits per axis: +-1e6 voxels
        return (ijk[:, 0] << 42) | (ijk[:, 1] << 21) | ijk[:, 2]

    def inliers(self, cloud, T: np.ndarray, rmse: bool = False) -> tuple[float, float]:
        """``(inlier fraction, RMSE of the inliers' distances in m or NaN)`` of ``cloud`` placed by ``T`` in the map.

        A point is an inlier when one of the 27 ``inlier_distance``-sized voxels around its own holds a map point
        (every point within ``inlier_distance`` of the map is one): one look-up in the sorted keys of the map's
        voxels dilated by one voxel, so a pose far off the map costs no more than one on it; with ``rmse`` the
        inliers' distances to their nearest map point (k-d tree).
        """
        pts = cloud.points()[:, :3] @ T[:3, :3].T + T[:3, 3]
        keys = self._keys(np.floor(pts / self.inlier_distance).astype(np.int64))
        pos = np.searchsorted(self._occupied, keys).clip(0, len(self._occupied) - 1)
        hit = self._occupied[pos] == keys
        err = math.nan
        if rmse and hit.any():
            _, tree = self.scene.prepare()
            _, sq = tree.batch_nearest_neighbor_search(pts[hit], num_threads=self.threads)
            d = np.sqrt(np.asarray(sq, np.float64))
            err = float(np.sqrt(np.mean(d[d < self.inlier_distance] ** 2))) if (d < self.inlier_distance).any() else err
        return float(hit.mean()), err

    def free_space_violation(self, depth: np.ndarray, K: np.ndarray, T: np.ndarray, floor: bool = True) -> float:
        """The share of the map's points in view of the camera at ``T`` that lie more than ``free_space`` metres in
        front of the surface the frame's ``depth`` ``(H, W)`` sees at their pixel (``K`` its intrinsics), among
        those that lie on it or in front of it: the frame looks through where the map has a surface. Near 0 for a
        right pose; a pose slid along a wall or in the wrong room corner puts the map's furniture where the frame
        sees free space. Points behind the observed surface (occluded, e.g. by a person) do not count. With
        ``floor``, the excess over ``free_space_floor`` (:func:`reloc.refine.frames.measure_free_space_floor`).
        NaN when no map point projects onto valid depth."""
        h, w = depth.shape
        R, t = T[:3, :3].astype(np.float32), T[:3, 3].astype(np.float32)
        pc = (self._check_points - t) @ R
        z = pc[:, 2]
        front = z > 0.1
        pc, z = pc[front], z[front]
        u = np.rint(K[0, 0] * pc[:, 0] / z + K[0, 2]).astype(np.int32)
        v = np.rint(K[1, 1] * pc[:, 1] / z + K[1, 2]).astype(np.int32)
        inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
        seen, z = depth[v[inside], u[inside]], z[inside]
        diff = z[seen > 0] - seen[seen > 0]
        violate = int(np.count_nonzero(diff < -self.free_space))
        counted = violate + int(np.count_nonzero(np.abs(diff) <= self.free_space))
        if not counted:
            return math.nan
        return max(0.0, violate / counted - (self.free_space_floor if floor else 0.0))

    @staticmethod
    def degeneracy(H: np.ndarray) -> float:
        """Smallest over largest eigenvalue of the translation block of a GICP Hessian (small_gicp orders the
        tangent space rotation, then translation), after the rotation is marginalised (Schur complement)."""
        H = np.asarray(H, np.float64)
        Hrr, Hrt, Htt = H[:3, :3], H[:3, 3:], H[3:, 3:]
        try:
            S = Htt - Hrt.T @ np.linalg.solve(Hrr, Hrt)
        except np.linalg.LinAlgError:
            return 0.0
        ev = np.linalg.eigvalsh((S + S.T) / 2)
        return float(max(ev[0], 0.0) / ev[-1]) if ev[-1] > 0 else 0.0

    def candidate_starts(self, starts: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        """``starts`` as 4x4 matrices, plus the ``nearest_train`` training poses nearest to the first start."""
        mats = {k: _as_matrix(v) for k, v in starts.items()}
        if self.nearest_train and self.scene is not None and len(self.scene.train_poses):
            for j in self.nearest_frames(next(iter(mats.values())), self.nearest_train):
                mats[f"train-{int(j)}"] = _as_matrix(self.scene.train_poses[j])
        return mats

    # ------------------------------------------------------------------------------ all
    def visual_start(self, color, K, starts: Sequence[np.ndarray]) -> tuple[np.ndarray | None, int]:
        """The PnP pose (4x4) of ``color`` from the keypoints of the training frames nearest to the ``starts`` (4x4
        poses; the ``frames`` nearest to each), and its inliers; ``(None, 0)`` without keypoints or an agreeing set."""
        if self.matcher is None or color is None:
            return None, 0
        c = np.asarray(color.detach().cpu() if isinstance(color, torch.Tensor) else color)
        if c.dtype != np.uint8:
            raise ValueError(f"refine: colour must be uint8 (3, H, W) RGB, got {c.dtype} {c.shape}")
        near = np.unique(np.concatenate([self.nearest_frames(T, self.matcher.frames) for T in starts]))
        pose, n = self.matcher.locate(c.reshape(3, *c.shape[-2:]), K, near)
        return (None, n) if pose is None else (_as_matrix(pose), n)

    @staticmethod
    def hold_free_directions(T_start: np.ndarray, T_end: np.ndarray, H: np.ndarray, ratio: float,
                             length: float = 1.0) -> np.ndarray:
        """``T_end`` with its motion away from ``T_start`` removed along the directions GICP's Hessian ``H`` leaves
        free, so that the start's pose stands there: a wall leaves two translations and a turn about its normal
        free, which the alignment would otherwise fill with noise.

        ``H`` is small_gicp's ``6 x 6`` Hessian in the camera frame (rotation, then translation; the pose moves as
        ``T · exp(δ)``). Rotations are scaled by ``length`` metres (a radian counts as that much motion); the free
        directions are the eigenvectors of the scaled Hessian whose eigenvalue is below ``ratio`` × the largest.
        """
        from scipy.spatial.transform import Rotation

        D = np.r_[np.full(3, 1.0 / length), np.ones(3)]
        Hs = D[:, None] * np.asarray(H, np.float64) * D[None, :]
        ev, V = np.linalg.eigh((Hs + Hs.T) / 2)
        free = V[:, ev < ratio * max(ev[-1], 1e-12)]
        if not free.shape[1]:
            return T_end
        R0 = T_start[:3, :3]
        rel = R0.T @ T_end[:3, :3]
        xi = np.r_[Rotation.from_matrix(rel).as_rotvec() * length, R0.T @ (T_end[:3, 3] - T_start[:3, 3])]
        xi = xi - free @ (free.T @ xi)
        out = np.eye(4)
        out[:3, :3] = R0 @ Rotation.from_rotvec(xi[:3] / length).as_matrix()
        out[:3, 3] = T_start[:3, 3] + R0 @ xi[3:]
        return out

    def refine(self, depth, K, starts: Mapping[str, np.ndarray], color=None) -> RefineResult:
        """Refine one frame: ``depth`` ``(H, W)`` metres, ``K`` its intrinsics, ``starts`` ``name -> (7,)`` poses
        (the first is the network's), ``color`` uint8 ``(3, H, W)`` registered to ``depth`` (for the visual start;
        ``None``: depth only)."""
        if self.scene is None:
            raise MapError("refine: no map (Refiner.use_map(SceneMap.load(...)) first)")
        t0 = time.perf_counter()
        if not starts:
            raise ValueError("refine: no start pose given")
        network = np.asarray(next(iter(starts.values())), np.float64)
        nan = {k: math.nan for k in FITNESS_FIELDS}
        (coarse, fine), valid = self.source(depth, K)
        if coarse is None:
            return RefineResult(network.copy(), False, nan, "", f"too little depth ({valid:.0%} of the pixels valid)",
                                time.perf_counter() - t0, None, network.copy())
        d, K = self._depth_array(depth), np.asarray(K, np.float64)
        cands = self.candidate_starts(starts)
        scored: list[tuple[float, str, np.ndarray]] = []  # (inlier fraction, start, pose) after the coarse levels
        seen: list[np.ndarray] = []
        visual: dict[str, Any] = {"T": None, "n": 0, "scored": None}

        def result(fitness, name, T):
            return RefineResult(network.copy(), False, fitness, name, "rejected", time.perf_counter() - t0,
                                _as_pose(T), network.copy()).judged(self.accept)

        def score(name, T0):
            if any(np.linalg.norm(T0[:3, 3] - S[:3, 3]) < 0.01 and _angle_deg(T0[:3, :3], S[:3, :3]) < 0.5
                   for S in seen):  # the same start twice (heads that agree) is aligned once
                return
            seen.append(T0)
            T = self._coarse(coarse, T0).T_target_source
            scored.append((self.inliers(coarse, T)[0], name, T))
            scored.sort(key=lambda s: -s[0])

        def near(Ta, Tb):
            return np.linalg.norm(Ta[:3, 3] - Tb[:3, 3]) <= 0.05 and _angle_deg(Ta[:3, :3], Tb[:3, :3]) <= 5.0

        def finish(frac0, name, T0):
            """The fine alignment of a scored start: ``(fitness, start, pose)``. The visual start, where it explains
            the frame about as well as the best, fixes what the geometry leaves free: it is refined from the PnP
            pose itself (the coarse levels may slide it along a wall) and keeps that pose along the directions the
            fine alignment leaves free."""
            T, vis, T_vis = None, visual["scored"], visual["T"]
            best = name == scored[0][1]
            if name == "visual" or (vis is not None and best and vis[0] >= frac0 - self.visual_tolerance):
                res = self._fine(fine, T_vis)
                T_v = self.hold_free_directions(T_vis, res.T_target_source, res.H, self.free_ratio)
                # kept only where the fine alignment from the PnP pose still explains the frame as its coarse one
                # did (a rough PnP pose can leave the fine levels' reach)
                if self.inliers(fine, T_v)[0] >= vis[0] - self.visual_tolerance:
                    frac0, name, T = vis[0], "visual", T_v
            if T is None:
                res = self._fine(fine, T0)
                T = res.T_target_source
            agrees = vis is not None and near(vis[2], T) or (T_vis is not None and near(T_vis, T))
            # the best start that ended elsewhere: how well a different fit explains the frame
            rival = max((f for f, _, Ti in scored if not near(Ti, T)), default=0.0)
            frac, rmse = self.inliers(fine, T, rmse=True)
            return {"inlier_fraction": frac, "rmse_m": rmse, "degeneracy": self.degeneracy(res.H),
                    "visual_inliers": float(visual["n"] if agrees else 0), "margin": float(frac0 - rival),
                    "free_space_violation": self.free_space_violation(d, K, T)}, name, T

        # the network's heads and the visual start (PnP on the keypoints of the training frames nearest to the heads
        # and to the best of them aligned) first: where one already explains the frame, with every direction
        # constrained and no violation of free space, nothing else is tried (the other heads still give the margin)
        for name, T0 in cands.items():
            score(name, T0)
        basis = [cands[k] for k in starts] + [T for _, _, T in scored[:self.visual_from]]
        T_vis, n_vis = self.visual_start(color, K, basis)
        if T_vis is not None:
            visual.update(T=T_vis, n=n_vis)
            score("visual", T_vis)
            visual["scored"] = next((s for s in scored if s[1] == "visual"), None)
        early = None
        if scored[0][0] >= self.confident:
            early = scored[0][1], finish(*scored[0])
            fitness, name, T = early[1]
            if (fitness["free_space_violation"] <= self.free_space_retry
                    and fitness["degeneracy"] >= self.confident_degeneracy):
                return result(fitness, name, T)
        if self.global_starts and self._train_T is not None:
            for j in self.global_search(coarse, self.global_starts):
                score(f"train-{int(j)}", self._train_T[j])
            if self.visual_from and scored[0][1].startswith("train-"):  # the frame is elsewhere: PnP there too
                T_vis, n_vis = self.visual_start(color, K, [T for _, _, T in scored[:self.visual_from]])
                if T_vis is not None and n_vis > visual["n"]:
                    scored[:] = [s for s in scored if s[1] != "visual"]
                    visual.update(T=T_vis, n=n_vis)
                    score("visual", T_vis)
                    visual["scored"] = next((s for s in scored if s[1] == "visual"), None)
        if scored[0][0] < self.min_inliers:  # no start explains the frame: not worth the fine levels
            fitness = {**nan, "inlier_fraction": scored[0][0], "visual_inliers": 0.0, "margin": 0.0}
            return result(fitness, scored[0][1], scored[0][2])
        fitness, name, T = early[1] if early and early[0] == scored[0][1] else finish(*scored[0])
        # a fit that puts the map's furniture where the frame sees free space: the next distinct starts that explain
        # the frame too are refined, and the one with the fewest violations is kept
        if not fitness["free_space_violation"] <= self.free_space_retry:
            for other in [s for s in scored[1:] if not near(s[2], T) and s[0] >= self.min_inliers][:self.retries]:
                alt = finish(*other)
                if alt[0]["free_space_violation"] < np.nan_to_num(fitness["free_space_violation"], nan=1.0):
                    fitness, name, T = alt
        return result(fitness, name, T)

    def nearest_frames(self, T: np.ndarray, k: int) -> np.ndarray:
        """Indices of the ``k`` training poses of the map nearest to the 4x4 pose ``T`` (metres + 0.01 × degrees)."""
        train = self.scene.train_poses
        q0 = matrix_to_pose(torch.from_numpy(np.ascontiguousarray(T))).numpy()[3:]
        dots = np.abs(train[:, 3:] @ q0).clip(0, 1)
        score = np.linalg.norm(train[:, :3] - T[:3, 3], axis=1) + 0.01 * np.degrees(2 * np.arccos(dots))
        return np.argsort(score, kind="stable")[:k]


def choose_thresholds(fitness: Sequence[Mapping[str, float]], correct: Sequence[bool], precision: float = 0.99,
                      split: str = "val", max_inlier_fraction: float = 1.0) -> AcceptRule:
    """The acceptance rule that accepts the most frames of a validation split while at least ``precision`` of the
    accepted ones are ``correct`` (within 5 cm / 5° of the ground truth): a grid over the quantiles of each measure
    of :class:`AcceptRule`, with the inlier-fraction threshold at most ``max_inlier_fraction`` and the free-space
    threshold at most the largest violation of a right pose (a validation split seldom holds the wrong-room fits
    the check is for, and would otherwise leave it off: a violation no right pose shows is not accepted). With no rule
    reaching ``precision`` (or no frame registered), a rule that accepts nothing (inlier fraction above 1)."""
    keys = ("inlier_fraction", "degeneracy", "visual_inliers", "margin", "free_space_violation")
    F = {k: np.array([f.get(k, math.nan) for f in fitness], np.float64) for k in keys}
    F["inlier_fraction"] = np.minimum(F["inlier_fraction"], max_inlier_fraction)  # NaN stays NaN
    ok = np.asarray(correct, bool)
    finite = np.isfinite(F["inlier_fraction"])
    best, best_n = AcceptRule(inlier_fraction=1.01, chosen_on=split), 0
    if not finite.any():
        return best
    q = np.linspace(0, 1, 11)
    grids = {k: np.unique(np.r_[0.0, np.nanquantile(np.nan_to_num(v[finite]), q)])
             for k, v in F.items() if k not in ("inlier_fraction", "free_space_violation")}
    grids["visual_inliers"] = np.unique(np.r_[grids["visual_inliers"], math.inf])
    viol = F["free_space_violation"][finite & np.isfinite(F["free_space_violation"])]
    fs_grid = np.unique(np.r_[1.0, np.quantile(viol, np.linspace(0, 1, 21))] if len(viol) else [1.0])
    right = F["free_space_violation"][finite & ok & np.isfinite(F["free_space_violation"])]
    if len(right):
        fs_grid = np.unique(np.minimum(fs_grid, right.max()))
    grids["free_space_violation"] = fs_grid
    vals = {k: np.nan_to_num(v, nan=-math.inf) for k, v in F.items()}
    vals["free_space_violation"] = np.nan_to_num(F["free_space_violation"], nan=math.inf)
    order = np.argsort(-vals["inlier_fraction"], kind="stable")  # every inlier threshold at once: a prefix
    inl_sorted = vals["inlier_fraction"][order]
    last = np.r_[inl_sorted[1:] != inl_sorted[:-1], True]  # a threshold takes every frame of its value
    for fs in grids["free_space_violation"]:
        base_f = finite & ((fs >= 1.0) | (vals["free_space_violation"] <= fs))  # 1.0: not checked
        for m in grids["margin"]:
            base_m = base_f & (vals["margin"] >= m)
            for d in grids["degeneracy"]:
                for v in grids["visual_inliers"]:
                    sel = (base_m & ((vals["degeneracy"] >= d) | (vals["visual_inliers"] >= v)))[order]
                    n = np.cumsum(sel)
                    good = np.cumsum(sel & ok[order])
                    feasible = last & (n > 0) & (good >= precision * n)
                    if feasible.any():
                        i = int(np.flatnonzero(feasible)[np.argmax(n[feasible])])
                        if n[i] > best_n:
                            best_n = int(n[i])
                            best = AcceptRule(float(inl_sorted[i]), float(d), float(v), float(m), float(fs),
                                              chosen_on=split)
    return best
