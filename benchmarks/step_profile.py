"""Where a training step's time goes: Lightning's profiler over real stage-one training steps of the CPU default.

    python benchmarks/step_profile.py [--root SCENE --kind 7scenes|tum] [--steps 30] [--quick] [--out docs/benchmarks.md]

Trains stage one (``separate``, both streams) of ``conf/train.yaml``'s default (dual-stream Lite-0, MND,
112-short-side frames, 96x128 crops, batch 24, colour augmentation) for ``--steps`` steps with
:class:`lightning.pytorch.profilers.SimpleProfiler`, on the rendered benchmark or on a real scene
(``--root``: a 7-Scenes-layout scene or flat frame folder, or a TUM sequence with ``--kind tum``;
its 640x480 frames are decoded and resized once into the frame cache). Twice: with the encoding cached
(``encoding.precompute=true``, the default) and computed on every batch (``false``, the baseline: what
training did before the encode-once cache). Per step, from the profiler's records (the first
``--warmup`` steps left out):

- **data**: the next batch from the DataLoader (memory-mapped cache, collate);
- **preprocessing**: the transfer to the device and ``on_after_batch_transfer`` (the batch preprocessor:
  depth encoding or the cached one, the crops, colour augmentation, normalisation);
- **forward** (``training_step``: network and loss), **backward**, **optimiser** (``optimizer_step`` less
  the forward and backward it runs in its closure);
- **other**: the rest of the step (Lightning's loop, logging).

``data + preprocessing`` is the time before the network.
"""

from __future__ import annotations

import argparse
import logging
import sys
import tempfile
import warnings
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
# lightning (and what it imports) before anything renders: importing it after an EGL context exists crashed
import lightning as L  # noqa: E402
from hydra.utils import instantiate  # noqa: E402
from lightning.pytorch.profilers import SimpleProfiler  # noqa: E402

from common import apply_defaults, command_line, print_header, rendered_root, write_section  # noqa: E402
from reloc.data.datamodule import precomputed_encoding  # noqa: E402
from reloc.experiment.runner import Runner  # noqa: E402

HEADING = "## Training step split"

#: part -> (prefix, suffix) of the SimpleProfiler action it is (Lightning 2.x names; ``optimizer_step`` holds the
#: forward and backward of its closure, ``batch_to_device`` the transfer and ``on_after_batch_transfer``)
PARTS = {
    "data": ("[_TrainingEpochLoop]", ".train_dataloader_next"),
    "preprocessing": ("[Strategy]", ".batch_to_device"),
    "forward": ("[Strategy]", ".training_step"),
    "backward": ("[Strategy]", ".backward"),
    "optimizer_step": ("[LightningModule]", ".optimizer_step"),
    "step": ("run_training_batch", ""),
}


def compose_cfg(overrides: list[str]):
    from hydra import compose, initialize_config_dir

    from reloc.common.paths import CONF_DIR

    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return compose("train", overrides=overrides)


def profile(overrides: list[str], steps: int, warmup: int, out: Path) -> dict[str, float]:
    """Mean milliseconds per step of each part (see the module docstring) over the steps after ``warmup``."""
    cfg = compose_cfg([*overrides, f"paths.output_root={out}", "baseline=null"])
    runner = Runner(cfg)
    L.seed_everything(0, verbose=False)
    module = runner.build_module("separate")
    poses = torch.from_numpy(np.stack([np.asarray(f.pose, np.float64) for f in runner.dm.dataset("train").frames]))
    module.set_pose_prior(poses)
    runner.dm.use_encoding(precomputed_encoding(module, cfg.encoding.get("precompute", True)))
    profiler = SimpleProfiler(dirpath=str(out), filename="profile")  # its report to a file, not the console
    trainer = instantiate(cfg.trainer, max_steps=warmup + steps, max_epochs=-1, limit_val_batches=0, logger=False,
                          enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False,
                          profiler=profiler, default_root_dir=str(out))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        trainer.fit(module, datamodule=runner.dm)
    rec = profiler.recorded_durations
    result = {}
    for part, (prefix, suffix) in PARTS.items():
        (series,) = [v for k, v in rec.items() if k.startswith(prefix) and k.endswith(suffix)] or [None]
        if series is None or len(series) < warmup + steps:
            raise RuntimeError(f"the profiler recorded no {prefix}*{suffix} per step (recorded: {sorted(rec)})")
        result[part] = float(np.mean(series[warmup:warmup + steps])) * 1000.0
    result["optimizer"] = result.pop("optimizer_step") - result["forward"] - result["backward"]
    inner = result["forward"] + result["backward"] + result["optimizer"]
    result["other"] = max(result.pop("step") - inner, 0.0) + 0.0
    result["total"] = result["data"] + result["preprocessing"] + inner + result["other"]
    return result


def table(rows: list[tuple[str, str, dict]]) -> str:
    lines = ["| data | encoding | data | preprocessing | forward | backward | optimiser | other | step | before the network |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for data, enc, r in rows:
        before = r["data"] + r["preprocessing"]
        lines.append(f"| {data} | {enc} | {r['data']:.1f} | {r['preprocessing']:.1f} | {r['forward']:.1f} | "
                     f"{r['backward']:.1f} | {r['optimizer']:.1f} | {r['other']:.1f} | {r['total']:.1f} | "
                     f"{before:.1f} ms ({100 * before / r['total']:.1f}%) |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> str:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", help="a real scene: 7-Scenes layout (or flat frames), or TUM with --kind tum")
    ap.add_argument("--kind", default="7scenes", choices=("7scenes", "tum"))
    ap.add_argument("--steps", type=int, default=None, help="profiled steps (after --warmup)")
    ap.add_argument("--warmup", type=int, default=None)
    ap.add_argument("--quick", action="store_true", help="the smoke experiment's tiny network, a few steps")
    ap.add_argument("--out", type=Path, default=None, help="write the table into this Markdown file's section")
    args = apply_defaults(ap.parse_args(argv), full={"steps": 30, "warmup": 3}, quick={"steps": 3, "warmup": 1})
    logging.getLogger("lightning").setLevel(logging.ERROR)
    logging.getLogger("lightning.pytorch").setLevel(logging.ERROR)
    base = ["experiment=smoke"] if args.quick else []
    datasets = [("rendered benchmark", [])]
    if args.quick:
        datasets = [("rendered benchmark (smoke, 160x120)", [f"data.root={rendered_root(small=True)}"])]
    if args.root:
        src = "tum" if args.kind == "tum" else "7scenes"
        root = Path(args.root)
        extra = [f"data={'tum_blocks' if src == 'tum' else 'sevenscenes'}", f"data.root={root}"]
        if src == "7scenes" and not (root / "TrainSplit.txt").is_file():
            extra += ["data.train_split=all", "data.test_split=all"]
        datasets.append((f"{root.name} (real, decoded once)", extra))
    title = ("Stage-one training step split, ms per step, Lightning SimpleProfiler"
             + (" (quick: smoke experiment)" if args.quick else ""))
    print_header(title, "the depth encoding computed on every batch (encoding.precompute=false)")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for label, extra in datasets:
            for precompute in (True, False):
                print(f"{label}, precompute={precompute} ...", file=sys.stderr, flush=True)
                r = profile([*base, *extra, f"encoding.precompute={str(precompute).lower()}"], args.steps,
                            args.warmup, Path(tmp))
                rows.append((label, "cached (encode once)" if precompute else "every batch (baseline)", r))
    body = table(rows)
    print(body)
    if args.out is not None:
        notes = (f"{args.steps} steps after {args.warmup} warm-up steps of stage one, "
                 f"{'the smoke experiment' if args.quick else 'the CPU default (dual-stream Lite-0, MND, batch 24, 96x128 crops of 112-short-side frames, colour augmentation on)'}. "
                 "`before the network` is data + preprocessing (the transfer and the batch preprocessor: the depth "
                 "encoding or its cached copy, the crops, colour augmentation, normalisation); `optimiser` is "
                 "Lightning's `optimizer_step` less the forward and backward of its closure.")
        write_section(args.out, HEADING, f"{notes}\n\n{body}", command_line("step_profile.py", argv))
    return body


if __name__ == "__main__":
    main()
