"""A trained stage's refiner: its scene map and its acceptance thresholds, found or made beside its checkpoint.

A stage folder that can refine holds ``map.npz`` (the scene map of its training frames, a hard link to the cached
map of :func:`reloc.refine.frames.map_of`, or a copy) and ``refine.json`` (the refiner's settings, the map's
dataset identity and the acceptance rule, chosen on the validation split by :func:`reloc.refine.frames.calibrate`
when ``refine.accept: auto``). :func:`stage_refiner` makes both at the end of every training stage (also with
``evaluate_at_end: false``) and reuses them when ``python -m reloc.evaluate`` runs; the Relocalizer reads them
(:func:`load_stage_refiner`).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import shutil
from pathlib import Path
from typing import Any


from reloc.common.atomic import atomic_path, write_json
from reloc.experiment.layout import FINAL
from reloc.refine.frames import build_refiner, calibrate, map_of, measure_free_space_floor
from reloc.refine.refiner import Refiner
from reloc.refine.scene_map import MapError, SceneMap
from reloc.scoring.scorer import head_starts, run_model, split_loader

log = logging.getLogger(__name__)

__all__ = ["MAP_FILE", "REFINE_JSON", "load_stage_refiner", "stage_refiner"]

MAP_FILE = "map.npz"
REFINE_JSON = "refine.json"


def _link(src: Path, dst: Path) -> None:
    """``dst`` becomes ``src``'s content: a hard link where the file system allows one, else a copy (atomic)."""
    with atomic_path(dst) as tmp:
        try:
            os.link(src, tmp)
        except OSError:
            shutil.copyfile(src, tmp)


def stage_refiner(refine_cfg: Any, module, dm, stage_dir: str | Path, device=None, precision=None) -> Refiner | None:
    """The refiner of a trained stage (``None`` for ``refine=none``): the map of ``dm``'s training frames linked
    into ``stage_dir/map.npz`` and, with ``accept: auto``, the thresholds chosen on ``dm``'s validation split with
    ``module``'s poses (reused from ``stage_dir/refine.json`` when it was written for the same map and settings;
    where the validation frames are the test frames, nothing is chosen on them: the configured defaults stand,
    and ``refine.json`` says so)."""
    refiner = build_refiner(refine_cfg)
    if refiner is None:
        return None
    stage_dir = Path(stage_dir)
    scene, path = map_of(dm, refiner)
    refiner.use_map(scene)
    measure_free_space_floor(refiner, dm.dataset("train").frames)
    own = stage_dir / MAP_FILE
    if own.is_file() and SceneMap.load(own).meta.get("dataset") != scene.meta["dataset"]:
        # evaluating on other data than the stage trained on: refine against that data's map, leave the stage's
        log.warning("refinement: %s is the map of the frames this stage trained on, not of %s; refining against the "
                    "latter's map (%s) and leaving the stage's map and refine.json as they are", own,
                    scene.meta.get("name"), path)
        if refiner.auto_accept:
            refiner.accept = dataclasses.replace(refiner.fallback_accept, chosen_on="config (another dataset)")
        return refiner
    _link(path, own)
    saved = stage_dir / REFINE_JSON
    settings = refiner.settings()
    if saved.is_file():
        old = json.loads(saved.read_text())
        same = old.get("map_dataset") == scene.meta["dataset"] and {k: v for k, v in old.get("settings", {}).items()
                                                                    if k != "accept"} == {
            k: v for k, v in settings.items() if k != "accept"}
        if same and refiner.auto_accept and old.get("checkpoint_mtime") == _mtime(stage_dir):
            refiner.accept = Refiner._rule(old["accept"], "config")
            log.info("refinement thresholds from %s: %s", saved, old["accept"])
            return refiner
    info: dict[str, Any] = {}
    if refiner.auto_accept:
        if dm.val_is_test():
            refiner.accept = dataclasses.replace(refiner.fallback_accept,
                                                 chosen_on="config (the validation frames are the test frames)")
            log.warning("refinement: the validation frames are the test frames, so the acceptance thresholds are the "
                        "configured defaults (%s), not chosen on them", refiner.accept.as_dict())
        else:
            val = run_model(module, split_loader(dm, "val"), device=device, precision=precision, split="val")
            frames = dm.dataset("val").frames
            _, results = calibrate(refiner, frames, head_starts(val), val.gt, split="val")
            info["val_frames"] = len(results)
            info["val_accepted"] = int(sum(r.refined for r in results))
    write_json(saved, {"settings": refiner.settings(), "accept": refiner.accept.as_dict(),
                       "map_dataset": scene.meta["dataset"], "map": scene.meta, "checkpoint_mtime": _mtime(stage_dir),
                       **info})
    return refiner


def _mtime(stage_dir: Path) -> int | None:
    final = stage_dir / FINAL
    return final.stat().st_mtime_ns if final.is_file() else None


def load_stage_refiner(refine_cfg: Any, stage_dir: str | Path) -> Refiner | None:
    """The refiner saved beside a checkpoint (``stage_dir/map.npz`` and ``refine.json``), for the Relocalizer:
    ``None`` when the folder has no map. ``refine_cfg`` ``None``: the settings and thresholds recorded in
    ``refine.json``; a ``refine`` config: those settings (``accept: auto``: the recorded thresholds). A map built
    with other settings than the refiner's is refused naming both."""
    stage_dir = Path(stage_dir)
    if not (stage_dir / MAP_FILE).is_file():
        return None
    saved = json.loads((stage_dir / REFINE_JSON).read_text()) if (stage_dir / REFINE_JSON).is_file() else {}
    if refine_cfg is None:
        if "settings" not in saved:
            raise MapError(f"{stage_dir / REFINE_JSON}: missing or without settings; it records how the stage's map "
                           "refines (train the stage again, or pass refine= a refine config)")
        refiner = Refiner(**saved["settings"])
    else:
        refiner = build_refiner(refine_cfg)
        if refiner is None:
            return None
        # the free-space floor is the map's (measured on its left-out training frames), not the config's
        refiner.free_space_floor = float(saved.get("settings", {}).get("free_space_floor", refiner.free_space_floor))
    scene = SceneMap.load(stage_dir / MAP_FILE, dataset=saved.get("map_dataset"), settings=refiner.map_settings)
    refiner.use_map(scene)
    if refiner.auto_accept:
        if "accept" not in saved:
            raise MapError(f"{stage_dir / REFINE_JSON}: missing; it holds the acceptance thresholds chosen on the "
                           "validation split (train the stage again, or give refine.accept={...} explicitly)")
        refiner.accept = Refiner._rule(saved["accept"], "config")
    return refiner
