"""Data-pipeline benchmark: the cached loader with the depth encoded once, and with the Kornia encoding of
every batch, against decoding and encoding every sample in DataLoader workers with PIL/NumPy (the baseline).

    python benchmarks/data_pipeline.py [--root SCENE_OR_FLAT_FOLDER] [--batches 20] [--workers 2] [--out FILE]
    python benchmarks/data_pipeline.py --quick [--out /tmp/bench.md]   # small rendered benchmark, 2 batches

Every pipeline produces the same thing per batch: ``--batch-size`` (32) random ``--crop`` (224) crops of
``--short-side`` (256) frames, colour normalised and depth MND-encoded. Without --root it uses the rendered
benchmark (generated if needed; ``--quick``: the smoke experiment's small one). Prints the machine line and
a Markdown table; ``--out FILE`` writes it into ``FILE`` as the ``## Data pipeline`` section.

The rows are :data:`PIPELINES`, the first being the baseline the speed-up column divides by: a new row is one
more :class:`Pipeline`, a key, a label and a function of the :class:`Context` (the reader, the options, the
device, the cache folder) returning ``{"load": samples/s, "full": samples/s}`` (loading only; loading +
encoding + crop) and optionally ``"note"`` (a sentence printed under the table).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
from PIL import Image
from torch.utils.data import DataLoader, Dataset

if str(Path(__file__).resolve().parent) not in sys.path:  # common.py, also when loaded by file location
    sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import apply_defaults, command_line, print_header, rendered_root, write_section  # noqa: E402

from reloc.data.cache import CachedFrames, resized_shape  # noqa: E402
from reloc.data.readers import SevenScenes  # noqa: E402
from reloc.data.transforms import BatchPreprocessor  # noqa: E402

SECTION = "## Data pipeline"
BASELINE = "per-sample PIL decode + resize and NumPy MND + crop in DataLoader workers (the first row)"

MEAN = np.array([0.485, 0.456, 0.406], np.float32)[:, None, None]
STD = np.array([0.229, 0.224, 0.225], np.float32)[:, None, None]

FULL = {"batches": 20, "batch_size": 32, "workers": 2, "short_side": 256, "crop": 224,
        "cache_dir": "/tmp/reloc-bench-cache"}
QUICK = {"batches": 2, "batch_size": 8, "workers": 0, "short_side": 64, "crop": 48, "cache_dir": ""}  # "": temp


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
    """Samples/s over ``batches`` batches of ``loader`` (after one warm-up batch), ``step`` applied to each."""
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


class Context(NamedTuple):
    """What a pipeline measurement gets (a NamedTuple: this file may be loaded without a ``sys.modules`` entry)."""

    ds: SevenScenes  # the frames
    args: argparse.Namespace  # batches, batch_size, workers, short_side, crop
    device: torch.device  # where the batch-level encoding runs
    cache_dir: Path  # the decode-once cache's folder


class Pipeline(NamedTuple):
    key: str
    label: str  # the table row; ``{workers}`` and ``{device}`` are filled in
    run: Callable[[Context], dict]


def per_sample(ctx: Context) -> dict:
    """The baseline: every sample decoded, resized, encoded and cropped in ``--workers`` DataLoader workers."""
    a = ctx.args

    def base_rate(encode: bool) -> float:
        base = DecodeEveryTime(ctx.ds, a.short_side, a.crop, encode=encode)
        loader = DataLoader(base, batch_size=a.batch_size, shuffle=True, num_workers=a.workers,
                            persistent_workers=a.workers > 0)
        return rate(loader, a.batches)

    return {"load": base_rate(False), "full": base_rate(True)}


def on_device_step(pre: BatchPreprocessor, device: torch.device) -> Callable[[dict], dict]:
    def step(b):
        b = {k: (v.to(device, non_blocking=True) if torch.is_tensor(v) else v) for k, v in b.items()}
        out = pre(b, train=True)
        if device.type == "cuda":
            torch.cuda.synchronize()
        return out

    return step


def decode_once(ctx: Context) -> dict:
    """reloc's path: the decode-once memory-mapped cache in the main process, Kornia MND + crop on the batch."""
    a = ctx.args
    t0 = time.perf_counter()
    cached = CachedFrames(ctx.ds, ctx.cache_dir, a.short_side)
    t_cache = time.perf_counter() - t0
    pre = BatchPreprocessor(crop_size=a.crop, encoding="mnd", max_depth=10.0).to(ctx.device)
    loader = DataLoader(cached, batch_size=a.batch_size, shuffle=True, num_workers=0)
    return {"load": rate(loader, a.batches), "full": rate(loader, a.batches, on_device_step(pre, ctx.device)),
            "cache_s": t_cache, "note": f"opening (building, the first time) the cache took {t_cache:.1f}s"}


def encode_once(ctx: Context) -> dict:
    """reloc's default path: the cache also holds each frame's MND encoding (computed once, uint16), so the batch
    preprocessor only crops it with the colour's window (``encoding.precompute: true``)."""
    a = ctx.args
    cached = CachedFrames(ctx.ds, ctx.cache_dir, a.short_side)
    pre = BatchPreprocessor(crop_size=a.crop, encoding="mnd", max_depth=10.0).to(ctx.device)
    t0 = time.perf_counter()
    cached.use_encoding(pre.encoding_spec)
    t_enc = time.perf_counter() - t0
    loader = DataLoader(cached, batch_size=a.batch_size, shuffle=True, num_workers=0)
    return {"load": rate(loader, a.batches), "full": rate(loader, a.batches, on_device_step(pre, ctx.device)),
            "encode_s": t_enc, "note": f"encoding the {len(cached)} frames once took {t_enc:.1f}s"}


#: the table's rows, in order; the first is the baseline
PIPELINES: list[Pipeline] = [
    Pipeline("per_sample", "per sample in {workers} workers: PIL decode + resize, NumPy MND + crop (baseline)",
             per_sample),
    Pipeline("decode_once", "decode-once cache (memmap), Kornia MND of every batch + crop ({device}): before the "
             "encode-once cache", decode_once),
    Pipeline("encode_once", "decode-once cache with the MND encoded once (memmap), crop on the batch ({device}): "
             "reloc's default", encode_once),
]


def load_dataset(root: str | None, quick: bool = False) -> tuple[Path, SevenScenes]:
    """The frames: a 7-Scenes scene (its train split) or flat folder (all frames), else the rendered benchmark."""
    if root:
        root = Path(root)
        return root, SevenScenes(root, "all" if not (root / "TrainSplit.txt").is_file() else "train")
    root = rendered_root(small=quick)
    return root, SevenScenes(root, "train")


def run(args: argparse.Namespace) -> dict:
    """Every :data:`PIPELINES` row: ``{"root", "frames", "size", "device", "rows": [{key, label, load, full,
    speedup_load, speedup_full, ...}]}`` (speed-ups over the first row)."""
    torch.manual_seed(0)
    np.random.seed(0)
    root, ds = load_dataset(args.root, args.quick)
    W, H = Image.open(ds.frames[0].color_path).size
    device = torch.device(args.device)
    with tempfile.TemporaryDirectory() as tmp:
        ctx = Context(ds, args, device, Path(args.cache_dir or tmp))
        rows = []
        for p in PIPELINES:
            print(f"{p.key} ...", file=sys.stderr, flush=True)
            r = p.run(ctx)
            rows.append({"key": p.key, "label": p.label.format(workers=args.workers, device=device.type), **r})
    base = rows[0]
    for r in rows:
        r["speedup_load"] = r["load"] / base["load"]
        r["speedup_full"] = r["full"] / base["full"]
    return {"root": str(root), "frames": len(ds), "size": [W, H], "device": device.type, "rows": rows}


def table(result: dict) -> str:
    lines = ["| pipeline | loading only, samples/s | loading + MND encoding + crop, samples/s | "
             "speed-up over the baseline (loading / end to end) |", "|---|---|---|---|"]
    for i, r in enumerate(result["rows"]):
        up = "baseline" if i == 0 else f"{r['speedup_load']:.1f}x / {r['speedup_full']:.1f}x"
        lines.append(f"| {r['label']} | {r['load']:.1f} | {r['full']:.1f} | {up} |")
    notes = [f"{r['key']}: {r['note']}" for r in result["rows"] if r.get("note")]
    return "\n".join(lines) + ("\n\n" + "; ".join(notes) + "." if notes else "")


def describe(body: str, args, result: dict) -> str:
    W, H = result["size"]
    return (f"{result['frames']} frames of {W}x{H} from `{result['root']}`, batch {args.batch_size}, "
            f"{args.short_side}-short-side images, {args.crop} crops, MND depth, {args.batches} timed batches "
            f"after one warm-up batch, device {result['device']}. The baseline is {BASELINE}.\n\n{body}\n")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", help="7-Scenes scene or flat frame folder (default: the rendered benchmark)")
    ap.add_argument("--batches", type=int, help="timed batches per measurement (default 20)")
    ap.add_argument("--batch-size", type=int, help="default 32")
    ap.add_argument("--workers", type=int, help="DataLoader workers of the per-sample baseline (default 2)")
    ap.add_argument("--short-side", type=int, help="default 256")
    ap.add_argument("--crop", type=int, help="default 224")
    ap.add_argument("--cache-dir", help="the decode-once cache (default /tmp/reloc-bench-cache; --quick: a "
                                        "temporary folder)")
    ap.add_argument("--device", choices=("cpu", "cuda"), default=None, help="default: cuda if available")
    ap.add_argument("--quick", action="store_true", help="small rendered benchmark (160x120), batch 8, 64 short "
                                                         "side, 48 crops, 2 batches, no workers")
    ap.add_argument("--out", type=Path, default=None, help="write the table into this Markdown file's section")
    args = apply_defaults(ap.parse_args(argv), FULL, QUICK)
    args.device = args.device or ("cuda" if torch.cuda.is_available() else "cpu")
    if args.device == "cuda" and not torch.cuda.is_available():
        ap.error("--device cuda: no CUDA GPU on this machine")
    if args.crop > args.short_side:
        ap.error(f"--crop {args.crop} is larger than --short-side {args.short_side}")
    return args


def main(argv: list[str] | None = None) -> str:
    args = parse_args(argv)
    print_header("Data pipeline", BASELINE)
    result = run(args)
    body = table(result)
    print(body)
    if args.out is not None:
        write_section(args.out, SECTION, describe(body, args, result), command_line("data_pipeline.py", argv))
    return body


if __name__ == "__main__":
    main()
