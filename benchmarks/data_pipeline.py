"""Data-pipeline benchmark: the cached loader + on-device Kornia encoding/cropping against decoding
and encoding every sample in DataLoader workers with PIL/NumPy.

    python benchmarks/data_pipeline.py [--root SCENE_OR_FLAT_FOLDER] [--batches 20] [--workers 2]

Both paths produce the same thing per batch: 32 random 224x224 crops of 256-short-side frames, colour
normalised and depth MND-encoded. Without --root it uses the rendered benchmark (generated if needed).
Prints a Markdown table; the numbers in docs/benchmarks.md come from this script.
"""

from __future__ import annotations

import argparse
import platform
import time
from datetime import date
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from torch.utils.data import DataLoader, Dataset

from reloc.data.cache import CachedFrames, resized_shape
from reloc.data.readers import SevenScenes
from reloc.data.transforms import BatchPreprocessor

MEAN = np.array([0.485, 0.456, 0.406], np.float32)[:, None, None]
STD = np.array([0.229, 0.224, 0.225], np.float32)[:, None, None]


class DecodeEveryTime(Dataset):
    """The usual per-sample pipeline: PIL decode + resize, NumPy normals/MND, NumPy random crop."""

    def __init__(self, ds: SevenScenes, short_side: int, crop: int, max_depth: float = 10.0, encode: bool = True):
        self.ds, self.short_side, self.crop, self.max_depth, self.encode = ds, short_side, crop, max_depth, encode

    def __len__(self):
        return len(self.ds)

    def __getitem__(self, i):
        f = self.ds.frames[i]
        color = Image.open(f.color_path).convert("RGB")
        depth = Image.open(f.depth_path)
        W, H = color.size
        h, w = resized_shape(H, W, self.short_side)
        color = np.asarray(color.resize((w, h), Image.BILINEAR), np.float32) / 255.0
        d = np.asarray(depth, np.uint16)
        d = np.asarray(Image.fromarray(d).resize((w, h), Image.NEAREST), np.float32)
        d[d == 65535] = 0
        d /= f.depth_scale
        K = f.K.copy()
        K[0] *= w / W
        K[1] *= h / H
        if not self.encode:  # decoding and resizing only
            return torch.from_numpy(np.ascontiguousarray(color.transpose(2, 0, 1))), torch.from_numpy(d)
        # back-project, normals from the cross product of finite differences (valid 3x3 neighbourhood)
        v, u = np.mgrid[0:h, 0:w].astype(np.float32)
        X = (u - K[0, 2]) / K[0, 0] * d
        Y = (v - K[1, 2]) / K[1, 1] * d
        P = np.stack([X, Y, d], -1)
        dx = np.zeros_like(P)
        dy = np.zeros_like(P)
        dx[:, 1:-1] = P[:, 2:] - P[:, :-2]
        dy[1:-1] = P[2:] - P[:-2]
        n = np.cross(dx, dy)
        n /= np.linalg.norm(n, axis=-1, keepdims=True) + 1e-12
        n[n[..., 2] > 0] *= -1
        valid = d > 0
        ok = valid.copy()
        for sy in (-1, 0, 1):
            for sx in (-1, 0, 1):
                ok &= np.roll(np.roll(valid, sy, 0), sx, 1)
        mnd = np.stack([(n[..., 0] + 1) / 2, (n[..., 1] + 1) / 2, np.clip(d / self.max_depth, 0, 1)], 0)
        mnd *= ok[None]
        y0 = np.random.randint(0, h - self.crop + 1)
        x0 = np.random.randint(0, w - self.crop + 1)
        c = (color.transpose(2, 0, 1)[:, y0:y0 + self.crop, x0:x0 + self.crop] - MEAN) / STD
        e = mnd[:, y0:y0 + self.crop, x0:x0 + self.crop]
        return torch.from_numpy(np.ascontiguousarray(c)), torch.from_numpy(np.ascontiguousarray(e, np.float32))


def rate(loader, batches: int, step=None) -> float:
    it = iter(loader)
    next(it)  # warm-up (worker start, first decode of the cache)
    n, t0 = 0, time.perf_counter()
    for _ in range(batches):
        try:
            b = next(it)
        except StopIteration:
            it = iter(loader)
            b = next(it)
        if step is not None:
            b = step(b)
        n += (b["color"] if isinstance(b, dict) else b[0]).shape[0]
    return n / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", help="7-Scenes scene or flat frame folder (default: the rendered benchmark)")
    ap.add_argument("--batches", type=int, default=20)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--workers", type=int, default=2, help="DataLoader workers of the per-sample baseline")
    ap.add_argument("--short-side", type=int, default=256)
    ap.add_argument("--crop", type=int, default=224)
    ap.add_argument("--cache-dir", default="/tmp/reloc-bench-cache")
    args = ap.parse_args()
    torch.manual_seed(0)
    np.random.seed(0)

    if args.root:
        root = Path(args.root)
        ds = SevenScenes(root, "all" if not (root / "TrainSplit.txt").is_file() else "train")
    else:
        from omegaconf import OmegaConf

        from reloc.data.synth import ensure_benchmark
        from reloc.paths import CONF_DIR

        root = ensure_benchmark(OmegaConf.load(CONF_DIR / "synth" / "default.yaml"))
        ds = SevenScenes(root, "train")
    W, H = Image.open(ds.frames[0].color_path).size

    def base_rate(encode: bool) -> float:
        base = DecodeEveryTime(ds, args.short_side, args.crop, encode=encode)
        loader = DataLoader(base, batch_size=args.batch_size, shuffle=True, num_workers=args.workers,
                            persistent_workers=args.workers > 0)
        return rate(loader, args.batches)

    r_base_load = base_rate(False)
    r_base = base_rate(True)

    t0 = time.perf_counter()
    cached = CachedFrames(ds, args.cache_dir, args.short_side)
    t_cache = time.perf_counter() - t0
    pre = BatchPreprocessor(crop_size=args.crop, encoding="mnd", max_depth=10.0)
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    pre.to(device)

    def on_device(b):
        b = {k: (v.to(device, non_blocking=True) if torch.is_tensor(v) else v) for k, v in b.items()}
        out = pre(b, train=True)
        if device.type == "cuda":
            torch.cuda.synchronize()
        return out

    cached_loader = DataLoader(cached, batch_size=args.batch_size, shuffle=True, num_workers=0)
    r_cached_load = rate(cached_loader, args.batches)
    r_cached = rate(cached_loader, args.batches, on_device)

    cpu = platform.processor() or platform.machine()
    print(f"\nData pipeline, {len(ds)} frames of {W}x{H} from {root}, batch {args.batch_size}, "
          f"{args.short_side}-short-side, {args.crop} crops, MND ({date.today()}, {torch.get_num_threads()} threads, {cpu}, device {device})\n")
    print("| pipeline | loading only, samples/s | loading + MND encoding + crop, samples/s |")
    print("|---|---|---|")
    print(f"| per sample in {args.workers} workers: PIL decode + resize, NumPy MND + crop | {r_base_load:.1f} | {r_base:.1f} |")
    print(f"| decode-once cache (memmap), Kornia MND + crop on the batch ({device}) | {r_cached_load:.1f} | {r_cached:.1f} |")
    print(f"\nspeed-up: loading {r_cached_load / r_base_load:.1f}x, end to end {r_cached / r_base:.1f}x; "
          f"building the cache took {t_cache:.1f}s once")


if __name__ == "__main__":
    main()
