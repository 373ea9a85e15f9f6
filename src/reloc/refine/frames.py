"""Refinement of dataset frames: the ``refine`` config → a :class:`~reloc.refine.refiner.Refiner`, the map of a
data module's training frames, the refinement of an evaluated split, and the acceptance thresholds chosen on a
validation split.

The frames are :class:`reloc.data.schema.Frame` records: the depth (full resolution, from its file), its
intrinsics and, where the map holds keypoints (colour registered to depth), the colour image are read per frame.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from reloc.common.geometry import pose_errors
from reloc.refine.refiner import AcceptRule, RefineResult, Refiner, _as_matrix, choose_thresholds
from reloc.refine.scene_map import SceneMap, map_for_frames

log = logging.getLogger(__name__)

__all__ = ["build_refiner", "calibrate", "frame_inputs", "map_of", "measure_free_space_floor", "refine_frames"]

#: what a refined pose must be within to count as correct when the thresholds are chosen (m, degrees)
CORRECT = (0.05, 5.0)


def build_refiner(node: Any) -> Refiner | None:
    """The :class:`Refiner` of a ``refine`` config node (``_target_`` instantiated by Hydra); ``None`` for
    ``refine=none`` (``_target_: null``), an empty node or ``None``."""
    if node is None:
        return None
    from omegaconf import DictConfig, OmegaConf

    plain = OmegaConf.to_container(node, resolve=True) if isinstance(node, DictConfig) else dict(node)
    if not plain or plain.get("_target_") in (None, "null", "none"):
        return None
    from hydra.utils import instantiate

    refiner = instantiate(plain, _convert_="all")
    if not isinstance(refiner, Refiner):
        raise ValueError(f"refine._target_={plain['_target_']!r}: expected a reloc.refine.Refiner, got "
                         f"{type(refiner).__name__}")
    return refiner


def map_of(dm, refiner: Refiner, cache_dir: str | Path | None = None) -> tuple[SceneMap, Path]:
    """The map of a :class:`reloc.data.datamodule.RelocDataModule`'s training frames with the refiner's map
    settings, from the cache or built (``$RELOC_CACHE/maps``)."""
    frames = dm.dataset("train").frames
    root, split = dm.root_and_split("train")
    return map_for_frames(frames, refiner.map_settings, name=f"{root} ({split})", source=dm.source,
                          cache_dir=cache_dir)


def frame_inputs(frame, with_color: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """``(depth (H, W) metres, K (3, 3), colour uint8 (3, H, W) or None)`` of a frame, read from its files; the
    colour only when asked and of the depth image's size."""
    from reloc.data.io import load_color, load_depth

    if frame.depth_path is None:
        raise ValueError(f"{frame.color_path}: the frame has no depth image; refinement needs depth (refine=none)")
    depth = load_depth(frame.depth_path, scale=frame.depth_scale)[0]
    color = load_color(frame.color_path) if with_color else None
    if color is not None and color.shape[1:] != depth.shape:
        color = None
    return depth, np.asarray(frame.K, np.float64), color


#: registrations of this process, by refiner settings, map, frame files and start poses: a stage that keeps the
#: weights it started from (or an evaluation run twice) gives the same starts, which are not registered again
_DONE: dict[tuple, RefineResult] = {}
_DONE_MAX = 50_000


def measure_free_space_floor(refiner: Refiner, frames: Sequence, n: int = 20, quantile: float = 0.9) -> float:
    """Set the refiner's ``free_space_floor``, the free-space violations a right pose shows against its map (real
    poses and depth disagree by centimetres, more where the camera turns fast): the ``quantile`` of the violations of
    up to ``n`` training ``frames`` that the map leaves out (all but each ``frame_step``-th), at their own poses.
    :meth:`Refiner.free_space_violation` reports the excess over it, so that its thresholds carry over between
    datasets. Returns it (0 when the map leaves no frame out)."""
    step = refiner.map_settings.frame_step
    left_out = [f for i, f in enumerate(frames) if step > 1 and i % step and f.depth_path is not None
                and np.all(np.isfinite(np.asarray(f.pose, np.float64)))]
    values = []
    for f in left_out[:: max(1, len(left_out) // n)][:n]:
        depth, K, _ = frame_inputs(f, False)
        values.append(refiner.free_space_violation(depth, K, _as_matrix(f.pose), floor=False))
    values = [v for v in values if np.isfinite(v)]
    refiner.free_space_floor = float(np.quantile(values, quantile)) if values else 0.0
    log.info("free-space violations of %d training frames left out of the map, at their own poses: %.3f (%.0f%%)",
             len(values), refiner.free_space_floor, 100 * quantile)
    return refiner.free_space_floor


def refine_frames(refiner: Refiner, frames: Sequence, starts: Mapping[str, np.ndarray]) -> list[RefineResult]:
    """Refine every frame: ``starts`` maps a head's name to its ``(N, 7)`` poses of the ``N`` frames, the first
    head's pose the one a frame keeps when its refinement is not accepted. A frame registered before in this process
    from the same starts with the same settings and map is not registered again (its result is judged by the
    refiner's current acceptance rule). The frames left are registered by ``refiner.workers`` processes
    (:func:`_register`; each frame's registration is independent and deterministic, so the results are the same)."""
    n = len(frames)
    for k, v in starts.items():
        if len(v) != n:
            raise ValueError(f"refine: {len(v)} poses of head {k!r} for {n} frames")
    settings = json.dumps({k: v for k, v in refiner.settings().items() if k != "accept"}, sort_keys=True, default=str)
    scene = (refiner.scene.meta.get("dataset"), len(refiner.scene.points)) if refiner.scene is not None else None
    keys, todo, known = [], [], {}
    for i, f in enumerate(frames):
        st = {k: np.asarray(v[i], np.float64) for k, v in starts.items()}
        stamp = os.stat(f.depth_path).st_mtime_ns if f.depth_path is not None else None  # a rewritten file: again
        key = (settings, scene, str(f.depth_path), stamp, str(f.color_path),
               tuple((k, v.tobytes()) for k, v in st.items()))
        keys.append(key)
        if key in known:
            continue
        if key in _DONE:  # registered before: no time spent on it now
            known[key] = dataclasses.replace(_DONE[key], time_s=0.0)
        else:
            known[key] = None
            todo.append((i, st))
    fresh = _register(refiner, [(frames[i], st) for i, st in todo])
    if len(_DONE) + len(fresh) > _DONE_MAX:
        _DONE.clear()
    for (i, _), result in zip(todo, fresh):
        _DONE[keys[i]] = known[keys[i]] = result
    return [known[k].judged(refiner.accept) for k in keys]


#: the work of the registering processes, set before they are forked (they inherit it: nothing is pickled)
_WORK: dict[str, Any] = {}
#: fewer frames than this to register: no worker processes
_MIN_PARALLEL = 16


def _register(refiner: Refiner, jobs: Sequence[tuple]) -> list[RefineResult]:
    """``refiner.refine`` of each ``(frame, starts)``, read from the frame's files; in ``refiner.workers`` forked
    processes when there are at least ``_MIN_PARALLEL`` (a registration holds the GIL, so threads do not help), in
    this process where forking is not available (Windows) or not allowed (a daemonic process such as a data-loader
    worker)."""
    import multiprocessing as mp

    workers = min(refiner.workers, len(jobs) // (_MIN_PARALLEL // 2))
    if (workers <= 1 or "fork" not in mp.get_all_start_methods()
            or mp.current_process().daemon):
        return [_register_one(refiner, f, st) for f, st in jobs]
    _WORK.update(refiner=refiner, jobs=jobs)
    try:
        chunks = np.array_split(np.arange(len(jobs)), 4 * workers)  # small chunks: a slow frame does not hold one up
        with mp.get_context("fork").Pool(workers, initializer=_worker_init) as pool:
            return [r for chunk in pool.imap(_register_chunk, [c.tolist() for c in chunks]) for r in chunk]
    finally:
        _WORK.clear()


def _register_one(refiner: Refiner, frame, starts) -> RefineResult:
    depth, K, color = frame_inputs(frame, refiner.matcher is not None)
    return refiner.refine(depth, K, starts, color=color)


def _worker_init() -> None:
    torch.set_num_threads(1)  # one registration per core


def _register_chunk(indices: list[int]) -> list[RefineResult]:
    refiner = _WORK["refiner"]
    return [_register_one(refiner, *_WORK["jobs"][i]) for i in indices]


def correct(results: Sequence[RefineResult], gt: np.ndarray, within: tuple[float, float] = CORRECT) -> np.ndarray:
    """Whether each result's registered pose (accepted or not) is within ``within`` of the ground truth (one batched
    :func:`~reloc.common.geometry.pose_errors`; a frame that was not registered is not correct)."""
    reg = np.array([r.registered is not None for r in results], bool)
    ok = np.zeros(len(results), bool)
    if reg.any():
        pose = np.stack([r.registered for r in results if r.registered is not None])
        pe, oe = pose_errors(torch.from_numpy(pose), torch.from_numpy(np.asarray(gt, np.float64)[reg]))
        ok[reg] = ((pe <= within[0]) & (oe <= within[1])).numpy()
    return ok


def calibrate(refiner: Refiner, frames: Sequence, starts: Mapping[str, np.ndarray], gt: np.ndarray,
              split: str = "val") -> tuple[AcceptRule, list[RefineResult]]:
    """Choose the refiner's acceptance thresholds on the frames of ``split`` (their ground truth ``gt`` ``(N, 7)``):
    the rule accepting the most frames with at least ``refiner.precision`` of them within 5 cm / 5°
    (:func:`~reloc.refine.refiner.choose_thresholds`). Sets ``refiner.accept``; returns the rule and the results."""
    results = refine_frames(refiner, frames, starts)
    ok = correct(results, gt)
    rule = choose_thresholds([r.fitness for r in results], ok, precision=refiner.precision, split=split,
                             max_inlier_fraction=refiner.max_inlier_threshold)
    refiner.accept = rule
    accepted = [r.judged(rule).refined for r in results]
    log.info("refinement thresholds chosen on %s (%d frames, %d registered within 5 cm / 5°): %s; accepts %d",
             split, len(results), int(ok.sum()), rule.as_dict(), int(sum(accepted)))
    return rule, [r.judged(rule) for r in results]
