"""The data layer: readers of 7-Scenes, TUM RGB-D and PoseNet-style datasets, the decode-once frame cache,
the data module and the on-device batch preprocessing.

::

    from reloc.data import SevenScenes, TUMRGBD, PoseNetText, build_dataset, CachedFrames, RelocDataModule

Names are imported on first use (``import reloc.data`` stays cheap and loads no Lightning).
"""

from __future__ import annotations

from reloc.common.lazy import lazy_names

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
__getattr__, __dir__ = lazy_names(__name__, _EXPORTS)
