"""The dataset readers by kind (7-Scenes, TUM RGB-D, PoseNet text; :func:`build_dataset`) and their public names.

Every reader is a :class:`~reloc.data.schema.FrameDataset`: ``__init__`` parses the index files into
``self.frames`` and validates everything that can be checked cheaply (files exist, image sizes and
depth modes from the image headers, pose files are rigid 4x4 transforms, split files are well
formed); pixels are decoded only in ``__getitem__``. Bad input raises
:class:`~reloc.data.io.DataError` naming the file and what was expected. Nothing is skipped
silently: frames with INF/NaN poses (7-Scenes) and TUM colour frames without a depth or
ground-truth match are dropped and reported in one :class:`~reloc.data.io.DataWarning`, and
counted in ``self.skipped``.

One module per format (:mod:`.seven_scenes`, :mod:`.tum`, :mod:`.posenet`), the splits (:mod:`.splits`) and what
they share (:mod:`.common`).
"""

from __future__ import annotations

from collections.abc import Sequence

from reloc.data.readers.common import (CAMBRIDGE_FOCAL, CAMBRIDGE_SIZE, SEVEN_SCENES_DEPTH_K, SEVEN_SCENES_SIZE,
                                      TUM_INTRINSICS, TUM_SIZE, SizeCheck, detect_kind, scale_intrinsics)
from reloc.data.readers.posenet import PoseNetText
from reloc.data.readers.seven_scenes import (SevenScenes, list_seven_scenes_frames, seven_scenes_intrinsics,
                                            seven_scenes_sequences)
from reloc.data.readers.splits import TUM_TIME_BLOCKS, hold_out_blocks, resolve_time_blocks, time_block_splits
from reloc.data.readers.tum import TUMRGBD, TUMFrame, list_tum_frames, tum_intrinsics
from reloc.data.schema import FrameDataset

__all__ = ["SEVEN_SCENES_DEPTH_K", "SEVEN_SCENES_SIZE", "TUM_INTRINSICS", "TUM_SIZE", "CAMBRIDGE_FOCAL",
           "CAMBRIDGE_SIZE", "scale_intrinsics", "detect_kind", "SizeCheck", "seven_scenes_sequences",
           "list_seven_scenes_frames", "seven_scenes_intrinsics", "SevenScenes", "TUMFrame", "list_tum_frames",
           "tum_intrinsics", "TUMRGBD", "TUM_TIME_BLOCKS", "resolve_time_blocks", "time_block_splits",
           "hold_out_blocks", "PoseNetText", "concat_datasets", "build_dataset", "DATASET_KINDS"]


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
