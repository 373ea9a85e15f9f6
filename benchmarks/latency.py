"""Inference latency per frame at batch 1: the PyTorch network, the whole Relocalizer.predict, TorchScript
and ONNX Runtime, for the dual-stream GoogLeNet (MND depth) at the CPU default crop and the paper's.

    python benchmarks/latency.py [--sizes 112 224] [--runs 50] [--warmup 5] [--out docs/benchmarks.md]

Crop 112 is taken from frames resized to a short side of 128 (the CPU default), crop 224 from 256
(the paper's); any ``--sizes`` crop uses the short side ``round(crop / 0.875)``. Untrained weights
(latency does not depend on them): the stage-three module is built directly, nothing is trained or
read. Each row times, per frame:

- **network**: ``module.model`` on the preprocessed inputs (colour crop and MND-encoded depth crop),
  under ``torch.inference_mode``;
- **Relocalizer.predict**: the whole API call on a raw ``--frame``-sized (640x480) uint8 colour image and
  metric depth: input checks, the PIL resize to the short side, the Kornia MND encoding of the whole
  frame, the centre crop, the network and the pose as numpy (:class:`reloc.relocalizer.Relocalizer`);
- **TorchScript**: the network traced by :mod:`reloc.export` (``model.ts``), on the same inputs;
- **ONNX Runtime**: ``model.onnx`` of :mod:`reloc.export` in an ``onnxruntime.InferenceSession``
  (CPU provider; on a GPU row the CUDA provider when onnxruntime has it, else ``-``).

Rows for the CPU and, when there is one, the GPU (``torch.cuda.synchronize`` around every timed call).
After ``--warmup`` untimed calls, each of ``--runs`` calls is timed on its own: the table gives the
median and the 90th percentile in milliseconds. Prints a Markdown table; ``--out FILE`` also writes it
into ``FILE`` as the ``## Inference latency`` section (replacing that section if there is one, else
appended), with the command, the machine (CPU model, cores, torch version and threads, GPU) and the date.
"""

from __future__ import annotations

import argparse
import os
import platform
import shlex
import sys
import tempfile
import time
import warnings
from collections.abc import Callable
from datetime import date
from pathlib import Path

import numpy as np
import torch
from omegaconf import OmegaConf

from reloc.atomic import write_text
from reloc.export import example_inputs, export_onnx, export_torchscript, input_spec, pose_network
from reloc.paths import CONF_DIR
from reloc.relocalizer import Relocalizer
from reloc.stages.modules import FinetuneAllStage

SECTION = "## Inference latency"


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


def time_calls(fn: Callable[[], object], runs: int, warmup: int, device: torch.device) -> tuple[float, float]:
    """Median and 90th percentile of ``runs`` timed calls of ``fn``, in milliseconds."""
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    for _ in range(warmup):
        fn()
    sync()
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        sync()
        times.append((time.perf_counter() - t0) * 1000.0)
    return float(np.median(times)), float(np.percentile(times, 90))


def measure(crop: int, device: torch.device, args, tmp: Path) -> dict[str, tuple[float, float] | None]:
    """The four latencies of one crop size on one device."""
    torch.manual_seed(0)
    module = build_module(crop, args.backbone).to(device)
    reloc = Relocalizer(module, short_side_of(crop), device=device)
    w, h = args.frame
    color, depth, K = raw_frame(w, h)
    batch, _ = reloc.prepare(color, depth, K)
    batch = {k: v.to(device) for k, v in batch.items()}
    with torch.inference_mode():
        inputs = tuple(module.net_inputs(module.preprocess(batch, train=False)))
    row: dict[str, tuple[float, float] | None] = {}

    def network():
        with torch.inference_mode():
            return module.model(*inputs)

    row["network"] = time_calls(network, args.runs, args.warmup, device)
    row["predict"] = time_calls(lambda: reloc.predict(color, depth, K), args.runs, args.warmup, device)

    net = pose_network(module, reloc.head)
    ts_path = tmp / f"model-{crop}-{device.type}.ts"
    export_torchscript(net, tuple(t.clone() for t in inputs), ts_path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)  # torch 2.14 deprecates TorchScript; it still runs
        ts = torch.jit.load(str(ts_path), map_location=device)

    def torchscript():
        with torch.inference_mode():
            return ts(*inputs)

    row["torchscript"] = time_calls(torchscript, args.runs, args.warmup, device)

    row["onnx"] = None
    try:
        import onnxruntime as ort
    except ImportError:
        return row
    providers = ["CPUExecutionProvider"] if device.type == "cpu" else \
        (["CUDAExecutionProvider"] if "CUDAExecutionProvider" in ort.get_available_providers() else [])
    if providers:
        module.cpu()
        names = [s["name"] for s in input_spec(module)]
        onnx_path = tmp / f"model-{crop}.onnx"
        if not onnx_path.exists():
            export_onnx(pose_network(module, reloc.head), example_inputs(module, 2, seed=0), onnx_path, names,
                        opset=18, exporter=args.onnx_exporter)
        module.to(device)
        sess = ort.InferenceSession(str(onnx_path), providers=providers)
        feed = {n: t.detach().cpu().numpy() for n, t in zip(names, inputs)}
        row["onnx"] = time_calls(lambda: sess.run(["pose"], feed), args.runs, args.warmup, torch.device("cpu"))
    return row


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine() -> str:
    try:
        import onnxruntime as ort

        ort_v = f", onnxruntime {ort.__version__}"
    except ImportError:
        ort_v = ", no onnxruntime"
    gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "no GPU"
    return (f"{cpu_model()} ({platform.machine()}), {os.cpu_count()} cores; Python {platform.python_version()}, "
            f"torch {torch.__version__} ({torch.get_num_threads()} threads){ort_v}; {gpu}")


def table(rows: list[tuple[int, str, dict]]) -> str:
    def cell(v):
        return "-" if v is None else f"{v[0]:.1f} / {v[1]:.1f}"

    lines = ["| crop (short side) | device | network (PyTorch) | Relocalizer.predict (resize + MND + network) "
             "| TorchScript | ONNX Runtime |", "|---|---|---|---|---|---|"]
    for crop, dev, r in rows:
        lines.append(f"| {crop} ({short_side_of(crop)}) | {dev} | {cell(r['network'])} | {cell(r['predict'])} | "
                     f"{cell(r['torchscript'])} | {cell(r['onnx'])} |")
    return "\n".join(lines)


def section(body: str, args, command: str) -> str:
    w, h = args.frame
    return (f"{SECTION}\n\n```bash\n{command}\n```\n\n"
            f"**Machine:** {machine()}. Date: {date.today().isoformat()}.\n\n"
            f"Dual-stream {args.backbone} (untrained weights), MND depth, batch 1; Relocalizer.predict on a "
            f"{w}x{h} frame. Median / 90th percentile in milliseconds over {args.runs} runs after {args.warmup} "
            f"warm-up runs.\n\n{body}\n\n"
            "`network` and `TorchScript` time the network alone on the preprocessed inputs; `Relocalizer.predict` "
            "adds the input checks, the PIL resize, the Kornia MND encoding of the whole frame and the centre crop "
            "(what `python -m reloc.predict` does per frame); `ONNX Runtime` runs `model.onnx` of `python -m "
            "reloc.export` (CPU provider).\n")


def replace_section(text: str, new: str) -> str:
    """``text`` with its ``## Inference latency`` section (up to the next ``## `` heading) replaced by ``new``,
    or ``new`` appended when it has none."""
    lines = text.splitlines(keepends=True)
    start = next((i for i, ln in enumerate(lines) if ln.rstrip() == SECTION), None)
    if start is None:
        return text.rstrip("\n") + ("\n\n" if text.strip() else "") + new
    end = next((i for i in range(start + 1, len(lines)) if lines[i].startswith("## ")), len(lines))
    tail = "".join(lines[end:])
    return "".join(lines[:start]) + new + ("\n" + tail if tail else "")


def _frame(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--frame {text!r}: expected WxH, e.g. 640x480") from None
    return w, h


def main(argv: list[str] | None = None) -> str:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[112, 224], help="crop sizes (short side crop/0.875)")
    ap.add_argument("--runs", type=int, default=50, help="timed calls per measurement")
    ap.add_argument("--warmup", type=int, default=5, help="untimed calls first")
    ap.add_argument("--backbone", default="efficientnet_lite0",
                    help="any reloc backbone: efficientnet_lite0 (the CPU default), googlenet (the paper's), tiny")
    ap.add_argument("--frame", type=_frame, default=(640, 480), help="raw frame size WxH for Relocalizer.predict")
    ap.add_argument("--devices", nargs="+", default=None, help="cpu and/or cuda (default: cpu, and cuda if available)")
    ap.add_argument("--onnx-exporter", default="auto", choices=("auto", "dynamo", "legacy"))
    ap.add_argument("--out", type=Path, default=None, help="write the table into this Markdown file's latency section")
    args = ap.parse_args(argv)
    if args.runs < 1 or args.warmup < 0:
        ap.error("--runs must be >= 1 and --warmup >= 0")
    devices = args.devices or (["cpu", "cuda"] if torch.cuda.is_available() else ["cpu"])
    if "cuda" in devices and not torch.cuda.is_available():
        ap.error("--devices cuda: no CUDA GPU on this machine")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for crop in args.sizes:
            for dev in devices:
                print(f"crop {crop} (short side {short_side_of(crop)}) on {dev} ...", file=sys.stderr, flush=True)
                rows.append((crop, dev, measure(crop, torch.device(dev), args, Path(tmp))))
    body = table(rows)
    print(body)
    if args.out is not None:
        command = " ".join(["python benchmarks/latency.py", *(shlex.quote(a) for a in (argv if argv is not None
                                                                                      else sys.argv[1:]))])
        old = args.out.read_text(encoding="utf-8") if args.out.is_file() else ""
        write_text(args.out, replace_section(old, section(body, args, command)))
        print(f"wrote the {SECTION[3:]!r} section of {args.out}", file=sys.stderr)
    return body


if __name__ == "__main__":
    main()
