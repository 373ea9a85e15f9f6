"""Refinement of network poses against a metric map of the scene (its training frames' depth and poses).

- :mod:`reloc.refine.scene_map`: :class:`SceneMap`, :func:`build_map`, :func:`map_for_frames` (the cached map of a
  dataset's training frames), :class:`MapSettings`.
- :mod:`reloc.refine.refiner`: :class:`Refiner` (multi-start coarse-to-fine GICP of one frame's depth),
  :class:`RefineResult`, :class:`AcceptRule`, :func:`choose_thresholds`.
- :mod:`reloc.refine.features`: ORB keypoints in the map and PnP starts (OpenCV).
- :mod:`reloc.refine.frames`: refinement of a list of dataset frames (evaluation), threshold calibration,
  the ``refine`` config node → :class:`Refiner`.

Names are imported lazily: ``import reloc.refine`` loads nothing.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "SceneMap": "scene_map", "MapSettings": "scene_map", "MapError": "scene_map", "build_map": "scene_map",
    "map_for_frames": "scene_map", "Refiner": "refiner", "RefineResult": "refiner", "AcceptRule": "refiner",
    "choose_thresholds": "refiner", "build_refiner": "frames", "refine_frames": "frames", "calibrate": "frames",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(f"reloc.refine.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module 'reloc.refine' has no attribute {name!r}")
