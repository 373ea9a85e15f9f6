"""reloc: RGB-D indoor camera relocalization with dual-stream CNNs (Li et al., IEEE T-ASE).

::

    from reloc import Relocalizer, RelocDataModule, build_model, SceneMap, Refiner

Names are imported on first use (``import reloc`` loads no torch).
"""

from __future__ import annotations

from reloc.common.lazy import lazy_names

__version__ = "0.1.0"

#: public name -> the module that defines it
_EXPORTS = {
    "Relocalizer": "reloc.inference.relocalizer",
    "RelocDataModule": "reloc.data.datamodule",
    "build_model": "reloc.models",
    "SceneMap": "reloc.refine.scene_map",
    "Refiner": "reloc.refine.refiner",
}

__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_names(__name__, _EXPORTS)
