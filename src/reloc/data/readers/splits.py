"""The splits the readers and the data module cut from a dataset's frames: time blocks of a TUM sequence, held-out
validation blocks of a training split."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from reloc.data.schema import Frame


#: defaults of :class:`TUMRGBD`'s ``time_blocks`` split (frames per block, held-out period, gap frames)
TUM_TIME_BLOCKS = {"size": 20, "period": 4, "gap": 2}


def resolve_time_blocks(time_blocks, name: str = "time_blocks") -> dict[str, int] | None:
    """Validate a time-block split (``None`` or a mapping ``{size, period, gap}``): :class:`TUMRGBD`'s
    ``time_blocks``, or the data module's ``val_blocks`` (``name``: the key the messages name).

    Missing keys take :data:`TUM_TIME_BLOCKS`; returns the resolved plain ``dict`` (or ``None``).
    Raises ``ValueError`` naming ``<name>.<key>`` and the value for an unknown key, a value
    that is not an integer, ``size < 1``, ``period < 2``, ``gap < 0`` or ``2 * gap >= size``.
    """
    if time_blocks is None:
        return None
    if not isinstance(time_blocks, Mapping):
        raise ValueError(f"{name} must be a mapping {{size: N, period: P, gap: G}} or null, got {time_blocks!r}")
    unknown = [str(k) for k in time_blocks if k not in TUM_TIME_BLOCKS]
    if unknown:
        raise ValueError(
            f"{name}.{unknown[0]}: unknown key (value {time_blocks[unknown[0]]!r}); "
            f"valid keys: {', '.join(TUM_TIME_BLOCKS)}"
        )
    out = dict(TUM_TIME_BLOCKS)
    for key in TUM_TIME_BLOCKS:
        if key not in time_blocks:
            continue
        v = time_blocks[key]
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
            raise ValueError(f"{name}.{key} must be an integer, got {v!r}")
        out[key] = int(v)
    size, period, gap = out["size"], out["period"], out["gap"]
    if size < 1:
        raise ValueError(f"{name}.size must be >= 1 (frames per block), got {size}")
    if period < 2:
        raise ValueError(f"{name}.period must be >= 2 (every period-th block is held out), got {period}")
    if gap < 0:
        raise ValueError(f"{name}.gap must be >= 0, got {gap}")
    if 2 * gap >= size:
        raise ValueError(
            f"{name}.gap must be less than half of {name}.size={size} (2*gap < size, so a "
            f"training block between two held-out blocks keeps a frame), got {gap}"
        )
    return out


def time_block_splits(n: int, size: int, period: int, gap: int) -> dict[str, list[int]]:
    """The ``train`` / ``test`` / ``val`` / ``all`` frame indices of :class:`TUMRGBD`'s time-block split.

    Frames ``0 .. n-1`` (in time order) are cut into blocks of ``size`` (block ``b`` = frames
    ``b*size .. b*size+size-1``, the last may be shorter); block ``b`` is held out when
    ``b % period == period - 1``. Held-out frames are ``test`` (and ``val``, the same list); the
    other frames are ``train``, less the ``gap`` frames of a training block nearest each held-out
    neighbour (its last ``gap`` before one, its first ``gap`` after one).
    """
    held = [(i // size) % period == period - 1 for i in range(n)]
    n_blocks = -(-n // size)
    train = []
    for i in range(n):
        if held[i]:
            continue
        b, pos = divmod(i, size)
        length = min(size, n - b * size)
        before_held = b + 1 < n_blocks and (b + 1) % period == period - 1
        after_held = b >= 1 and (b - 1) % period == period - 1
        if (before_held and pos >= length - gap) or (after_held and pos < gap):
            continue
        train.append(i)
    test = [i for i in range(n) if held[i]]
    return {"train": train, "test": test, "val": list(test), "all": list(range(n))}


def hold_out_blocks(frames: Sequence[Frame], blocks: Mapping) -> tuple[list[Frame], list[Frame]]:
    """Cut a validation split out of training frames by time: ``(kept, held)``.

    The frames (in reader order) are taken sequence by sequence (each run of consecutive frames with one
    ``sequence``), and each sequence is split by :func:`time_block_splits` with ``blocks`` (a resolved
    ``{size, period, gap}``): its held-out blocks go to ``held``, its other frames, less the ``gap`` frames
    next to each held-out block, to ``kept``. A sequence of at most ``(period - 1) * size`` frames has no held-out
    block and is kept whole. Both lists keep the reader's order.
    """
    from itertools import groupby

    kept: list[Frame] = []
    held: list[Frame] = []
    for _, run in groupby(frames, key=lambda f: f.sequence):
        run = list(run)
        split = time_block_splits(len(run), blocks["size"], blocks["period"], blocks["gap"])
        kept += [run[i] for i in split["train"]]
        held += [run[i] for i in split["test"]]
    return kept, held
