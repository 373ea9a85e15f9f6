"""Training throughput of the dual-stream network: samples/s of full optimisation steps
(on-device MND encoding + crop, forward, backward, Adam step) for stage one and stage three, and
of stage two's fusion-layer steps on precomputed features, in fp32 (the baseline) and bf16.

    python benchmarks/train_throughput.py [--crops 112 224 96x128] [--batch 24] [--steps 5]
        [--device cpu|cuda] [--precision 32 bf16] [--channels-last] [--compile] [--fused-adam]
        [--out docs/benchmarks.md]
    python benchmarks/train_throughput.py --quick [--out /tmp/bench.md]   # tiny backbone, crop 32: seconds

Synthetic uint8/metre batches of the cached resolution (4:3 frames of the crop's short side:
``round(c / 0.875)`` for a square crop ``c``, ``round(h * 7 / 6)`` for ``h x w``, so 112 -> 128, 224 -> 256,
96x128 -> 112 the CPU default; ``--short-side`` sets it for every crop), so it measures compute, not data
loading (see data_pipeline.py for that).

``--precision``: ``32`` is plain fp32 (the baseline); ``bf16`` runs the forward pass and the loss under
``torch.autocast(device_type, dtype=torch.bfloat16)`` (the encoding, the backward pass and the Adam step stay
as they are). ``--channels-last`` adds, for every precision, a row with the model and the network's image
inputs in ``torch.channels_last`` memory format. ``--compile`` adds rows with the network compiled
(``nn.Module.compile``, TorchInductor; its compilation is timed apart, as the seconds the two warm-up steps take);
``--fused-adam`` rows with ``torch.optim.Adam(fused=True)`` instead of the default single-tensor update (both in
the last memory format asked for). One row per crop x precision (x memory format x option); the speed-up
column divides each stage's samples/s by the same crop's fp32 row (contiguous memory format: plain eager fp32,
the baseline). Prints the machine line and a Markdown table; ``--out FILE`` writes it into ``FILE`` as the
``## Training throughput`` section.
"""

from __future__ import annotations

import argparse
import contextlib
import sys
import time
from pathlib import Path

import torch
from omegaconf import OmegaConf

if str(Path(__file__).resolve().parent) not in sys.path:  # common.py, also when loaded by file location
    sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import apply_defaults, command_line, crop_label, parse_crop, print_header, short_side_for  # noqa: E402
from common import write_section  # noqa: E402

from reloc.common.paths import CONF_DIR  # noqa: E402
from reloc.experiment.stages.modules import FinetuneAllStage, SeparateStage  # noqa: E402

SECTION = "## Training throughput"
BASELINE = "fp32 eager PyTorch (contiguous memory format), the `32` row of each crop"
PRECISIONS = ("32", "bf16")
STAGE2_BATCH = 128

FULL = {"crops": [(112, 112), (224, 224)], "batch": 24, "steps": 5, "backbone": "efficientnet_lite0",
        "precision": ["32"]}
QUICK = {"crops": [(32, 32)], "batch": 2, "steps": 1, "backbone": "tiny", "precision": ["32", "bf16"]}


def configs(backbone: str) -> tuple[dict, dict, dict]:
    """The model (untrained ``backbone``), loss and MND encoding configs of the stages."""
    model = OmegaConf.to_container(OmegaConf.load(CONF_DIR / "model" / "dual_stream.yaml"))
    model["backbone"] = backbone
    model["pretrained"] = None  # untrained weights: the timing does not depend on them
    loss = OmegaConf.to_container(OmegaConf.load(CONF_DIR / "loss" / "euclidean.yaml"))
    enc = OmegaConf.to_container(OmegaConf.load(CONF_DIR / "encoding" / "mnd.yaml"))
    return model, loss, enc


def batch(B: int, crop, device, short_side: int | None = None) -> dict:
    """A synthetic batch of ``B`` uint8 colour images and metric depth maps, 4:3 frames of ``short_side``
    rows (default: :func:`common.short_side_for` the crop; an int crop is square)."""
    crop = (crop, crop) if isinstance(crop, int) else tuple(crop)
    h = short_side or short_side_for(crop)
    w = round(h * 4 / 3)
    K = torch.tensor([[0.9 * w, 0, w / 2], [0, 0.9 * w, h / 2], [0, 0, 1.0]])
    return {
        "color": torch.randint(0, 255, (B, 3, h, w), dtype=torch.uint8, device=device),
        "depth": (torch.rand(B, 1, h, w, device=device) * 4 + 0.5),
        "K": K.repeat(B, 1, 1).to(device),
        "pose": torch.cat([torch.randn(B, 3), torch.nn.functional.normalize(torch.randn(B, 4), dim=1)], 1).to(device),
    }


def autocast(device, precision: str):
    """``torch.autocast`` to bf16 for ``precision="bf16"``, nothing for ``"32"``."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision: expected one of {PRECISIONS}, got {precision!r}")
    if precision == "32":
        return contextlib.nullcontext()
    return torch.autocast(torch.device(device).type, dtype=torch.bfloat16)


def _memory_format(inputs, channels_last: bool):
    if not channels_last:
        return list(inputs)
    return [t.contiguous(memory_format=torch.channels_last) if t.dim() == 4 else t for t in inputs]


def _sync(device) -> None:
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize()


def _adam(params, fused: bool):
    return torch.optim.Adam(params, 1e-4, fused=True) if fused else torch.optim.Adam(params, 1e-4)


def time_steps(module, b: dict, steps: int, device, precision: str = "32", channels_last: bool = False,
               warmup: int = 1, compiled: bool = False, fused: bool = False, timing: dict | None = None) -> float:
    """Samples/s of ``steps`` full optimisation steps of ``module`` on the batch ``b`` (after ``warmup``; with
    ``compiled`` the network is compiled first and the warm-up's seconds go to ``timing["warmup_s"]``)."""
    if channels_last:
        module.to(memory_format=torch.channels_last)
    if compiled:
        module.model.compile()
        warmup = max(warmup, 2)
    opt = _adam([p for p in module.parameters() if p.requires_grad], fused)
    module.train()

    def step():
        x = module.preprocess(b, train=True)
        inputs = _memory_format(module.net_inputs(x), channels_last)
        with autocast(device, precision):
            out = module.model(*inputs)
            loss, _ = module.criterion(out, x["pose"])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    return _rate(step, steps, warmup, device, b["color"].shape[0], timing)


def stage2_rate(s3, b: dict, steps: int, device, precision: str = "32", batch_size: int = STAGE2_BATCH,
                warmup: int = 1, fused: bool = False) -> float:
    """Samples/s of stage two's steps: the fusion layers on stream features computed once (``batch_size``)."""
    s3.eval()
    with torch.no_grad():
        feats = s3.model.stream_features(*s3.net_inputs(s3.preprocess(b, train=False)))
    s3.train()
    feats = feats.repeat(-(-batch_size // feats.shape[0]), 1)[:batch_size]
    gt = b["pose"][:1].repeat(batch_size, 1)
    opt = _adam(s3.model.fusion.parameters(), fused)

    def step():
        with autocast(device, precision):
            loss_v, _ = s3.criterion({"pose": s3.model.fusion_forward(feats)}, gt)
        opt.zero_grad()
        loss_v.backward()
        opt.step()

    return _rate(step, steps, warmup, device, batch_size)


def _rate(step, steps: int, warmup: int, device, batch: int, timing: dict | None = None) -> float:
    """Samples/s of ``steps`` calls of ``step`` (each ``batch`` samples) after ``warmup`` untimed ones (their
    seconds added to ``timing["warmup_s"]``)."""
    t0 = time.perf_counter()
    for _ in range(warmup):
        step()
    _sync(device)
    if timing is not None:
        timing["warmup_s"] = timing.get("warmup_s", 0.0) + time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(steps):
        step()
    _sync(device)
    return steps * batch / (time.perf_counter() - t0)


def measure(crop, precision: str, args, channels_last: bool = False, compiled: bool = False,
            fused: bool = False) -> dict:
    """Stage one, two and three samples/s of one crop at one precision: ``{"stage1", "stage2", "stage3",
    "warmup_s"}`` (the seconds of the warm-up steps of stages one and three)."""
    crop = (crop, crop) if isinstance(crop, int) else tuple(crop)
    device = torch.device(args.device)
    model, loss, enc = configs(args.backbone)
    torch.manual_seed(0)
    b = batch(args.batch, crop, device, args.short_side)
    crop_arg = crop[0] if crop[0] == crop[1] else list(crop)
    timing: dict = {}
    s1 = SeparateStage(model=model, encoding=enc, loss=loss, crop=crop_arg).to(device)
    r1 = time_steps(s1, b, args.steps, device, precision, channels_last, compiled=compiled, fused=fused,
                    timing=timing)
    del s1
    s3 = FinetuneAllStage(model=model, encoding=enc, loss=loss, crop=crop_arg).to(device)
    r3 = time_steps(s3, b, args.steps, device, precision, channels_last, compiled=compiled, fused=fused,
                    timing=timing)
    r2 = stage2_rate(s3, b, args.steps, device, precision, fused=fused)
    del s3
    if device.type == "cuda":
        torch.cuda.empty_cache()
    return {"stage1": r1, "stage2": r2, "stage3": r3, "warmup_s": timing.get("warmup_s", 0.0)}


def variants(args) -> list[tuple[str, bool, bool, bool]]:
    """``(precision, channels_last, compiled, fused Adam)`` of every row of a crop: each precision, then
    (``--channels-last``) each precision in channels-last memory format, then (``--compile``, ``--fused-adam``)
    each precision compiled, with fused Adam, in the last of those memory formats."""
    out = [(p, False, False, False) for p in args.precision]
    if args.channels_last:
        out += [(p, True, False, False) for p in args.precision]
    cl = bool(args.channels_last)
    if getattr(args, "compile", False):
        out += [(p, cl, True, False) for p in args.precision]
    if getattr(args, "fused_adam", False):
        out += [(p, cl, False, True) for p in args.precision]
    return out


def run(args: argparse.Namespace) -> list[dict]:
    """One row per crop x :func:`variants`: ``{crop, short_side, precision, channels_last, stage1..3, speedup}``
    (``speedup``: per stage, over the crop's fp32 contiguous row; ``None`` without one)."""
    rows = []
    for crop in args.crops:
        crop_rows = []
        for precision, cl, compiled, fused in variants(args):
            label = f"{precision}{', channels-last' if cl else ''}{', compiled' if compiled else ''}"
            print(f"crop {crop_label(crop)}, precision {label}{', fused Adam' if fused else ''} on {args.device} ...",
                  file=sys.stderr, flush=True)
            r = measure(crop, precision, args, cl, compiled, fused)
            crop_rows.append({"crop": list(crop), "short_side": args.short_side or short_side_for(crop),
                              "precision": precision, "channels_last": cl, "compiled": compiled, "fused": fused,
                              **r})
        base = next((r for r in crop_rows if r["precision"] == "32" and not r["channels_last"]
                     and not r["compiled"] and not r["fused"]), None)
        for r in crop_rows:
            r["speedup"] = None if base is None else {k: r[k] / base[k] for k in ("stage1", "stage2", "stage3")}
        rows += crop_rows
    return rows


def table(rows: list[dict]) -> str:
    lines = ["| crop (short side) | precision | stage 1 (both streams) samples/s | stage 2 (fusion on features, "
             f"batch {STAGE2_BATCH}) samples/s | stage 3 (everything) samples/s "
             "| speed-up over fp32 (stage 1 / 2 / 3) | warm-up s (stages 1 + 3) |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        prec = "fp32" if r["precision"] == "32" else r["precision"]
        prec += ", channels-last" if r["channels_last"] else ""
        prec += ", compiled" if r.get("compiled") else ""
        prec += ", fused Adam" if r.get("fused") else ""
        if r["speedup"] is None:
            up = "-"
        elif r["precision"] == "32" and not (r["channels_last"] or r.get("compiled") or r.get("fused")):
            up = "baseline"
        else:
            up = " / ".join(f"{r['speedup'][k]:.2f}x" for k in ("stage1", "stage2", "stage3"))
        lines.append(f"| {crop_label(r['crop'])} ({r['short_side']}) | {prec} | {r['stage1']:.1f} | "
                     f"{r['stage2']:.0f} | {r['stage3']:.1f} | {up} | {r.get('warmup_s', 0.0):.1f} |")
    return "\n".join(lines)


def describe(body: str, args) -> str:
    return (f"Dual-stream {args.backbone} (untrained weights), MND depth, batch {args.batch}, device {args.device}: "
            f"full optimisation steps (on-device encoding and crop, forward, backward, Adam step) on synthetic "
            f"batches (compute only, no data loading), {args.steps} timed steps after one warm-up step (two for a "
            f"compiled network: the first compiles it). "
            f"bf16: `torch.autocast(dtype=torch.bfloat16)` around the forward pass and the loss. The baseline is "
            f"{BASELINE}.\n\n{body}\n")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--crops", type=parse_crop, nargs="+", help="crops N or HxW (default 112 224)")
    ap.add_argument("--batch", type=int, help="batch size of stages one and three (default 24)")
    ap.add_argument("--steps", type=int, help="timed steps per measurement (default 5)")
    ap.add_argument("--backbone", help="any reloc backbone (default efficientnet_lite0; the paper's: googlenet)")
    ap.add_argument("--device", choices=("cpu", "cuda"), default=None, help="default: cuda if available")
    ap.add_argument("--precision", nargs="+", choices=PRECISIONS,
                    help="32 (fp32, the baseline) and/or bf16 (autocast); default 32")
    ap.add_argument("--channels-last", action="store_true", help="also rows in channels-last memory format")
    ap.add_argument("--compile", action="store_true", help="also rows with the network compiled (TorchInductor)")
    ap.add_argument("--fused-adam", action="store_true", help="also rows with torch.optim.Adam(fused=True)")
    ap.add_argument("--short-side", type=int, default=None, help="the frames' short side for every crop")
    ap.add_argument("--quick", action="store_true", help="tiny backbone, crop 32, batch 2, 1 step, fp32 + bf16")
    ap.add_argument("--out", type=Path, default=None, help="write the table into this Markdown file's section")
    args = apply_defaults(ap.parse_args(argv), FULL, QUICK)
    args.device = args.device or ("cuda" if torch.cuda.is_available() else "cpu")
    if args.device == "cuda" and not torch.cuda.is_available():
        ap.error("--device cuda: no CUDA GPU on this machine")
    if args.batch < 1 or args.steps < 1:
        ap.error("--batch and --steps must be >= 1")
    args.precision = list(dict.fromkeys(args.precision))
    return args


def main(argv: list[str] | None = None) -> str:
    args = parse_args(argv)
    print_header("Training throughput", BASELINE)
    body = table(run(args))
    print(body)
    if args.out is not None:
        write_section(args.out, SECTION, describe(body, args), command_line("train_throughput.py", argv))
    return body


if __name__ == "__main__":
    main()
