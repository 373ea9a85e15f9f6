"""Inference latency per frame at batch 1: ``Relocalizer.predict`` on each backend against today's eager path,
for the dual-stream network (MND depth) at the CPU default input and at the paper's 224 crops.

    python benchmarks/latency.py [--ckpt outputs/default/finetune_all/final.ckpt] [--sizes 96x128 224]
                                 [--runs 50] [--warmup 5] [--out docs/benchmarks.md]
    python benchmarks/latency.py --quick [--out /tmp/bench.md]   # tiny backbone, crop 32, 2 runs: seconds

A crop ``h x w`` is taken from frames resized to the short side :func:`common.short_side_for` gives:
96x128 from 112 (the CPU default), 224 from 256 (the paper's). ``--ckpt``: a trained stage-three
checkpoint (the main job's), whose weights are loaded into the module of every crop size (the network is
fully convolutional up to its global pooling, so the same weights run at 224); without it the module is
built untrained from ``--backbone`` (latency does not depend on the weights). Each row times, per frame
(:data:`MEASUREMENTS`, one column each, in this order):

- **network, eager**: ``module.model`` alone on the preprocessed inputs, under ``torch.inference_mode``;
- **Relocalizer.predict** with ``backend=eager`` (**the baseline**: the path before the backends existed),
  ``torchscript`` and ``onnx`` (:mod:`reloc.inference.backends`; ``auto`` picks ``onnx`` on a CPU): the whole API call
  on a raw ``--frame``-sized (640x480) uint8 colour image and metric depth: input checks, the PIL resize to
  the short side, the Kornia MND encoding of the whole frame, the centre crop, the network, the pose as numpy.

A new column is one more :class:`Measurement` in :data:`MEASUREMENTS`: a key, a column title and a function
of the :class:`Context` returning ``(median, p90)`` in milliseconds (:func:`common.time_calls`) or ``None``
(shown as ``-``).

Rows for the CPU and, when there is one, the GPU (``torch.cuda.synchronize`` around every timed call; the
``onnx`` backend needs onnxruntime-gpu there, else ``-``). After ``--warmup`` untimed calls, each of
``--runs`` calls is timed on its own: the table gives the median and the 90th percentile in milliseconds,
and the frame rate of the fastest backend at its median. Prints the machine line and a Markdown table;
``--out FILE`` also writes it into ``FILE`` as the ``## Inference latency`` section (replacing that section
if there is one, else appended), with the command, the machine line (:func:`common.machine`) and the date.
"""

from __future__ import annotations

import argparse
import sys
import warnings
from collections.abc import Callable
from typing import NamedTuple
from pathlib import Path

import numpy as np
import torch
from omegaconf import OmegaConf

if str(Path(__file__).resolve().parent) not in sys.path:  # common.py, also when loaded by file location
    sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import (apply_defaults, command_line, crop_label, machine, parse_crop, print_header,  # noqa: E402
                    short_side_for, time_calls, write_section)
from common import replace_section as _replace  # noqa: E402

from reloc.common.paths import CONF_DIR  # noqa: E402
from reloc.inference.relocalizer import Relocalizer  # noqa: E402
from reloc.experiment.stages.modules import FinetuneAllStage  # noqa: E402

SECTION = "## Inference latency"
BASELINE = "`Relocalizer.predict` with the eager PyTorch backend (the path before reloc.inference.backends)"

FULL = {"sizes": [(96, 128), (224, 224)], "runs": 50, "warmup": 5, "backbone": "efficientnet_lite0",
        "frame": (640, 480)}
QUICK = {"sizes": [(32, 32)], "runs": 2, "warmup": 1, "backbone": "tiny", "frame": (64, 48)}


def build_module(crop, backbone: str, ckpt: Path | None = None) -> FinetuneAllStage:
    """The stage-three dual-stream module (MND depth) at crop ``crop`` (``int`` or ``(h, w)``): untrained
    ``backbone``, or the model of the checkpoint ``ckpt`` with its weights."""
    crop = (crop, crop) if isinstance(crop, int) else tuple(crop)
    if ckpt is not None:
        from reloc.experiment.checkpoints import load_module

        src = load_module(Path(ckpt))
        hp = src.hparams
        module = FinetuneAllStage(model=hp["model"], encoding=hp["encoding"], loss=hp["loss"], crop=list(crop),
                                  short_side=short_side_for(crop))
        module.load_state_dict(src.state_dict())
        return module.eval()
    model = OmegaConf.to_container(OmegaConf.load(CONF_DIR / "model" / "dual_stream.yaml"))
    model["backbone"] = backbone
    model["pretrained"] = None  # untrained weights: the timing does not depend on them
    loss = OmegaConf.to_container(OmegaConf.load(CONF_DIR / "loss" / "euclidean.yaml"))
    enc = OmegaConf.to_container(OmegaConf.load(CONF_DIR / "encoding" / "mnd.yaml"))
    return FinetuneAllStage(model=model, encoding=enc, loss=loss, crop=list(crop),
                            short_side=short_side_for(crop)).eval()


def short_side_of(crop) -> int:
    """The frames' short side of ``crop`` (``int`` or ``(h, w)``): 112 -> 128, 224 -> 256, 96x128 -> 112."""
    return short_side_for((crop, crop) if isinstance(crop, int) else tuple(crop))


def raw_frame(w: int, h: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A textured ``(h, w, 3)`` uint8 colour image, a smooth depth map (metres, with holes) and a 7-Scenes-like K."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    color = np.stack([120 + 80 * np.sin(x / (9 + c) + c) * np.cos(y / 11) + rng.normal(0, 10, (h, w))
                      for c in range(3)], -1)
    depth = 1.5 + 0.8 * np.sin(x / 60) + 0.5 * np.cos(y / 45) + rng.normal(0, 0.01, (h, w))
    depth[rng.uniform(size=(h, w)) < 0.05] = 0.0
    K = np.array([[585.0 * w / 640, 0, 320.0 * w / 640], [0, 585.0 * h / 480, 240.0 * h / 480], [0, 0, 1]])
    return np.clip(color, 0, 255).astype(np.uint8), depth.astype(np.float32), K


class Context(NamedTuple):
    """What a measurement of one crop size on one device gets (a NamedTuple, not a dataclass: the tests load
    this file by its location, without a ``sys.modules`` entry, which dataclasses need)."""

    crop: tuple[int, int]
    device: torch.device
    module: FinetuneAllStage  # the stage-three module on ``device``, eval mode
    inputs: tuple[torch.Tensor, ...]  # the network's preprocessed inputs, on ``device``
    color: np.ndarray  # the raw frame (uint8 colour, metric depth, K) for Relocalizer.predict
    depth: np.ndarray
    K: np.ndarray
    args: argparse.Namespace  # runs, warmup, backbone, frame, ckpt

    def time(self, fn: Callable[[], object], device: torch.device | None = None) -> tuple[float, float]:
        return time_calls(fn, self.args.runs, self.args.warmup, self.device if device is None else device)


class Measurement(NamedTuple):
    key: str  # the row dict's key
    title: str  # the table column
    run: Callable[[Context], tuple[float, float] | None]


def network(ctx: Context) -> tuple[float, float]:
    def call():
        with torch.inference_mode():
            return ctx.module.model(*ctx.inputs)

    return ctx.time(call)


def predict_with(backend: str) -> Callable[[Context], tuple[float, float] | None]:
    """``Relocalizer.predict`` on the raw frame with ``backend`` (``None`` where the backend cannot run here)."""

    def run(ctx: Context) -> tuple[float, float] | None:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                reloc = Relocalizer(ctx.module, short_side_of(ctx.crop), device=ctx.device, backend=backend)
        except ValueError as e:  # e.g. onnx on a GPU without onnxruntime-gpu
            print(f"  {backend}: not measured ({e})", file=sys.stderr)
            return None
        return ctx.time(lambda: reloc.predict(ctx.color, ctx.depth, ctx.K))

    return run


#: the table's timed columns, in order; ``predict_eager`` is the baseline
MEASUREMENTS: list[Measurement] = [
    Measurement("network", "network alone, eager", network),
    Measurement("predict_eager", "Relocalizer.predict, eager (baseline)", predict_with("eager")),
    Measurement("predict_torchscript", "Relocalizer.predict, TorchScript", predict_with("torchscript")),
    Measurement("predict_onnx", "Relocalizer.predict, ONNX Runtime", predict_with("onnx")),
]


def context(crop, device: torch.device, args) -> Context:
    torch.manual_seed(0)
    module = build_module(crop, args.backbone, args.ckpt).to(device)
    reloc = Relocalizer(module, short_side_of(crop), device=device, backend="eager")
    w, h = args.frame
    color, depth, K = raw_frame(w, h)
    batch, _ = reloc.prepare(color, depth, K)
    batch = {k: v.to(device) for k, v in batch.items()}
    with torch.inference_mode():
        inputs = tuple(module.net_inputs(module.preprocess(batch, train=False)))
    return Context(tuple(crop), device, module, inputs, color, depth, K, args)


def measure(crop, device: torch.device, args, tmp: Path | None = None) -> dict[str, tuple[float, float] | None]:
    """Every :data:`MEASUREMENTS` latency of one crop size on one device: ``{key: (median, p90) or None}``."""
    ctx = context((crop, crop) if isinstance(crop, int) else tuple(crop), device, args)
    return {m.key: m.run(ctx) for m in MEASUREMENTS}


def table(rows: list[tuple[tuple[int, int], str, dict]]) -> str:
    def cell(v):
        return "-" if v is None else f"{v[0]:.1f} / {v[1]:.1f}"

    lines = ["| crop (short side) | device | " + " | ".join(m.title for m in MEASUREMENTS)
             + " | fastest predict: frames/s |", "|---|---|" + "---|" * (len(MEASUREMENTS) + 1)]
    for crop, dev, r in rows:
        timed = {k: v for k, v in r.items() if k.startswith("predict_") and v is not None}
        best = min(timed, key=lambda k: timed[k][0]) if timed else None
        rate = f"{1000.0 / timed[best][0]:.1f} ({best[len('predict_'):]})" if best else "-"
        lines.append(f"| {crop_label(crop)} ({short_side_of(crop)}) | {dev} | "
                     + " | ".join(cell(r.get(m.key)) for m in MEASUREMENTS) + f" | {rate} |")
    return "\n".join(lines)


def describe(body: str, args) -> str:
    w, h = args.frame
    weights = f"the trained checkpoint `{args.ckpt}`" if args.ckpt else f"{args.backbone}, untrained weights"
    return (f"Dual-stream network ({weights}), MND depth, batch 1; Relocalizer.predict on a {w}x{h} frame. "
            f"Median / 90th percentile in milliseconds over {args.runs} runs after {args.warmup} warm-up runs; the "
            f"baseline is {BASELINE}.\n\n{body}\n\n"
            "`network alone` times the network on the preprocessed inputs; each `Relocalizer.predict` column is the "
            "whole API call (input checks, the PIL resize, the Kornia MND encoding of the whole frame, the centre "
            "crop, the network on that backend, the pose as numpy), what `python -m reloc.predict` does per frame. "
            "TorchScript is traced and frozen (batch norm folded), ONNX Runtime runs the `torch.export`-based "
            "export with as many threads as torch (`reloc.inference.backends`).\n")


def replace_section(text: str, new: str) -> str:
    """``text`` with its ``## Inference latency`` section (up to the next ``## `` heading) replaced by ``new``,
    or ``new`` appended when it has none."""
    return _replace(text, new, SECTION)


def _frame(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--frame {text!r}: expected WxH, e.g. 640x480") from None
    return w, h


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=parse_crop, nargs="+", help="crops N or HxW; default 96x128 224")
    ap.add_argument("--ckpt", type=Path, default=None, help="a trained stage-three checkpoint (default: untrained)")
    ap.add_argument("--runs", type=int, help="timed calls per measurement (default 50)")
    ap.add_argument("--warmup", type=int, help="untimed calls first (default 5)")
    ap.add_argument("--backbone", help="any reloc backbone: efficientnet_lite0 (the CPU default), googlenet "
                                       "(the paper's), tiny")
    ap.add_argument("--frame", type=_frame, help="raw frame size WxH for Relocalizer.predict (default 640x480)")
    ap.add_argument("--devices", nargs="+", default=None, help="cpu and/or cuda (default: cpu, and cuda if available)")
    ap.add_argument("--quick", action="store_true",
                    help="tiny backbone, crop 32, 64x48 frame, 2 runs: a check in seconds")
    ap.add_argument("--out", type=Path, default=None, help="write the table into this Markdown file's latency section")
    args = apply_defaults(ap.parse_args(argv), FULL, QUICK)
    if args.runs < 1 or args.warmup < 0:
        ap.error("--runs must be >= 1 and --warmup >= 0")
    args.devices = args.devices or (["cpu", "cuda"] if torch.cuda.is_available() else ["cpu"])
    if "cuda" in args.devices and not torch.cuda.is_available():
        ap.error("--devices cuda: no CUDA GPU on this machine")
    return args


def run(args: argparse.Namespace) -> list[tuple[tuple[int, int], str, dict]]:
    """``(crop, device, measure(...))`` for every crop size and device of ``args``."""
    rows = []
    for crop in args.sizes:
        for dev in args.devices:
            print(f"crop {crop_label(crop)} (short side {short_side_of(crop)}) on {dev} ...", file=sys.stderr, flush=True)
            rows.append((crop, dev, measure(crop, torch.device(dev), args)))
    return rows


def main(argv: list[str] | None = None) -> str:
    args = parse_args(argv)
    print_header("Inference latency", BASELINE)
    body = table(run(args))
    print(body)
    if args.out is not None:
        write_section(args.out, SECTION, describe(body, args), command_line("latency.py", argv))
    return body


__all__ = ["MEASUREMENTS", "Context", "Measurement", "build_module", "machine", "main", "measure", "raw_frame",
           "replace_section", "short_side_of", "table", "time_calls"]

if __name__ == "__main__":
    main()
