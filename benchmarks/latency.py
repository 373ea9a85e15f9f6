"""Inference latency per frame at batch 1: the PyTorch network, the whole Relocalizer.predict, TorchScript
and ONNX Runtime, for the dual-stream network (MND depth) at the CPU default crop and the paper's.

    python benchmarks/latency.py [--sizes 112 224] [--runs 50] [--warmup 5] [--out docs/benchmarks.md]
    python benchmarks/latency.py --quick [--out /tmp/bench.md]   # tiny backbone, crop 32, 2 runs: seconds

Crop 112 is taken from frames resized to a short side of 128 (the CPU default), crop 224 from 256
(the paper's); any ``--sizes`` crop uses the short side ``round(crop / 0.875)``. Untrained weights
(latency does not depend on them): the stage-three module is built directly, nothing is trained or
read. Each row times, per frame (:data:`MEASUREMENTS`, one column each, in this order):

- **network** (the baseline: eager PyTorch): ``module.model`` on the preprocessed inputs (colour crop and
  MND-encoded depth crop), under ``torch.inference_mode``;
- **Relocalizer.predict**: the whole API call on a raw ``--frame``-sized (640x480) uint8 colour image and
  metric depth: input checks, the PIL resize to the short side, the Kornia MND encoding of the whole
  frame, the centre crop, the network and the pose as numpy (:class:`reloc.relocalizer.Relocalizer`);
- **TorchScript**: the network traced by :mod:`reloc.export` (``model.ts``), on the same inputs;
- **ONNX Runtime**: ``model.onnx`` of :mod:`reloc.export` in an ``onnxruntime.InferenceSession``
  (CPU provider; on a GPU row the CUDA provider when onnxruntime has it, else ``-``).

A new column is one more :class:`Measurement` in :data:`MEASUREMENTS`: a key, a column title and a function
of the :class:`Context` (module, Relocalizer, inputs, raw frame, device, options) returning
``(median, p90)`` in milliseconds (:func:`common.time_calls`) or ``None`` (shown as ``-``).

Rows for the CPU and, when there is one, the GPU (``torch.cuda.synchronize`` around every timed call).
After ``--warmup`` untimed calls, each of ``--runs`` calls is timed on its own: the table gives the
median and the 90th percentile in milliseconds. Prints the machine line and a Markdown table; ``--out FILE``
also writes it into ``FILE`` as the ``## Inference latency`` section (replacing that section if there is
one, else appended), with the command, the machine line (:func:`common.machine`) and the date.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import warnings
from collections.abc import Callable
from typing import NamedTuple
from pathlib import Path

import numpy as np
import torch
from omegaconf import OmegaConf

if str(Path(__file__).resolve().parent) not in sys.path:  # common.py, also when loaded by file location
    sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import apply_defaults, command_line, machine, print_header, time_calls, write_section  # noqa: E402
from common import replace_section as _replace  # noqa: E402

from reloc.export import example_inputs, export_onnx, export_torchscript, input_spec, pose_network  # noqa: E402
from reloc.paths import CONF_DIR  # noqa: E402
from reloc.relocalizer import Relocalizer  # noqa: E402
from reloc.stages.modules import FinetuneAllStage  # noqa: E402

SECTION = "## Inference latency"
BASELINE = "the eager PyTorch network (`network` column)"

FULL = {"sizes": [112, 224], "runs": 50, "warmup": 5, "backbone": "efficientnet_lite0", "frame": (640, 480),
        "onnx_exporter": "auto"}
QUICK = {"sizes": [32], "runs": 2, "warmup": 1, "backbone": "tiny", "frame": (64, 48), "onnx_exporter": "legacy"}


def build_module(crop: int, backbone: str) -> FinetuneAllStage:
    """The stage-three dual-stream module (MND depth, untrained weights) at crop ``crop``."""
    model = OmegaConf.to_container(OmegaConf.load(CONF_DIR / "model" / "dual_stream.yaml"))
    model["backbone"] = backbone
    model["pretrained"] = None  # untrained weights: the timing does not depend on them
    loss = OmegaConf.to_container(OmegaConf.load(CONF_DIR / "loss" / "euclidean.yaml"))
    enc = OmegaConf.to_container(OmegaConf.load(CONF_DIR / "encoding" / "mnd.yaml"))
    return FinetuneAllStage(model=model, encoding=enc, loss=loss, crop=crop, short_side=short_side_of(crop)).eval()


def short_side_of(crop: int) -> int:
    return round(crop / 0.875)  # 112 -> 128 (CPU default), 224 -> 256 (the paper's)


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

    crop: int
    device: torch.device
    module: FinetuneAllStage  # the stage-three module on ``device``, eval mode
    reloc: Relocalizer  # around ``module`` (eager)
    inputs: tuple[torch.Tensor, ...]  # the network's preprocessed inputs, on ``device``
    color: np.ndarray  # the raw frame (uint8 colour, metric depth, K) for Relocalizer.predict
    depth: np.ndarray
    K: np.ndarray
    args: argparse.Namespace  # runs, warmup, backbone, frame, onnx_exporter
    tmp: Path  # a scratch folder for exported files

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


def predict(ctx: Context) -> tuple[float, float]:
    return ctx.time(lambda: ctx.reloc.predict(ctx.color, ctx.depth, ctx.K))


def torchscript(ctx: Context) -> tuple[float, float]:
    net = pose_network(ctx.module, ctx.reloc.head)
    ts_path = ctx.tmp / f"model-{ctx.crop}-{ctx.device.type}.ts"
    export_torchscript(net, tuple(t.clone() for t in ctx.inputs), ts_path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)  # torch 2.14 deprecates TorchScript; it still runs
        ts = torch.jit.load(str(ts_path), map_location=ctx.device)

    def call():
        with torch.inference_mode():
            return ts(*ctx.inputs)

    return ctx.time(call)


def onnx(ctx: Context) -> tuple[float, float] | None:
    try:
        import onnxruntime as ort
    except ImportError:
        return None
    providers = ["CPUExecutionProvider"] if ctx.device.type == "cpu" else \
        (["CUDAExecutionProvider"] if "CUDAExecutionProvider" in ort.get_available_providers() else [])
    if not providers:
        return None
    module = ctx.module
    module.cpu()
    names = [s["name"] for s in input_spec(module)]
    onnx_path = ctx.tmp / f"model-{ctx.crop}.onnx"
    if not onnx_path.exists():
        export_onnx(pose_network(module, ctx.reloc.head), example_inputs(module, 2, seed=0), onnx_path, names,
                    opset=18, exporter=ctx.args.onnx_exporter)
    module.to(ctx.device)
    sess = ort.InferenceSession(str(onnx_path), providers=providers)
    feed = {n: t.detach().cpu().numpy() for n, t in zip(names, ctx.inputs)}
    return ctx.time(lambda: sess.run(["pose"], feed), torch.device("cpu"))


#: the table's timed columns, in order; the first is the baseline
MEASUREMENTS: list[Measurement] = [
    Measurement("network", "network (PyTorch eager, the baseline)", network),
    Measurement("predict", "Relocalizer.predict (resize + MND + network)", predict),
    Measurement("torchscript", "TorchScript", torchscript),
    Measurement("onnx", "ONNX Runtime", onnx),
]


def context(crop: int, device: torch.device, args, tmp: Path) -> Context:
    torch.manual_seed(0)
    module = build_module(crop, args.backbone).to(device)
    reloc = Relocalizer(module, short_side_of(crop), device=device)
    w, h = args.frame
    color, depth, K = raw_frame(w, h)
    batch, _ = reloc.prepare(color, depth, K)
    batch = {k: v.to(device) for k, v in batch.items()}
    with torch.inference_mode():
        inputs = tuple(module.net_inputs(module.preprocess(batch, train=False)))
    return Context(crop, device, module, reloc, inputs, color, depth, K, args, tmp)


def measure(crop: int, device: torch.device, args, tmp: Path) -> dict[str, tuple[float, float] | None]:
    """Every :data:`MEASUREMENTS` latency of one crop size on one device: ``{key: (median, p90) or None}``."""
    ctx = context(crop, device, args, tmp)
    return {m.key: m.run(ctx) for m in MEASUREMENTS}


def table(rows: list[tuple[int, str, dict]]) -> str:
    def cell(v):
        return "-" if v is None else f"{v[0]:.1f} / {v[1]:.1f}"

    lines = ["| crop (short side) | device | " + " | ".join(m.title for m in MEASUREMENTS) + " |",
             "|---|---|" + "---|" * len(MEASUREMENTS)]
    for crop, dev, r in rows:
        lines.append(f"| {crop} ({short_side_of(crop)}) | {dev} | "
                     + " | ".join(cell(r.get(m.key)) for m in MEASUREMENTS) + " |")
    return "\n".join(lines)


def describe(body: str, args) -> str:
    w, h = args.frame
    return (f"Dual-stream {args.backbone} (untrained weights), MND depth, batch 1; Relocalizer.predict on a "
            f"{w}x{h} frame. Median / 90th percentile in milliseconds over {args.runs} runs after {args.warmup} "
            f"warm-up runs; the baseline is {BASELINE}.\n\n{body}\n\n"
            "`network` and `TorchScript` time the network alone on the preprocessed inputs; `Relocalizer.predict` "
            "adds the input checks, the PIL resize, the Kornia MND encoding of the whole frame and the centre crop "
            "(what `python -m reloc.predict` does per frame); `ONNX Runtime` runs `model.onnx` of `python -m "
            "reloc.export` (CPU provider).\n")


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
    ap.add_argument("--sizes", type=int, nargs="+", help="crop sizes (short side crop/0.875); default 112 224")
    ap.add_argument("--runs", type=int, help="timed calls per measurement (default 50)")
    ap.add_argument("--warmup", type=int, help="untimed calls first (default 5)")
    ap.add_argument("--backbone", help="any reloc backbone: efficientnet_lite0 (the CPU default), googlenet "
                                       "(the paper's), tiny")
    ap.add_argument("--frame", type=_frame, help="raw frame size WxH for Relocalizer.predict (default 640x480)")
    ap.add_argument("--devices", nargs="+", default=None, help="cpu and/or cuda (default: cpu, and cuda if available)")
    ap.add_argument("--onnx-exporter", choices=("auto", "dynamo", "legacy"), help="default auto")
    ap.add_argument("--quick", action="store_true",
                    help="tiny backbone, crop 32, 64x48 frame, 2 runs, legacy ONNX exporter: a check in seconds")
    ap.add_argument("--out", type=Path, default=None, help="write the table into this Markdown file's latency section")
    args = apply_defaults(ap.parse_args(argv), FULL, QUICK)
    if args.runs < 1 or args.warmup < 0:
        ap.error("--runs must be >= 1 and --warmup >= 0")
    args.devices = args.devices or (["cpu", "cuda"] if torch.cuda.is_available() else ["cpu"])
    if "cuda" in args.devices and not torch.cuda.is_available():
        ap.error("--devices cuda: no CUDA GPU on this machine")
    return args


def run(args: argparse.Namespace) -> list[tuple[int, str, dict]]:
    """``(crop, device, measure(...))`` for every crop size and device of ``args``."""
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for crop in args.sizes:
            for dev in args.devices:
                print(f"crop {crop} (short side {short_side_of(crop)}) on {dev} ...", file=sys.stderr, flush=True)
                rows.append((crop, dev, measure(crop, torch.device(dev), args, Path(tmp))))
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
