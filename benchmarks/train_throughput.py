"""Training throughput of the dual-stream network: samples/s of full optimisation steps
(on-device MND encoding + crop, forward, backward, Adam step) for stage one and stage three, and
of stage two's fusion-layer steps on precomputed features.

    python benchmarks/train_throughput.py [--crops 112 224] [--batch 24] [--steps 5]

Synthetic uint8/metre batches of the cached resolution (crop / 0.875 short side, 4:3), so it
measures compute, not data loading (see data_pipeline.py for that). Prints a Markdown table.
"""

from __future__ import annotations

import argparse
import platform
import time
from datetime import date

import torch
from omegaconf import OmegaConf

from reloc.paths import CONF_DIR
from reloc.stages.modules import FinetuneAllStage, SeparateStage


def batch(B: int, crop: int, device) -> dict:
    h = round(crop / 0.875)
    w = round(h * 4 / 3)
    K = torch.tensor([[0.9 * w, 0, w / 2], [0, 0.9 * w, h / 2], [0, 0, 1.0]])
    return {
        "color": torch.randint(0, 255, (B, 3, h, w), dtype=torch.uint8, device=device),
        "depth": (torch.rand(B, 1, h, w, device=device) * 4 + 0.5),
        "K": K.repeat(B, 1, 1).to(device),
        "pose": torch.cat([torch.randn(B, 3), torch.nn.functional.normalize(torch.randn(B, 4), dim=1)], 1).to(device),
    }


def time_steps(module, b: dict, steps: int, device) -> float:
    opt = torch.optim.Adam([p for p in module.parameters() if p.requires_grad], 1e-4)
    module.train()

    def step():
        x = module.preprocess(b, train=True)
        out = module.model(*module.net_inputs(x))
        loss, _ = module.criterion(out, x["pose"])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    step()  # warm-up
    if device.type == "cuda":
        torch.cuda.synchronize()
    t0 = time.perf_counter()
    for _ in range(steps):
        step()
    if device.type == "cuda":
        torch.cuda.synchronize()
    return steps * b["color"].shape[0] / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--crops", type=int, nargs="+", default=[112, 224])
    ap.add_argument("--batch", type=int, default=24)
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--backbone", default="efficientnet_lite0", help="any reloc backbone (the paper's: googlenet)")
    args = ap.parse_args()
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    model = OmegaConf.to_container(OmegaConf.load(CONF_DIR / "model" / "dual_stream.yaml"))
    model["backbone"] = args.backbone
    model["pretrained"] = None  # untrained weights: the timing does not depend on them
    loss = OmegaConf.to_container(OmegaConf.load(CONF_DIR / "loss" / "euclidean.yaml"))
    enc = OmegaConf.to_container(OmegaConf.load(CONF_DIR / "encoding" / "mnd.yaml"))
    rows = []
    for crop in args.crops:
        torch.manual_seed(0)
        b = batch(args.batch, crop, device)
        s1 = SeparateStage(model=model, encoding=enc, loss=loss, crop=crop).to(device)
        r1 = time_steps(s1, b, args.steps, device)
        s3 = FinetuneAllStage(model=model, encoding=enc, loss=loss, crop=crop).to(device)
        r3 = time_steps(s3, b, args.steps, device)
        # stage two: the fusion layers on precomputed stream features (batch 128)
        s3.eval()
        with torch.no_grad():
            feats = s3.model.stream_features(*s3.net_inputs(s3.preprocess(b, train=False)))
        s3.train()
        feats = feats.repeat(-(-128 // feats.shape[0]), 1)[:128]
        gt = b["pose"][:1].repeat(128, 1)
        opt = torch.optim.Adam(s3.model.fusion.parameters(), 1e-4)
        for i in range(args.steps + 1):
            if i == 1:
                t0 = time.perf_counter()
            loss_v, _ = s3.criterion({"pose": s3.model.fusion_forward(feats)}, gt)
            opt.zero_grad()
            loss_v.backward()
            opt.step()
        r2 = args.steps * 128 / (time.perf_counter() - t0)
        rows.append((crop, r1, r2, r3))
        del s1, s3
    print(f"\nDual-stream {args.backbone} training throughput, batch {args.batch}, MND, device {device} "
          f"({platform.machine()}, {torch.get_num_threads()} threads, {date.today()})\n")
    print("| crop | stage 1 (both streams) samples/s | stage 2 (fusion on features, batch 128) samples/s | stage 3 (everything) samples/s |")
    print("|---|---|---|---|")
    for crop, r1, r2, r3 in rows:
        print(f"| {crop} | {r1:.1f} | {r2:.0f} | {r3:.1f} |")


if __name__ == "__main__":
    main()
