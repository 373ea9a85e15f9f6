"""The data layer: readers of 7-Scenes, TUM RGB-D and PoseNet-style datasets, the decode-once frame cache,
the data module and the on-device batch preprocessing.

::

    from reloc.data import SevenScenes, TUMRGBD, PoseNetText, build_dataset, CachedFrames, RelocDataModule

Names are imported on first use (``import reloc.data`` stays cheap and loads no Lightning).
"""

from __future__ import annotations

import importlib

#: public name -> the module that defines it
_EXPORTS = {
    "FrameDataset": "reloc.data.schema",
    "SevenScenes": "reloc.data.readers",
    "TUMRGBD": "reloc.data.readers",
    "PoseNetText": "reloc.data.readers",
    "build_dataset": "reloc.data.readers",
    "concat_datasets": "reloc.data.readers",
    "CachedFrames": "reloc.data.cache",
    "RelocDataModule": "reloc.data.datamodule",
    "BatchPreprocessor": "reloc.data.transforms",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'reloc.data' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_EXPORTS))
