"""LightningDataModule over any reader, with the decode-once cache.

Splits (documented choice):

- ``train``: the dataset's training split (7-Scenes ``TrainSplit.txt``, PoseNet ``dataset_train.txt``).
- ``val``: ``val_split: auto`` takes the dataset's validation split when it has one (the rendered
  benchmark writes ``ValSplit.txt``, a separate normal-condition sequence, and ``val_root`` names a folder).
  A dataset without one (7-Scenes and Cambridge have no validation set) gets, with ``val_blocks:
  {size, period, gap}``, a validation split cut out of its training frames by time
  (:func:`~reloc.data.readers.hold_out_blocks`: in each training sequence every ``period``-th block of
  ``size`` consecutive frames is held out, and ``gap`` frames on either side of it are dropped, so no
  training frame is a near-copy of a validation frame); the training split loses those frames. Without
  ``val_blocks`` the validation frames are the test frames (:meth:`RelocDataModule.val_is_test`), as in the
  7-Scenes and PoseNet repositories: nothing may then be chosen by validation. Set ``val_split`` to a
  split name to choose explicitly.
- ``test``: the test split, all conditions; each sample carries its ``condition`` so metrics are
  reported per condition.

TUM RGB-D sequences have no split files. Either give ``root`` (train) and ``test_root`` (and
optionally ``val_root``) as separate sequence folders, each read whole; or give one ``root`` and
``reader_kwargs.time_blocks`` (``conf/data/tum_blocks.yaml``) to split that recording by time
(:class:`~reloc.data.readers.TUMRGBD`): ``train`` and ``test`` are the reader's time-block
splits of ``root``, and ``val`` is ``test`` (``val_split: auto``; set ``val_split`` to name
another). time_blocks with ``test_root`` or ``val_root`` is an error, and so is a TUM setting with
neither ``test_root`` nor time_blocks (which would test on the training frames).

With ``source: rendered`` the benchmark of ``synth`` is rendered on first use into ``render_dir``
(default ``$RELOC_CACHE/rendered``); giving ``root`` instead reads that folder (any 7-Scenes-layout
scene, e.g. one rendered earlier with ``python -m reloc.data.synth out=...``).

The loaders carry raw uint8 colour and metric depth at the cached resolution; the crops run on the
batch on the device (``reloc.data.transforms``). The depth encoding is computed once per frame into the
cache when :meth:`RelocDataModule.use_encoding` names it (``encoding.precompute: true``, the default:
training and evaluation set it to the model's encoding), and otherwise on the batch on the device.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import lightning as L
import torch
from torch.utils.data import DataLoader, Sampler

from reloc.data.cache import CachedFrames
from reloc.data.encodings import EncodingSpec
from reloc.common.paths import cache_root
from reloc.common.timing import PhaseClock

log = logging.getLogger(__name__)


class EpochSampler(Sampler[int]):
    """Random order of ``n`` samples that depends on ``(seed, epoch)`` only, and that can start inside an epoch.

    Epoch ``e`` visits ``torch.randperm(n)`` of a generator seeded with ``seed`` and ``e`` (never the global RNG,
    so nothing else a run draws shifts it); each ``iter()`` starts the next epoch, from the ``start``-th sample of
    :meth:`load_state_dict` (what a run killed there had not seen yet). ``len()`` is always ``n`` (Lightning counts
    the batches of the resumed epoch from its checkpoint).
    """

    def __init__(self, n: int, seed: int = 0):
        self.n, self.seed = int(n), int(seed)
        self.epoch, self.start = 0, 0
        #: ``(epoch, start)`` of the running ``iter()``
        self.running = (0, 0)

    def __len__(self) -> int:
        return self.n

    def state_dict(self) -> dict[str, int]:
        """Where the next ``iter()`` starts: ``{"epoch", "start"}``."""
        return {"epoch": self.epoch, "start": self.start}

    def load_state_dict(self, state: dict[str, int]) -> None:
        self.epoch, self.start = int(state["epoch"]), int(state["start"])

    def __iter__(self):
        g = torch.Generator().manual_seed(self.seed * 1_000_003 + self.epoch)
        order = torch.randperm(self.n, generator=g).tolist()[self.start:]
        self.running = (self.epoch, self.start)
        self.epoch, self.start = self.epoch + 1, 0
        return iter(order)


class ResumableLoader(DataLoader):
    """A training loader over :class:`EpochSampler` that Lightning checkpoints and restores itself (a loader with
    ``state_dict``/``load_state_dict`` is stateful to Lightning: its state goes into every checkpoint and is loaded
    back when ``fit`` resumes from one): the sampler's position after the batches this loader has handed out, so
    a killed run continues exactly. Under DDP Lightning puts its own sampler in: nothing is saved."""

    #: batches handed out by the running ``iter()`` (counted here: worker processes fetch indices ahead)
    handed_out = 0

    def __iter__(self):
        self.handed_out = 0
        for batch in super().__iter__():
            self.handed_out += 1
            yield batch

    def state_dict(self) -> dict[str, int]:
        if not isinstance(self.sampler, EpochSampler):
            return {}
        epoch, start = self.sampler.running
        batches = start // self.batch_size + self.handed_out
        if batches >= len(self):  # saved at the end of an epoch: the next one starts
            epoch, batches = epoch + 1, 0
        return {"epoch": epoch, "start": batches * self.batch_size}

    def load_state_dict(self, state: dict[str, int]) -> None:
        if state and isinstance(self.sampler, EpochSampler):
            self.sampler.load_state_dict(state)


def resumable_loader(dataset, batch_size: int, seed: int, **kwargs) -> ResumableLoader:
    """A shuffling training loader over :class:`EpochSampler`, resumed exactly from a checkpoint
    (:class:`ResumableLoader`); its own generator, so starting it draws nothing from the global RNG either."""
    return ResumableLoader(dataset, batch_size=batch_size, sampler=EpochSampler(len(dataset), seed),
                           generator=torch.Generator().manual_seed(seed), **kwargs)


def precomputed_encoding(module, precompute: bool = True) -> EncodingSpec | None:
    """The encoding a data module should precompute for a stage ``module`` (its preprocessor's spec; ``None``
    for an RGB-only model or with ``precompute=False``, the config's ``encoding.precompute``)."""
    return module.preprocess.encoding_spec if precompute else None


class RelocDataModule(L.LightningDataModule):
    """The train / val / test frames of one dataset, decoded and resized once, as loaders of raw batches.

    A batch (collated :class:`~reloc.data.schema.FrameDataset` samples, ``B`` frames): ``color`` ``(B, 3, H, W)``
    uint8 RGB, ``depth`` ``(B, 1, H, W)`` float32 metres (0 = invalid), ``K`` ``(B, 3, 3)`` float32 pixels at that
    resolution, ``pose`` ``(B, 7)`` ``x y z`` metres + unit quaternion ``qw qx qy qz`` (camera-to-world), and the
    lists ``path``, ``sequence``, ``condition``, ``index`` ``(B,)``; with a precomputed encoding also ``depth_enc``
    ``(B, C, H, W)`` uint16 (:meth:`use_encoding`). ``H, W``: the stored size resized so that its short side is
    ``short_side`` pixels.

    Args (the keys of ``conf/data/base.yaml``):
        source: the reader, ``rendered``, ``7scenes``, ``tum`` or ``posenet`` (:data:`reloc.data.readers.DATASET_KINDS`).
        root, test_root, val_root: the dataset folder, and separate folders of the test and validation split (TUM).
        synth, render_dir: ``source=rendered``: the benchmark's :class:`~reloc.data.synth.config.SynthConfig` and
            where it is rendered (default ``$RELOC_CACHE/rendered``).
        reader_kwargs: more arguments of the reader (``intrinsics=``, ``max_dt=`` seconds, ``time_blocks=``).
        train_split, val_split, test_split: the reader's split names (``val_split: auto``: see the module docstring).
        val_blocks: ``{size, period, gap}`` frames: a validation split held out of the training frames.
        short_side: the short image side in pixels frames are resized to once (``None``: as stored).
        batch_size, eval_batch_size: frames per training batch, and per evaluation batch (default ``batch_size``).
        num_workers: DataLoader workers.
        cache, cache_dir: decode once into a memory-mapped cache (default folder ``$RELOC_CACHE/frames``).
        pin_memory: ``auto`` (when there is a CUDA GPU), ``True`` or ``False``.
        seed: the training order of every epoch (:class:`EpochSampler`).
    """

    def __init__(
        self,
        source: str = "rendered",
        root: str | None = None,
        test_root: str | None = None,
        val_root: str | None = None,
        synth: Any = None,
        render_dir: str | None = None,
        reader_kwargs: dict | None = None,
        train_split: str = "train",
        val_split: str = "auto",
        test_split: str = "test",
        val_blocks: dict | None = None,
        short_side: int | None = 256,
        batch_size: int = 32,
        eval_batch_size: int | None = None,
        num_workers: int = 0,
        cache: bool = True,
        cache_dir: str | None = None,
        pin_memory: bool | str = "auto",
        seed: int = 0,
    ):
        super().__init__()
        self.source = source
        self.root = root
        self.test_root = test_root
        self.val_root = val_root
        self.synth = synth
        self.render_dir = render_dir
        self.reader_kwargs = dict(reader_kwargs or {})
        self.splits = {"train": train_split, "val": val_split, "test": test_split}
        from reloc.data.readers import resolve_time_blocks

        self.val_blocks = resolve_time_blocks(dict(val_blocks) if val_blocks is not None else None, "data.val_blocks")
        self.short_side = short_side
        self.batch_size = batch_size
        self.eval_batch_size = eval_batch_size or batch_size
        self.num_workers = num_workers
        self.cache = cache
        self.cache_dir = Path(cache_dir) if cache_dir else cache_root() / "frames"
        if pin_memory not in ("auto", True, False):
            raise ValueError(f"data.pin_memory={pin_memory!r}: expected auto, true or false")
        # auto: pinned host memory when there is a CUDA GPU, so Lightning copies each batch without blocking
        self.pin_memory = torch.cuda.is_available() if pin_memory == "auto" else pin_memory
        self.datasets: dict[str, Any] = {}
        self._cut: tuple | None = None  # (training reader, kept frames, held-out frames) of val_blocks
        self._scene_root: Path | None = None
        self.encoding: EncodingSpec | None = None
        self.seed = int(seed)
        #: seconds of the data work (:class:`~reloc.common.timing.PhaseClock`): ``render_benchmark`` (or
        #: ``find_benchmark`` when it was rendered before), ``frame_cache`` (reading a split, decoding and resizing
        #: it into the cache or opening the cache) and ``depth_encoding``; ``reloc.train`` times its stages on it too
        self.clock = PhaseClock()

    def use_encoding(self, spec: EncodingSpec | None) -> None:
        """Samples of every split carry the precomputed ``spec`` encoding of their frame (encoded once into the
        cache, :meth:`CachedFrames.use_encoding`); ``None``: none (the preprocessor encodes on the device).
        Without the cache (``cache: false``) there is nothing to store it in: the preprocessor encodes."""
        self.encoding = spec
        with self.clock.phase("depth_encoding"):
            for ds in self.datasets.values():
                if isinstance(ds, CachedFrames):
                    ds.use_encoding(spec)

    # -- datasets ---------------------------------------------------------------------------
    @property
    def scene_root(self) -> Path:
        """The dataset folder (for the rendered benchmark: generated on first use)."""
        if self._scene_root is None:
            if self.source == "rendered" and not self.root:
                from reloc.data.synth import benchmark_folder, ensure_benchmark

                if self.synth is None:
                    raise ValueError("data.source=rendered needs a data.synth config (see conf/synth/default.yaml)")
                out = Path(self.render_dir).expanduser() if self.render_dir else None
                cached = (benchmark_folder(self.synth, out) / "benchmark.json").is_file()
                with self.clock.phase("find_benchmark" if cached else "render_benchmark"):
                    self._scene_root = Path(ensure_benchmark(self.synth, out))
            else:
                if not self.root:
                    raise ValueError(f"data.root is required for data.source={self.source!r} (the dataset folder)")
                self._scene_root = Path(self.root).expanduser()
        return self._scene_root

    @property
    def reader_kind(self) -> str:
        return "7scenes" if self.source == "rendered" else self.source

    def _split_name(self, stage: str) -> str:
        split = self.splits[stage]
        if stage == "val" and split == "auto":
            root = self.val_root or self.scene_root
            return "val" if self.reader_kind == "7scenes" and (Path(root) / "ValSplit.txt").is_file() else "test"
        return split

    def val_is_test(self) -> bool:
        """Whether the validation frames are the test frames (``val_split: auto`` on a dataset without a validation
        split and without ``val_blocks``: 7-Scenes without ``ValSplit.txt``, a TUM time-block split)."""
        return not self.val_from_train and self.root_and_split("val") == self.root_and_split("test")

    @property
    def val_from_train(self) -> bool:
        """Whether the validation split is cut out of the training frames (``val_blocks`` given, ``val_split:
        auto``, and the dataset has no validation split of its own: no ``ValSplit.txt``, no ``val_root``)."""
        if self.val_blocks is None or self.splits["val"] != "auto" or self.val_root:
            return False
        return self._split_name("val") != "val"

    def _held_out(self, stage: str):
        """The ``train`` or ``val`` frames of :attr:`val_from_train`: the reader's training split cut by
        :func:`~reloc.data.readers.hold_out_blocks`."""
        from reloc.data.readers import build_dataset, hold_out_blocks
        from reloc.data.schema import FrameDataset

        root, split = self.root_and_split("train")
        if self._cut is None:  # the training split is read once for both of its parts
            reader = build_dataset(self.reader_kind, root, split, **self.reader_kwargs)
            self._cut = (reader, *hold_out_blocks(reader.frames, self.val_blocks))
        reader, kept, held = self._cut
        frames = {"train": kept, "val": held}[stage]
        if not frames:
            lengths = {}
            for f in reader.frames:
                lengths[f.sequence] = lengths.get(f.sequence, 0) + 1
            b = self.val_blocks
            raise ValueError(
                f"data.val_blocks={b}: the {stage} split cut from the training split {split!r} of {root} is empty "
                f"(training sequences and their frames: {lengths}); a block is held out only in a sequence of more "
                f"than period - 1 = {b['period'] - 1} blocks of size {b['size']}: use a smaller data.val_blocks.size "
                "or .period, or data.val_blocks=null (validation on the test split)"
            )
        ds = FrameDataset(frames, f"{reader.name} ({stage} blocks of {split!r})")
        ds.has_depth = reader.has_depth
        return ds

    @property
    def tum_time_blocks(self) -> bool:
        """Whether this is one TUM sequence split by time (``reader_kwargs.time_blocks`` given)."""
        return self.reader_kind == "tum" and self.reader_kwargs.get("time_blocks") is not None

    def root_and_split(self, stage: str) -> tuple[Path, str]:
        """The folder and reader split of ``stage`` (TUM: see the module docstring)."""
        if self.tum_time_blocks:
            if self.test_root or self.val_root:
                given = "data.test_root" if self.test_root else "data.val_root"
                raise ValueError(
                    f"data.reader_kwargs.time_blocks splits the one TUM sequence data.root by time; {given} "
                    f"(a separate sequence folder) cannot be combined with it: set {given}=null or drop "
                    "data.reader_kwargs.time_blocks"
                )
            return self.scene_root, self._split_name(stage)
        own_root = self.test_root or (stage == "val" and self.val_root)
        if self.reader_kind == "tum" and stage != "train" and not own_root:
            raise ValueError(
                f"data.source=tum: the {stage} split needs data.test_root (a separate TUM sequence folder) or "
                "data.reader_kwargs.time_blocks (a time-block split of data.root, e.g. data=tum_blocks); "
                f"without either the {stage} frames would be the training frames"
            )
        root = {"train": self.scene_root, "val": self.val_root or self.test_root, "test": self.test_root}[stage]
        root = Path(root) if root else self.scene_root
        return root, "all" if self.reader_kind == "tum" else self._split_name(stage)

    def dataset(self, stage: str):
        """The (cached) dataset of ``stage`` in ``train``, ``val``, ``test``."""
        if stage not in self.datasets:
            with self.clock.phase("frame_cache"):
                self.datasets[stage] = self._build_dataset(stage)
        return self.datasets[stage]

    def _build_dataset(self, stage: str):
        """The dataset of ``stage``: read, and (``cache``) decoded and resized into the frame cache or opened there,
        with its precomputed encoding."""
        from reloc.data.readers import build_dataset

        root, split = self.root_and_split(stage)
        if stage in ("train", "val") and self.val_from_train:
            ds = self._held_out(stage)
            split = f"{split} ({'kept' if stage == 'train' else 'held-out'} blocks of data.val_blocks)"
        else:
            ds = build_dataset(self.reader_kind, root, split, **self.reader_kwargs)
        if len(ds) == 0:
            raise ValueError(f"{root}: split {split!r} of the {self.reader_kind} reader has no frames")
        if self.cache:
            ds = CachedFrames(ds, self.cache_dir, self.short_side, num_workers=self.num_workers)
            with self.clock.phase("depth_encoding"):
                ds.use_encoding(self.encoding)
        log.info("%s: %d frames (%s split %r of %s)", stage, len(ds), self.reader_kind, split, root)
        return ds

    @property
    def has_depth(self) -> bool:
        return bool(self.dataset("train").has_depth)

    def setup(self, stage: str | None = None) -> None:
        wanted = {"fit": ("train", "val"), "validate": ("val",), "test": ("test",), "predict": ("test",)}
        stages = wanted.get(stage, ("train", "val", "test"))
        for s in stages:  # configuration errors first, before any frame is decoded
            if s not in self.datasets:
                self.root_and_split(s)
        for s in stages:
            self.dataset(s)

    # -- loaders ----------------------------------------------------------------------------
    def _loader(self, stage: str, shuffle: bool, batch_size: int) -> DataLoader:
        kwargs = dict(num_workers=self.num_workers, persistent_workers=self.num_workers > 0,
                      pin_memory=self.pin_memory, drop_last=False)
        if shuffle:
            return resumable_loader(self.dataset(stage), batch_size, self.seed, **kwargs)
        # (starting an evaluation loader draws a seed from the global RNG; last.ckpt is saved after validation, so
        # a resumed run has those draws behind it, as the uninterrupted run; an own generator here would break
        # the pickling of ddp_spawn)
        return DataLoader(self.dataset(stage), batch_size=batch_size, shuffle=False, **kwargs)

    def train_dataloader(self) -> DataLoader:
        """Shuffled by :class:`EpochSampler` (seed ``seed``): the order of every epoch is fixed by the seed; a
        resumed ``fit`` starts inside one (:class:`ResumableLoader`)."""
        return self._loader("train", True, self.batch_size)

    def train_eval_dataloader(self) -> DataLoader:
        """Training frames in order, for computing features once (stage two)."""
        return self._loader("train", False, self.eval_batch_size)

    def val_dataloader(self) -> DataLoader:
        return self._loader("val", False, self.eval_batch_size)

    def test_dataloader(self) -> DataLoader:
        return self._loader("test", False, self.eval_batch_size)

    predict_dataloader = test_dataloader
