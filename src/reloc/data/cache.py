"""Decode-and-resize-once cache for any reader.

The first use of a dataset at a given resolution decodes every frame, resizes it so that its
shorter side is ``short_side`` pixels (colour: antialiased bilinear; depth: nearest neighbour,
so no depth value is invented across edges), and stores the result as memory-mapped arrays:

    <cache_dir>/<key>/color.u8     (N, 3, h, w) uint8
    <cache_dir>/<key>/depth.f32    (N, 1, h, w) float32 metres, 0 = invalid
    <cache_dir>/<key>/meta.json    shapes, frame paths, the key's inputs
    <cache_dir>/<key>/enc-v<V>-<spec>.u16   (N, C, h, w) uint16: the depth encoding of each frame (optional)

``key`` hashes the reader's frame list (paths, file sizes, modification times, depth scale)
and ``short_side``, so a changed dataset or resolution builds a new cache. The folder is built
under a temporary name and renamed into place when complete: an interrupted build is never
mistaken for a cache. Later epochs and runs read uint8/float32 straight from the page cache;
DataLoader workers only index arrays.

**Encode once** (:meth:`CachedFrames.use_encoding`): a frame's depth encoding has no randomness, and
cropping commutes with it (:mod:`reloc.data.transforms` encodes the whole frame, then crops), so it is
computed once per (frame, encoding method, ``max_depth``, ``normal_sigma``, resolution) with the same
:func:`reloc.data.encodings.encode_depth` on the cached depth and ``K``, and stored next to the frames. The file
name holds the spec (:attr:`reloc.data.encodings.EncodingSpec.key`) and :data:`reloc.data.encodings.ENCODING_VERSION`,
and the folder's key holds the frames and the resolution, so a cache built with other settings is never
read; each sample says which spec its ``depth_enc`` has (``depth_enc_spec``), and the batch preprocessor
refuses a spec other than its own. Values are stored as ``uint16``, ``round(v · 65535)``: within
``1 / 131070 ≈ 7.6e-6`` of the float32 encoding (whose values lie in ``[0, 1]``; 0 and 1 exactly), at half the
size of float32; ``uint8`` would move depth by up to 2 cm at ``max_depth`` 10 m.

Intrinsics are scaled with the image: ``fx' = fx·s_x``, ``cx' = (cx + 0.5)·s_x − 0.5`` (pixel
centres at integer coordinates, the convention of Kornia and OpenCV).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import time
import uuid
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from torch.utils.data import DataLoader, Dataset

from reloc.data.io import image_size
from reloc.data.schema import FrameDataset, make_sample
from reloc.data.transforms import ENC_LEVELS, resized_shape, scale_intrinsics
from reloc.data.encodings import ENCODING_VERSION, EncodingSpec

log = logging.getLogger(__name__)

CACHE_VERSION = 1


def resize_frame(color: torch.Tensor, depth: torch.Tensor, K: torch.Tensor, short_side: int | None):
    """Resize one decoded frame (``color`` uint8 (3,H,W), ``depth`` (1,H,W)) and its intrinsics.

    Colour: PIL's bilinear filter, which widens its support when shrinking (antialiased). Depth:
    nearest neighbour on pixel centres (PyTorch's ``nearest-exact``), so every output depth is a
    measured one. Done once per frame when a cache is built, on the CPU.
    """
    H, W = color.shape[-2:]
    h, w = resized_shape(H, W, short_side)
    if (h, w) == (H, W):
        return color, depth, K
    img = Image.fromarray(color.permute(1, 2, 0).contiguous().numpy())  # PIL copies a strided array slowly
    c = torch.from_numpy(np.array(img.resize((w, h), Image.BILINEAR))).permute(2, 0, 1).contiguous()
    rows = np.minimum(((np.arange(h) + 0.5) * H / h).astype(np.int64), H - 1)
    cols = np.minimum(((np.arange(w) + 0.5) * W / w).astype(np.int64), W - 1)
    d = depth[:, torch.from_numpy(rows)][:, :, torch.from_numpy(cols)]
    return c, d, scale_intrinsics(K, w / W, h / H)


class _Resized(Dataset):
    """Decodes and resizes frames of a reader (used by workers while building the cache)."""

    def __init__(self, ds: FrameDataset, short_side: int | None):
        self.ds, self.short_side = ds, short_side

    def __len__(self):
        return len(self.ds)

    def __getitem__(self, i):
        s = self.ds[i]
        c, d, K = resize_frame(s["color"], s["depth"], s["K"], self.short_side)
        return {"i": i, "color": c, "depth": d, "K": K}


def cache_key(ds: FrameDataset, short_side: int | None) -> str:
    h = hashlib.sha1()
    h.update(f"v{CACHE_VERSION}|{type(ds).__name__}|{short_side}|{ds.has_depth}".encode())
    for f in ds.frames:
        for p in (f.color_path, f.depth_path):
            if p is None:
                h.update(b"-")
                continue
            st = os.stat(p)
            h.update(f"{os.path.abspath(p)}|{st.st_size}|{st.st_mtime_ns}|".encode())
        h.update(f"{f.depth_scale}".encode())
    return h.hexdigest()[:16]


class CachedFrames(Dataset):
    """A reader's frames, decoded and resized once into memory-mapped arrays.

    Returns the same sample schema as the reader (see ``reloc.data.schema``), at the cached
    resolution, plus ``index`` (the frame's position in the reader).
    """

    def __init__(self, ds: FrameDataset, cache_dir: str | Path, short_side: int | None = 256, num_workers: int = 0):
        if len(ds) == 0:
            raise ValueError(f"dataset {ds.name!r} has no frames to cache")
        self.ds = ds
        self.short_side = short_side
        self.dir = Path(cache_dir) / cache_key(ds, short_side)
        if not (self.dir / "meta.json").is_file():
            self._build(num_workers)
        meta = json.loads((self.dir / "meta.json").read_text())
        n, h, w = meta["n"], meta["h"], meta["w"]
        self.color = np.memmap(self.dir / "color.u8", np.uint8, "r", shape=(n, 3, h, w))
        self.depth = np.memmap(self.dir / "depth.f32", np.float32, "r", shape=(n, 1, h, w))
        self.K = torch.tensor(meta["K"], dtype=torch.float32)
        self.has_depth = ds.has_depth
        self.encoding: EncodingSpec | None = None
        self.enc: np.memmap | None = None

    # -- encode once ----------------------------------------------------------------------
    def use_encoding(self, spec: EncodingSpec | None, chunk: int = 32) -> None:
        """From now on samples carry ``depth_enc`` (uint16 ``(C, h, w)``, the encoding of the whole frame
        scaled by :data:`~reloc.data.transforms.ENC_LEVELS`) and ``depth_enc_spec`` (``spec.key``), built
        into the cache on first use (see the module docstring); ``None``: no encoding in the samples."""
        self.encoding, self.enc = spec, None
        if spec is None:
            return
        if not self.has_depth:
            self.ds.require_depth(f"the {spec.method!r} depth encoding")
        n, _, h, w = self.depth.shape
        path = self.dir / f"enc-v{ENCODING_VERSION}-{spec.key}.u16"
        if not path.is_file():
            t0 = time.perf_counter()
            tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
            try:
                out = np.memmap(tmp, np.uint16, "w+", shape=(n, spec.channels, h, w))
                with torch.inference_mode():
                    for i in range(0, n, chunk):
                        depth = torch.from_numpy(np.array(self.depth[i:i + chunk]))
                        enc = spec.encode(depth, self.K[i:i + chunk])
                        out[i:i + chunk] = (enc.clamp(0.0, 1.0) * ENC_LEVELS).round().to(torch.int32).numpy()
                out.flush()
                del out
                os.replace(tmp, path)  # another process writing the same encoding gives the same bytes
            except BaseException:
                tmp.unlink(missing_ok=True)
                raise
            log.info("encoded the depth of %d frames of %s (%s) once in %.1fs -> %s", n, self.ds.name, spec.key,
                     time.perf_counter() - t0, path)
        self.enc = np.memmap(path, np.uint16, "r", shape=(n, spec.channels, h, w))

    # -- building -------------------------------------------------------------------------
    def _build(self, num_workers: int) -> None:
        t0 = time.perf_counter()
        ds = self.ds
        W0, H0 = image_size(ds.frames[0].color_path)  # from the header (the build decodes every frame anyway)
        h, w = resized_shape(H0, W0, self.short_side)
        n = len(ds)
        self.dir.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.dir.parent / f".{self.dir.name}.{uuid.uuid4().hex[:8]}.tmp"
        tmp.mkdir()
        try:
            cmap = np.memmap(tmp / "color.u8", np.uint8, "w+", shape=(n, 3, h, w))
            dmap = np.memmap(tmp / "depth.f32", np.float32, "w+", shape=(n, 1, h, w))
            Ks = np.zeros((n, 3, 3), np.float64)
            # its own generator: building a cache must not advance the global RNG (seeded runs stay identical)
            loader = DataLoader(_Resized(ds, self.short_side), batch_size=None, num_workers=num_workers,
                                generator=torch.Generator())
            for s in loader:
                i = s["i"]
                if tuple(s["color"].shape[-2:]) != (h, w):
                    f = ds.frames[i]
                    raise ValueError(
                        f"{f.color_path}: resized to {tuple(s['color'].shape[-2:])}, expected {(h, w)}; "
                        f"all frames of {ds.name!r} must have the same size (the first is {W0}x{H0})"
                    )
                cmap[i] = s["color"].numpy()
                dmap[i] = s["depth"].numpy()
                Ks[i] = s["K"].numpy()
            cmap.flush()
            dmap.flush()
            del cmap, dmap
            meta = {"version": CACHE_VERSION, "n": n, "h": h, "w": w, "short_side": self.short_side,
                    "source_size": [H0, W0], "dataset": ds.name, "reader": type(ds).__name__, "K": Ks.tolist(),
                    "frames": [str(f.color_path) for f in ds.frames]}
            (tmp / "meta.json").write_text(json.dumps(meta))
            try:
                os.replace(tmp, self.dir)
            except OSError:  # another process finished the same cache first
                if not (self.dir / "meta.json").is_file():
                    raise
                shutil.rmtree(tmp, ignore_errors=True)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        log.info("cached %d frames of %s at %dx%d in %.1fs -> %s", n, ds.name, w, h, time.perf_counter() - t0, self.dir)

    # -- access ---------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.ds)

    def __getitem__(self, i: int) -> dict:
        f = self.ds.frames[i]
        s = make_sample(np.array(self.color[i]), np.array(self.depth[i]), f)
        s["K"] = self.K[i]
        s["index"] = i
        if self.enc is not None:
            s["depth_enc"] = torch.from_numpy(np.array(self.enc[i]))
            s["depth_enc_spec"] = self.encoding.key
        return s

    @property
    def frames(self):
        return self.ds.frames

    @property
    def name(self) -> str:
        return self.ds.name

    def require_depth(self, who: str) -> None:
        self.ds.require_depth(who)
