"""Training entry point: ``python -m reloc.train [+stage=...] [overrides]`` (a Hydra app over ``conf/``).

Stages (``+stage=``): ``separate`` → ``finetune_fc`` → ``finetune_all`` for the dual-stream network
(``all`` runs the three in one process), ``single`` for a PoseNet baseline. Without ``+stage`` a
dual-stream model runs ``all`` and a PoseNet model ``single``.

Every stage writes to ``${paths.exp_dir}/<stage>/``: ``final.ckpt`` (the weights at the end of the
stage, what the next stage starts from), ``last.ckpt`` (for resuming a killed run), ``best.ckpt``
(by ``val/median_position_m``), ``metrics.csv`` and ``metrics.json`` (test medians per condition), and
``eval-test/`` (per-frame ``predictions*.csv`` and ``metrics.json`` of :mod:`reloc.evaluation`, the same
core as ``python -m reloc.evaluate``).
A stage's ``stage.init_from`` names the checkpoint it starts from; ``auto`` (default) is the
previous stage's ``final.ckpt`` in the same experiment folder, trained first when missing.
"""

from __future__ import annotations

import json
import logging
import shutil
import time
from pathlib import Path
from typing import Any

import hydra
import lightning as L
import torch
from hydra.utils import instantiate
from lightning.pytorch.callbacks import ModelCheckpoint, ProgressBar
from lightning.pytorch.plugins.io import TorchCheckpointIO
from omegaconf import DictConfig, OmegaConf
from torch.utils.data import DataLoader, TensorDataset

from reloc.atomic import atomic_path, check_writable, write_json, write_text
from reloc.checkpoints import CheckpointError, load_weights
from reloc.evaluation import evaluate_stage
from reloc.loggers import build_loggers
from reloc.paths import CONF_DIR
from reloc.stages.modules import STAGES, FinetuneFCStage

log = logging.getLogger("reloc.train")

PIPELINE = ("separate", "finetune_fc", "finetune_all")
PREVIOUS = {"finetune_fc": "separate", "finetune_all": "finetune_fc"}
KNOWN_STAGES = (*STAGES, "all")


class AtomicCheckpointIO(TorchCheckpointIO):
    """Lightning checkpoints written to a temporary file and renamed: a kill never leaves half a file."""

    def save_checkpoint(self, checkpoint, path, storage_options=None):
        with atomic_path(path) as tmp:
            super().save_checkpoint(checkpoint, tmp, storage_options)


class FeatureDataModule(L.LightningDataModule):
    """Stage two's data: precomputed (features, pose) pairs for training, the images for validation."""

    def __init__(self, feats: torch.Tensor, poses: torch.Tensor, batch_size: int, images: L.LightningDataModule):
        super().__init__()
        self.train_set = TensorDataset(feats, poses)
        self.batch_size = batch_size
        self.images = images

    def train_dataloader(self):
        return DataLoader(self.train_set, batch_size=self.batch_size, shuffle=True, drop_last=False)

    def val_dataloader(self):
        return self.images.val_dataloader()

    def test_dataloader(self):
        return self.images.test_dataloader()


def default_stage(cfg: DictConfig) -> str:
    return "all" if cfg.model.name == "dual_stream" else "single"


def requested_stage(cfg: DictConfig) -> str:
    stage = cfg.get("stage")
    name = stage.get("name") if stage is not None else default_stage(cfg)
    if name not in KNOWN_STAGES:
        raise ValueError(f"+stage={name}: unknown stage; expected one of {', '.join(KNOWN_STAGES)}")
    if cfg.model.name == "posenet" and name != "single":
        raise ValueError(f"+stage={name} trains the dual-stream network, but model={cfg.model.name} is a PoseNet; use +stage=single")
    if cfg.model.name == "dual_stream" and name == "single":
        raise ValueError("+stage=single trains a PoseNet baseline; the dual-stream model uses separate/finetune_fc/finetune_all/all")
    return name


class Runner:
    """Runs the requested stage(s) of one experiment, chaining checkpoints through ``exp_dir``."""

    def __init__(self, cfg: DictConfig):
        self.cfg = cfg
        self.exp_dir = Path(cfg.paths.exp_dir).expanduser().resolve()
        check_writable(self.exp_dir, "set paths.output_root=... to a writable folder")
        self.dm = instantiate(cfg.data, _recursive_=False)
        self.results: dict[str, dict] = {}

    # -- chaining ---------------------------------------------------------------------------
    def init_checkpoint(self, name: str, init_from: str | None) -> Path | None:
        if name not in PREVIOUS:
            return None
        prev = PREVIOUS[name]
        if init_from in (None, "auto"):
            path = self.exp_dir / prev / "final.ckpt"
            if not path.is_file():
                log.warning("stage %s starts from %s, which is missing: training stage %s first", name, path, prev)
                self.run_stage(prev, requested=False)
            return path
        path = Path(init_from).expanduser()
        if not path.is_file():
            raise FileNotFoundError(
                f"stage {name}: stage.init_from={path} does not exist. It is written by stage {prev}: "
                f"`python -m reloc.train +stage={prev} name={self.cfg.name}` (then {self.exp_dir / prev / 'final.ckpt'}), "
                "or leave stage.init_from=auto to train it first"
            )
        return path

    # -- one stage --------------------------------------------------------------------------
    def build_module(self, name: str):
        cfg = self.cfg
        extra = {"same_init": cfg.model.get("same_init", True)} if name == "separate" else {}
        return STAGES[name](
            model=cfg.model,
            encoding=cfg.encoding,
            loss=cfg.loss,
            optimizer=instantiate(cfg.optimizer),
            scheduler=instantiate(cfg.scheduler) if cfg.get("scheduler") else None,
            crop=cfg.crop,
            lr_scale=cfg.stages[name].lr_scale,
            fail_on_nonfinite=cfg.fail_on_nonfinite,
            short_side=cfg.data.get("short_side"),
            **extra,
        )

    def build_trainer(self, name: str, stage_dir: Path) -> L.Trainer:
        cfg = self.cfg
        scfg = cfg.stages[name]
        callbacks = [instantiate(c) for c in (cfg.get("callbacks") or {}).values() if c is not None]
        if not cfg.trainer.get("enable_progress_bar", True):
            callbacks = [c for c in callbacks if not isinstance(c, ProgressBar)]
        callbacks += [
            ModelCheckpoint(dirpath=stage_dir, filename="last", every_n_train_steps=scfg.val_every,
                            save_top_k=1, enable_version_counter=False),
            # weights only: best.ckpt is for evaluation, last.ckpt (with optimiser state) for resuming
            ModelCheckpoint(dirpath=stage_dir, filename="best", monitor="val/median_position_m", mode="min",
                            save_top_k=1, save_weights_only=True, enable_version_counter=False),
        ]
        return instantiate(
            cfg.trainer,
            max_steps=scfg.max_steps,
            max_epochs=-1,
            val_check_interval=min(scfg.val_every, scfg.max_steps),
            check_val_every_n_epoch=None,
            default_root_dir=str(stage_dir),
            callbacks=callbacks,
            logger=build_loggers(cfg, name, stage_dir),
            plugins=[AtomicCheckpointIO()],
        )

    def run_stage(self, name: str, requested: bool = True, init_from: str | None = "auto") -> dict:
        cfg = self.cfg
        stage_dir = self.exp_dir / name
        final = stage_dir / "final.ckpt"
        if not requested and final.is_file() and (stage_dir / "metrics.json").is_file():
            log.info("stage %s: reusing %s", name, final)
            self.results[name] = json.loads((stage_dir / "metrics.json").read_text())
            return self.results[name]
        init = self.init_checkpoint(name, init_from)
        t0 = time.perf_counter()
        L.seed_everything(cfg.seed, workers=True, verbose=False)
        module = self.build_module(name)
        if module.inputs.get("encoding"):
            self.dm.dataset("train").require_depth(f"model={cfg.model.name} with depth encoding {module.inputs['encoding']!r}")
        if init is not None:
            meta = load_weights(module, init, from_stages=(PREVIOUS[name],))
            log.info("stage %s: starting from %s (a %s checkpoint)", name, init, meta["stage"])
        stage_dir.mkdir(parents=True, exist_ok=True)
        resume = stage_dir / "last.ckpt"
        resume = resume if resume.is_file() and not final.is_file() else None
        if resume:
            log.info("stage %s: resuming the interrupted run from %s", name, resume)
        elif final.is_file():
            for old in ("last.ckpt", "best.ckpt", "final.ckpt", "metrics.json", "config.yaml"):
                (stage_dir / old).unlink(missing_ok=True)
            shutil.rmtree(stage_dir / "eval-test", ignore_errors=True)  # the old weights' predictions
        trainer = self.build_trainer(name, stage_dir)
        data = self.dm
        if isinstance(module, FinetuneFCStage):
            scfg = cfg.stages[name]
            tf = time.perf_counter()
            module.to(trainer.strategy.root_device)
            feats, poses = module.compute_features(self.dm.train_eval_dataloader(), crops=scfg.feature_crops)
            module.cpu()
            log.info("stage %s: computed %d frozen stream features (%d crops/frame) in %.1fs",
                     name, len(feats), scfg.feature_crops, time.perf_counter() - tf)
            data = FeatureDataModule(feats, poses, scfg.feature_batch_size, self.dm)
        trainer.fit(module, datamodule=data, ckpt_path=str(resume) if resume else None)
        trainer.save_checkpoint(final)
        result: dict[str, Any] = {"stage": name, "checkpoint": str(final), "train_time_s": time.perf_counter() - t0,
                                  "steps": trainer.global_step,
                                  "val": {k: float(v) for k, v in trainer.callback_metrics.items() if k.startswith("val/")}}
        if module.skipped_nonfinite:
            result["skipped_nonfinite_batches"] = module.skipped_nonfinite
        if cfg.evaluate_at_end:
            # the core of `python -m reloc.evaluate` (same numbers): writes stage_dir/eval-test/, logs test/...
            result["test"] = evaluate_stage(module, self.dm, stage_dir / "eval-test", checkpoint=final,
                                            device=trainer.strategy.root_device, precision=cfg.trainer.precision,
                                            loggers=trainer.loggers, step=trainer.global_step)
        # the resolved config this stage was trained with (reloc.reproduce reuses a stage only when it matches)
        write_text(stage_dir / "config.yaml", OmegaConf.to_yaml(cfg, resolve=True))
        write_json(stage_dir / "metrics.json", result)
        self.results[name] = result
        log.info("stage %s done in %.1fs -> %s", name, time.perf_counter() - t0, stage_dir)
        return result

    def run(self) -> dict[str, dict]:
        name = requested_stage(self.cfg)
        if name == "all":
            for s in PIPELINE:
                self.run_stage(s, requested=True, init_from="auto")
        else:
            init_from = self.cfg.stage.get("init_from", "auto") if self.cfg.get("stage") is not None else "auto"
            self.run_stage(name, requested=True, init_from=init_from)
        return self.results


def results_table(results: dict[str, dict]) -> str:
    """The per-condition test medians of the trained heads as a text table."""
    rows = []
    if "separate" in results and "test" in results["separate"]:
        rows += [("colour stream (stage 1)", results["separate"]["test"]["color"]),
                 ("depth stream (stage 1)", results["separate"]["test"]["depth"])]
    for s, label in (("finetune_fc", "dual-stream (stage 2)"), ("finetune_all", "dual-stream (stage 3)")):
        if s in results and "test" in results[s]:
            rows.append((label, results[s]["test"]["fused"]))
    if "single" in results and "test" in results["single"]:
        rows.append(("PoseNet", results["single"]["test"]["pose"]))
    if not rows:
        return "(no test results)"
    conds = ["all"] + [c for c in rows[0][1] if c != "all"]
    head = f"{'median error (m / deg)':<26}" + "".join(f"{c:>18}" for c in conds)
    lines = [head, "-" * len(head)]
    for label, m in rows:
        cells = "".join(f"{m[c]['median_position_m']:>9.3f} {m[c]['median_orientation_deg']:>6.2f}°" if c in m else f"{'-':>18}" for c in conds)
        lines.append(f"{label:<26}{cells}")
    n = {c: rows[0][1][c]["n"] for c in conds}
    lines.append("frames: " + ", ".join(f"{c} {n[c]}" for c in conds))
    return "\n".join(lines)


def train(cfg: DictConfig) -> float:
    """Run the configured stage(s); returns the final stage's validation median position error."""
    torch.set_float32_matmul_precision("high")
    runner = Runner(cfg)
    results = runner.run()
    table = results_table(results)
    print(f"\nTest results ({cfg.data.source} data, experiment folder {runner.exp_dir}):\n{table}\n", flush=True)
    last = list(results.values())[-1]
    return float(last["val"].get("val/median_position_m", float("nan")))


@hydra.main(config_path=str(CONF_DIR), config_name="train", version_base="1.3")
def main(cfg: DictConfig) -> float:
    try:
        return train(cfg)
    except (CheckpointError, FileNotFoundError, PermissionError, FloatingPointError) as e:
        log.error("%s", e)
        raise


if __name__ == "__main__":
    main()
