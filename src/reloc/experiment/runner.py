"""Training (``python -m reloc.train [+stage=...] [overrides]``, the app in :mod:`reloc.train`).

Stages (``+stage=``): ``separate`` → ``finetune_fc`` → ``finetune_all`` for the dual-stream network
(``all`` runs the three in one process), ``single`` for a PoseNet baseline. Without ``+stage`` a
dual-stream model runs ``all`` and a PoseNet model ``single``.

Every stage writes to ``${paths.exp_dir}/<stage>/``: ``final.ckpt`` (the weights at the end of the
stage, what the next stage starts from), ``last.ckpt`` (while it trains, for resuming a killed run;
removed once ``final.ckpt`` is written), ``best.ckpt`` (by ``val/median_position_m``), ``metrics.csv``
and ``metrics.json`` (test medians per condition; ``phases``: the seconds of the stage's phases, which :func:`train`
prints after its results, :func:`phase_table`), and
``eval-test/`` (per-frame ``predictions*.csv`` and ``metrics.json`` of :mod:`reloc.scoring.scorer`, the same
core as ``python -m reloc.evaluate``).
A stage's ``stage.init_from`` names the checkpoint it starts from; ``auto`` (default) is the
previous stage's ``final.ckpt`` in the same experiment folder, trained first when missing.

``train(cfg)`` returns the sweep objective (``objective.metrics`` of ``conf/train.yaml``: by default the
final stage's ``val/median_position_m + 0.02 * val/median_orientation_deg``). In a multirun (``-m``; the
``sweeps/`` definitions) every job trains in its own folder ``${paths.output_root}/sweeps/<sweep>/<time>/<job>``
and writes ``status.json`` there; failed jobs are recorded and tolerated up to ``sweep.max_failure_rate``
(:mod:`reloc.experiment.sweep`). Under DDP (``trainer=ddp``, docs/cluster.md) global rank zero writes the files.
"""

from __future__ import annotations

import contextlib
import copy
import json
import logging
import shutil
import time
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import torch
from hydra.utils import instantiate
from lightning.fabric.utilities.rank_zero import rank_zero_only
from lightning.pytorch.callbacks import ModelCheckpoint, ProgressBar
from lightning.pytorch.strategies.launchers import _MultiProcessingLauncher, _SubprocessScriptLauncher
from omegaconf import DictConfig, OmegaConf, open_dict
from torch.utils.data import TensorDataset

from reloc.common.atomic import check_writable, write_json, write_text
from reloc.experiment.checkpoints import CheckpointError, load_weights
from reloc.experiment.objective import Objective, ObjectiveError
from reloc.experiment.config_check import check_added_keys, check_config
from reloc.data.datamodule import precomputed_encoding, resumable_loader, resume_loader
from reloc.experiment.provenance import config_differences, weight_config
from reloc.scoring.refinement import stage_refiner
from reloc.scoring.scorer import evaluate_stage
from reloc.scoring.summary import describe_worse, results_table
from reloc.report.evaluation import write_report
from reloc.experiment.loggers import build_loggers, finish_loggers
from reloc.common.paths import CONF_DIR
from reloc.experiment.layout import (
    BEST_STEM,
    FINAL,
    LAST,
    LAST_STEM,
    METRICS_JSON,
    STAGE_FILES,
    ExperimentLayout,
    stage_dir_of,
)
from reloc.experiment.registry import ALL, PIPELINE, PREVIOUS, STAGE_INFO, STAGE_NAMES
from reloc.experiment.stages.modules import STAGES, FinetuneFCStage, FrozenStreamCache
from reloc.experiment.progress import JobPlan
from reloc.common.timing import PhaseClock

log = logging.getLogger("reloc.train")

KNOWN_STAGES = (*STAGE_NAMES, ALL)


class FeatureDataModule(L.LightningDataModule):
    """Stage two's data: precomputed (features, pose) pairs for training, the images for validation."""

    def __init__(self, feats: torch.Tensor, poses: torch.Tensor, batch_size: int, images: L.LightningDataModule):
        super().__init__()
        self.train_set = TensorDataset(feats, poses)
        self.batch_size = batch_size
        self.images = images

    def train_dataloader(self):
        loader = resumable_loader(self.train_set, self.batch_size, self.images.seed, drop_last=False)
        if self.images.resume is not None:
            resume_loader(loader, *self.images.resume)
        return loader

    def val_dataloader(self):
        return self.images.val_dataloader()

    def test_dataloader(self):
        return self.images.test_dataloader()


def use_channels_last(setting: Any, device: torch.device) -> bool:
    """``channels_last`` of ``conf/train.yaml``: ``auto`` is on for a CUDA device and the CPU (oneDNN's
    convolutions, the depthwise ones of EfficientNet-Lite above all, run a quarter faster on it: docs/benchmarks.md),
    off elsewhere."""
    if setting == "auto":
        return device.type in ("cuda", "cpu")
    if not isinstance(setting, bool):
        raise ValueError(f"channels_last={setting!r}: expected auto, true or false")
    return setting


def default_stage(cfg: DictConfig) -> str:
    return ALL if cfg.model.name == "dual_stream" else "single"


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
        self.layout = ExperimentLayout(self.exp_dir)
        check_writable(self.exp_dir, "set paths.output_root=... to a writable folder")
        self.dm = instantiate(cfg.data, _recursive_=False)
        self.results: dict[str, dict] = {}
        #: the seconds of every phase (the data module's, when it keeps them, and the stages'): ``phases`` of each
        #: stage's metrics.json
        self.clock: PhaseClock = getattr(self.dm, "clock", None) or PhaseClock()
        #: stage one's and two's streams' outputs of the validation and test frames, computed once
        self.stream_cache = FrozenStreamCache()
        #: the stages this job trains (:meth:`job_plan`; set by :meth:`run`), and this runner's key in it when it
        #: is not the stage's name (``baseline``)
        self.plan: JobPlan | None = None
        self.plan_key: str | None = None

    # -- chaining ---------------------------------------------------------------------------
    def init_checkpoint(self, name: str, init_from: str | None) -> Path | None:
        if name not in PREVIOUS:
            return None
        prev = PREVIOUS[name]
        if init_from in (None, "auto"):
            path = self.layout.final(prev)
            if not path.is_file():
                log.warning("stage %s starts from %s, which is missing: training stage %s first", name, path, prev)
                self.run_stage(prev, requested=False)
            return path
        path = Path(init_from).expanduser()
        if not path.is_file():
            raise FileNotFoundError(
                f"stage {name}: stage.init_from={path} does not exist. It is written by stage {prev}: "
                f"`python -m reloc.train +stage={prev} name={self.cfg.name}` (then {self.layout.final(prev)}), "
                "or leave stage.init_from=auto to train it first"
            )
        return path

    # -- one stage --------------------------------------------------------------------------
    def build_module(self, name: str):
        cfg = self.cfg
        extra = {"same_init": cfg.model.get("same_init", True)} if name == "separate" else {}
        if name == "finetune_all":
            extra["freeze_bn"] = bool(cfg.stages[name].get("freeze_bn", False))
        module = STAGES[name](
            model=cfg.model,
            encoding=cfg.encoding,
            loss=cfg.loss,
            optimizer=instantiate(cfg.optimizer),
            scheduler=instantiate(cfg.scheduler) if cfg.get("scheduler") else None,
            crop=cfg.crop,
            lr_scale=cfg.stages[name].lr_scale,
            fail_on_nonfinite=cfg.fail_on_nonfinite,
            short_side=cfg.data.get("short_side"),
            augment=cfg.get("augment"),
            depth_augment=self.staged("depth_augment", name),
            occlude=self.staged("occlude", name),
            crop_pose=cfg.crop_pose,
            **extra,
        )
        # stage one's last validation and test pass give stage two, whose streams are those weights frozen, their
        # streams' outputs; stage three trains the streams, so nothing is kept for it
        if name in ("separate", "finetune_fc"):
            module.stream_cache = self.stream_cache
        else:
            self.stream_cache.clear()
        return module

    def staged(self, key: str, name: str) -> dict | None:
        """The augmentation settings ``cfg[key]`` for stage ``name`` without their ``stages`` list, or None where
        they are off or ``<key>.stages`` does not name this stage (no ``stages``: every stage)."""
        da = self.cfg.get(key)
        if not da:
            return None
        da = OmegaConf.to_container(da, resolve=True)
        stages = da.pop("stages", None)
        return da if stages is None or name in stages else None

    def build_trainer(self, name: str, stage_dir: Path) -> L.Trainer:
        cfg = self.cfg
        scfg = cfg.stages[name]
        callbacks = [instantiate(c) for c in (cfg.get("callbacks") or {}).values() if c is not None]
        if not cfg.trainer.get("enable_progress_bar", True):
            callbacks = [c for c in callbacks if not isinstance(c, ProgressBar)]
        key = self.plan_key or name
        plan = self.plan if self.plan is not None and key in self.plan else JobPlan.alone(key, scfg.max_steps)
        for c in callbacks:  # reloc.experiment.progress: the stage's place in the job, its steps, the time left
            if isinstance(c, ProgressBar) and callable(getattr(c, "attach", None)):
                c.attach(plan, key)
        callbacks += [
            self.TimedValidation(self.clock),  # the validation passes inside fit: the stage's "validation" phase
            # after each validation (every val_every steps), when that step's rows of metrics.csv are written: a run
            # killed after it resumes with its history complete (keep_history)
            ModelCheckpoint(dirpath=stage_dir, filename=LAST_STEM, save_on_train_epoch_end=False,
                            save_top_k=1, enable_version_counter=False),
            # weights only: best.ckpt is for evaluation, last.ckpt (with optimiser state) for resuming
            ModelCheckpoint(dirpath=stage_dir, filename=BEST_STEM, monitor="val/median_position_m", mode="min",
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
        )

    # -- resuming a killed stage ------------------------------------------------------------------
    def resume_point(self, name: str, stage_dir: Path, module) -> tuple[Path | None, dict | None]:
        """``(last.ckpt, what it resumes)`` when ``stage_dir`` holds an interrupted run to continue, else
        ``(None, None)``.

        ``resume`` (``conf/train.yaml``): ``auto`` continues it when the config its checkpoint recorded has the
        same weight-determining values as this run's (:func:`reloc.experiment.provenance.weight_config`, the comparison
        ``reloc.reproduce`` uses) and stops naming the keys otherwise; ``force`` continues with the new values
        (listed in ``metrics.json``'s ``resumed.changed``); ``never`` starts the stage again.
        """
        last = stage_dir / LAST
        if not last.is_file() or (stage_dir / FINAL).is_file():
            return None, None
        mode = str(self.cfg.get("resume", "auto"))
        if mode not in ("auto", "force", "never"):
            raise ValueError(f"resume={mode!r}: expected auto (continue an interrupted stage when its config matches), "
                             "force (continue it with this config) or never (train the stage again)")
        if mode == "never":
            log.warning("stage %s: resume=never: training it again from its start (discarding %s)", name, last)
            return None, None
        try:
            ck = torch.load(last, map_location="cpu", weights_only=False, mmap=True)
        except Exception as e:  # truncated by a kill during a copy, or another file
            raise CheckpointError(
                f"{last}: the interrupted run's checkpoint cannot be read ({type(e).__name__}: {e}); delete it, or "
                f"add resume=never, to train stage {name} from its start"
            ) from e
        meta = ck.get("reloc") or {}
        recorded = meta.get("config")
        if recorded is None:
            changed = ["(the checkpoint records no config: written by an older reloc)"]
        else:
            changed = config_differences(weight_config(recorded, name), weight_config(self.cfg, name))
        if changed and mode != "force":
            shown = "; ".join(changed[:12]) + (f"; and {len(changed) - 12} more" if len(changed) > 12 else "")
            raise ValueError(
                f"stage {name}: {last} is an interrupted run of another configuration ({shown}). Run the same command "
                "as before to resume it, add resume=force to continue it with these values (recorded in "
                f"{METRICS_JSON}), or resume=never to train the stage again"
            )
        loops = (ck.get("loops") or {}).get("fit_loop") or {}
        # saved in on_train_batch_end: the epoch's batches "processed" include this step's, "completed" not yet
        epoch = int(((loops.get("epoch_progress") or {}).get("current") or {}).get("completed", 0))
        batches = int(((loops.get("epoch_loop.batch_progress") or {}).get("current") or {}).get("processed", 0))
        step = int(ck.get("global_step", 0))
        if changed:
            log.warning("stage %s: resume=force: continuing %s (step %d) with a changed config: %s", name, last, step,
                        "; ".join(changed))
        else:
            log.info("stage %s: resuming the interrupted run from %s (step %d, its config matches)", name, last, step)
        return last, {"step": step, "changed": changed, "position": (epoch, batches),
                      "train_time_s": float(meta.get("train_time_s", 0.0))}

    # -- distributed runs (trainer=ddp | ddp_cpu, SLURM tasks): see docs/cluster.md -----------------
    class FinalCheckpoint(L.Callback):
        """Writes the stage's ``final.ckpt`` when ``fit`` ends, in the training processes.

        ``trainer.save_checkpoint`` writes on global rank zero only (all ranks meet in its barrier). It runs
        here rather than after ``fit`` because with ``ddp_spawn`` only the workers hold the step count and
        the optimiser state (the main process gets the weights back, nothing else).
        """

        def __init__(self, path: Path):
            self.path = path

        def on_fit_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
            trainer.save_checkpoint(self.path)
            if trainer.is_global_zero:  # final.ckpt holds all of last.ckpt's state (and is newer): no resume needs it
                (stage_dir_of(self.path) / LAST).unlink(missing_ok=True)

    class TimedValidation(L.Callback):
        """Counts each validation pass inside ``fit`` as the ``validation`` phase of a
        :class:`~reloc.common.timing.PhaseClock` (the seconds are not the ``training`` phase's)."""

        def __init__(self, clock: PhaseClock):
            self.clock = clock

        def on_validation_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
            self.clock.start("validation")

        def on_validation_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
            self.clock.stop("validation")

    class KeepBetterStart(L.Callback):
        """``stages.<name>.keep_better_start``: when ``fit`` ends (before :class:`FinalCheckpoint` writes), compare the
        stage's last validation with the previous stage's (its ``metrics.json`` ``val``, the same weights the stage
        started from) on each term of the sweep objective (``objective.metrics``: the primary head's position and
        orientation by default), and where the stage ended worse in any of them put the previous stage's weights
        back, so ``final.ckpt`` holds a stage no worse than the one before it. ``decision`` says what happened
        (``metrics.json`` ``kept_start``: the terms that got worse, both objectives, the trained weights' validation)."""

        def __init__(self, init: Path, previous: str, previous_val: dict, objective):
            self.init, self.previous, self.previous_val, self.objective = init, previous, previous_val, objective
            self.decision: dict | None = None

        def on_fit_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
            trained_val = {k: float(v) for k, v in trainer.callback_metrics.items() if k.startswith("val/")}
            where = f"stage {pl_module.stage_name}"
            try:
                start = self.objective.value(self.previous_val, f"{where}'s start ({self.previous})")
                end = self.objective.value(trained_val, where)
            except ObjectiveError as e:
                log.warning("%s: keep_better_start cannot compare (%s): the trained weights are kept", where, e)
                return
            worse = {m: [trained_val[m], float(self.previous_val[m])] for m, w in self.objective.terms.items()
                     if w * (trained_val[m] - float(self.previous_val[m])) > 0}
            self.decision = {"kept": bool(worse), "previous": self.previous, "worse_in": worse,
                             "start_objective": start, "trained_objective": end, "trained_val": trained_val}
            if worse:
                load_weights(pl_module, self.init, from_stages=(self.previous,))
                log.warning("%s ended worse on validation than it started (%s): %s keeps the %s weights it started "
                            "from", where, describe_worse(worse), FINAL, self.previous)

    def keep_better_start(self, name: str, init: Path | None) -> KeepBetterStart | None:
        """The :class:`KeepBetterStart` callback of stage ``name``, or None where it is off or there is nothing to
        compare (no previous stage, its ``metrics.json`` has no validation metrics, or the validation frames are the
        test frames: choosing by them would be choosing by the test split)."""
        if init is None or not self.cfg.stages[name].get("keep_better_start", False):
            return None
        if self.dm.val_is_test():
            log.warning("stage %s: keep_better_start is on, but the validation frames are the test frames (the dataset "
                        "has no validation split): the trained weights are kept, so the test split chooses nothing "
                        "(give a validation split to compare: data.val_blocks, cut from the training sequences, "
                        "data.val_split or a ValSplit.txt)", name)
            return None
        prev = PREVIOUS[name]
        path = ExperimentLayout(init.resolve().parent.parent).metrics_json(prev)  # beside <exp>/<prev>/final.ckpt
        val = json.loads(path.read_text()).get("val") if path.is_file() else None
        if not val:
            log.warning("stage %s: keep_better_start is on, but %s holds no validation metrics of the weights it "
                        "starts from (%s): the trained weights are kept", name, path, init)
            return None
        return self.KeepBetterStart(init, prev, val, Objective.from_config(self.cfg))

    @staticmethod
    def spawned(trainer: L.Trainer) -> bool:
        """Whether ``fit`` ran in spawned worker processes (``ddp_spawn``) and this is the main process."""
        return isinstance(trainer.strategy.launcher, _MultiProcessingLauncher)

    @staticmethod
    def check_ddp_launch(trainer: L.Trainer) -> None:
        """Stop before ``trainer.strategy=ddp`` starts its other processes inside a multirun.

        That strategy starts them by running the command line again (with ``LOCAL_RANK`` set), which in a
        multirun (``-m``; every job of ``hydra/launcher=local``) would start the whole sweep again.
        """
        launcher = trainer.strategy.launcher
        if not isinstance(launcher, _SubprocessScriptLauncher) or launcher.num_processes < 2:
            return
        if launcher.cluster_environment.creates_processes_externally:  # SLURM tasks, torchrun, already started
            return
        from hydra.core.hydra_config import HydraConfig
        from hydra.types import RunMode

        if HydraConfig.initialized() and HydraConfig.get().mode == RunMode.MULTIRUN:
            raise ValueError(
                f"trainer.strategy=ddp with trainer.devices={launcher.num_processes} starts "
                "its other processes by running the command line again, which in a multirun (-m, hydra/launcher=local) "
                "would start the sweep again; use trainer.strategy=ddp_spawn in a local sweep, or hydra/launcher=slurm "
                "(SLURM starts one task per GPU)"
            )

    @staticmethod
    def fitted_steps(trainer: L.Trainer, final: Path) -> int:
        """Optimiser steps of the stage: ``trainer.global_step``, or under ``ddp_spawn`` (whose main process
        ran no loop) the workers' count saved in ``final.ckpt``."""
        if Runner.spawned(trainer):
            return int(torch.load(final, map_location="cpu", mmap=True, weights_only=False)["global_step"])
        return trainer.global_step

    @staticmethod
    @contextlib.contextmanager
    def rank_zero_writes(trainer: L.Trainer, what: str):
        """``with Runner.rank_zero_writes(trainer, what) as zero: if zero: ...``: the evaluation and the files
        of a stage happen on global rank zero only (the only process with ``ddp_spawn``); under DDP the other
        ranks wait for it at the end of the block and stop with an error if it failed, so none waits forever."""
        if trainer.world_size > 1 and not trainer.is_global_zero:
            log.info("%s: global rank %d of %d leaves the test evaluation and the stage's files to rank zero",
                     what, trainer.global_rank, trainer.world_size)
            yield False
            if not trainer.strategy.broadcast(True, src=0):
                raise RuntimeError(f"{what}: global rank zero failed after training (see its log); "
                                   f"rank {trainer.global_rank} stops too")
            return
        try:
            yield True
        except BaseException:
            with contextlib.suppress(Exception):
                trainer.strategy.broadcast(False, src=0)  # tell the waiting ranks
            raise
        trainer.strategy.broadcast(True, src=0)

    def run_stage(self, name: str, requested: bool = True, init_from: str | None = "auto") -> dict:
        cfg = self.cfg
        stage_dir = self.layout.stage_dir(name)
        final = self.layout.final(name)
        if not requested and final.is_file() and self.layout.metrics_json(name).is_file():
            log.info("stage %s: reusing %s", name, final)
            self.results[name] = json.loads(self.layout.metrics_json(name).read_text())
            self.results[name]["reused"] = True  # (not written back) its phases are not this job's
            return self.results[name]
        init = self.init_checkpoint(name, init_from)
        t0 = time.perf_counter()
        clock_at_start = self.clock.snapshot()
        L.seed_everything(cfg.seed, workers=True, verbose=False)
        module = self.build_module(name)
        if module.inputs.get("encoding"):
            self.dm.dataset("train").require_depth(f"model={cfg.model.name} with depth encoding {module.inputs['encoding']!r}")
        self.dm.use_encoding(precomputed_encoding(module, cfg.encoding.precompute))
        if init is not None:
            meta = load_weights(module, init, from_stages=(PREVIOUS[name],))
            log.info("stage %s: starting from %s (a %s checkpoint)", name, init, meta["stage"])
            if name == "finetune_fc" and meta["stage"] == "separate":  # fusion layers not trained yet
                module.init_fusion(str(cfg.model.get("fusion_init", "random")))
        elif cfg.get("standardize_targets", False):
            poses = np.stack([np.asarray(f.pose, dtype=np.float64) for f in self.dm.dataset("train").frames])
            module.set_pose_prior(torch.from_numpy(poses), orientation=bool(cfg.get("standardize_orientation", False)))
        stage_dir.mkdir(parents=True, exist_ok=True)
        module.run_config = OmegaConf.to_container(cfg, resolve=True)  # recorded in every checkpoint (resume check)
        resume, resumed = self.resume_point(name, stage_dir, module)
        if resume is None:  # a fresh start: nothing of an earlier run of this stage stays
            for old in STAGE_FILES:
                (stage_dir / old).unlink(missing_ok=True)
            shutil.rmtree(self.layout.eval_dir(name, "test"), ignore_errors=True)  # the old weights' predictions
        else:
            keep_history(self.layout.metrics_csv(name), resumed["step"])
        trainer = self.build_trainer(name, stage_dir)
        self.check_ddp_launch(trainer)
        module.accelerate(channels_last=use_channels_last(cfg.get("channels_last", "auto"), trainer.strategy.root_device),
                          compile=bool(cfg.get("compile", False)))
        data = self.dm
        if isinstance(module, FinetuneFCStage):
            scfg = cfg.stages[name]
            tf = time.perf_counter()
            module.to(trainer.strategy.root_device)
            with self.clock.phase("stream_features"):
                feats, poses = module.compute_features(self.dm.train_eval_dataloader(), crops=scfg.feature_crops)
            module.cpu()
            log.info("stage %s: computed %d frozen stream features (%d crops/frame) in %.1fs",
                     name, len(feats), scfg.feature_crops, time.perf_counter() - tf)
            data = FeatureDataModule(feats, poses, scfg.feature_batch_size, self.dm)
        guard = self.keep_better_start(name, init)
        if guard is not None:  # before final.ckpt is written
            trainer.callbacks.append(guard)
        trainer.callbacks.append(self.FinalCheckpoint(final))  # final.ckpt: written by rank zero when fit ends
        if resume is not None and trainer.world_size > 1:
            log.warning("stage %s: resuming under DDP (%d processes): weights, optimiser and RNG states are restored, but "
                        "Lightning's distributed sampler orders the remaining frames differently from an uninterrupted "
                        "run, so its metrics will differ slightly (exact resume holds for one process)",
                        name, trainer.world_size)
        self.dm.resume = resumed["position"] if resumed else None
        module.train_time_before = resumed["train_time_s"] if resumed else 0.0
        try:
            with self.clock.phase("training"):
                trainer.fit(module, datamodule=data, ckpt_path=str(resume) if resume else None)
        finally:
            self.dm.resume = None
        steps = self.fitted_steps(trainer, final)
        result: dict[str, Any] = {"stage": name, "checkpoint": str(final),
                                  "train_time_s": module.train_time_before + time.perf_counter() - t0, "steps": steps,
                                  "val": {k: float(v) for k, v in trainer.callback_metrics.items() if k.startswith("val/")}}
        if guard is not None and guard.decision is not None:
            result["kept_start"] = guard.decision
            if guard.decision["kept"]:  # final.ckpt holds the previous stage's weights: their validation metrics
                result["val"] = dict(guard.previous_val)
        if resumed:
            result["resumed"] = {k: resumed[k] for k in ("step", "changed")}
        if module.skipped_nonfinite:
            result["skipped_nonfinite_batches"] = module.skipped_nonfinite
        # under ddp_spawn the test medians go to metrics.json only: the workers that held the loggers' runs are gone
        eval_loggers = () if self.spawned(trainer) else trainer.loggers
        # the test evaluation in the default memory layout, as `python -m reloc.evaluate` runs it: the same digits
        module.accelerate(channels_last=False)
        with self.rank_zero_writes(trainer, f"stage {name}") as zero:  # DDP: rank zero evaluates and writes
            if zero:
                # the scene map beside the checkpoint and the refinement thresholds chosen on validation, also
                # without a test evaluation, so the checkpoint can refine (reloc.scoring.refinement)
                with self.clock.phase("refine_setup"):
                    refiner = stage_refiner(cfg.get("refine"), module, self.dm, stage_dir,
                                            device=trainer.strategy.root_device, precision=cfg.trainer.precision)
                if cfg.evaluate_at_end:
                    # the core of `python -m reloc.evaluate` (same numbers): writes stage_dir/eval-test/, logs test/...
                    with self.clock.phase("test"):
                        result["test"] = evaluate_stage(module, self.dm, self.layout.eval_dir(name, "test"),
                                                        checkpoint=final, device=trainer.strategy.root_device,
                                                        precision=cfg.trainer.precision, loggers=eval_loggers,
                                                        step=steps, refiner=refiner, report=write_report)
                # the resolved config this stage was trained with (reloc.reproduce reuses a stage when it matches)
                write_text(self.layout.config(name), OmegaConf.to_yaml(cfg, resolve=True))
                result["phases"] = self.stage_phases(clock_at_start, t0)
                write_json(self.layout.metrics_json(name), result)
                # one dashboard run per stage: W&B run finished, TensorBoard closed
                finish_loggers(trainer.loggers, result)
        self.results[name] = result
        log.info("stage %s done in %.1fs -> %s", name, time.perf_counter() - t0, stage_dir)
        return result

    def stage_phases(self, clock_at_start: dict[str, float], t0: float) -> dict[str, float]:
        """``{phase: seconds}`` of the stage that started at ``t0`` (``time.perf_counter``) with :attr:`clock` at
        ``clock_at_start``: the data phases that ran in it (``render_benchmark`` or ``find_benchmark``,
        ``frame_cache``, ``depth_encoding``), ``stream_features`` (stage two), ``training`` (``fit`` less its
        validation and data work), ``validation``, ``test`` and ``other`` (the rest: building the module and the
        trainer, loading weights, writing files). A resumed stage's are this process's."""
        phases = self.clock.since(clock_at_start)
        phases["other"] = max(0.0, time.perf_counter() - t0 - sum(phases.values()))
        return {k: round(v, 3) for k, v in sorted(phases.items(), key=lambda kv: _phase_order(kv[0]))}

    def job_plan(self, name: str, init_from: str | None = "auto") -> JobPlan:
        """The stages ``run_stage(name)`` trains, in order (``all``: the pipeline; otherwise the missing stages it
        starts from, with ``init_from`` ``auto``, then ``name``), and the same-budget baseline when the job ends
        with stage three: what the progress shows (:mod:`reloc.experiment.progress`)."""
        names = list(PIPELINE) if name == ALL else [name]
        if name != ALL and init_from in (None, "auto"):
            while names[0] in PREVIOUS and not self.layout.final(PREVIOUS[names[0]]).is_file():
                names.insert(0, PREVIOUS[names[0]])
        stages = [(n, n, int(self.cfg.stages[n].max_steps)) for n in names]
        if name in (ALL, PIPELINE[-1]) and self.cfg.get("baseline"):
            model = str(self.cfg.baseline)
            stages.append(("baseline", model, int(self.baseline_config(model).stages.single.max_steps)))
        return JobPlan(stages)

    def run(self) -> dict[str, dict]:
        name = requested_stage(self.cfg)
        init_from = "auto"
        if name != ALL and self.cfg.get("stage") is not None:
            init_from = self.cfg.stage.get("init_from", "auto")
        self.plan = self.job_plan(name, init_from)
        if name == ALL:
            for s in PIPELINE:
                self.run_stage(s, requested=True, init_from="auto")
        else:
            self.run_stage(name, requested=True, init_from=init_from)
        if name in (ALL, PIPELINE[-1]) and self.cfg.get("baseline"):
            self.results["baseline"] = self.run_baseline(self.cfg.baseline)
        return self.results

    def baseline_config(self, model: str) -> DictConfig:
        """This run's config with ``model`` (a ``conf/model`` name, e.g. ``posenet_rgb``) on the same backbone,
        weights and dropout, trained by ``+stage=single`` for as many steps on images as the dual-stream network
        had (stages one and three) into ``<exp_dir>/baseline-<model>/``."""
        path = CONF_DIR / "model" / f"{model}.yaml"
        if not path.is_file():
            raise ValueError(f"baseline={model}: no such model config {path}; use a conf/model name such as posenet_rgb")
        cfg = copy.deepcopy(self.cfg)
        with open_dict(cfg):
            cfg.model = OmegaConf.merge(OmegaConf.load(path), {k: self.cfg.model[k] for k in ("backbone", "pretrained", "dropout")})
            if cfg.model.name != "posenet":
                raise ValueError(f"baseline={model}: a baseline is a PoseNet (conf/model/posenet_*.yaml), got {cfg.model.name}")
            st = self.cfg.stages
            cfg.stages.single.max_steps = int(st.separate.max_steps + st.finetune_all.max_steps)
            cfg.stages.single.val_every = int(cfg.stages.single.max_steps)
            cfg.paths.exp_dir = str(self.layout.baseline_dir(model))
            cfg.stage = {"name": "single"}
        return cfg

    def run_baseline(self, model: str) -> dict:
        cfg = self.baseline_config(str(model))
        log.info("baseline: %s on the same backbone for %d steps (stages one + three) in %s", model,
                 cfg.stages.single.max_steps, cfg.paths.exp_dir)
        runner = Runner(cfg)
        runner.dm = self.dm  # the same data (and cache)
        runner.clock, runner.plan, runner.plan_key = self.clock, self.plan, "baseline"  # timed and shown in this job
        return {**runner.run_stage("single"), "baseline": str(model)}


def keep_history(csv_path: Path, step: int) -> None:
    """A resumed stage's ``metrics.csv`` up to the checkpoint's ``step`` (what was logged after it, before the
    kill, is logged again by the resumed run), so the file ends as the uninterrupted run's would."""
    if not csv_path.is_file():
        return
    import csv
    import io

    with csv_path.open(newline="") as f:
        reader = csv.DictReader(f)
        fields = reader.fieldnames or []
        rows = [r for r in reader if not r.get("step") or float(r["step"]) < step]  # logged at global step - 1
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=fields)  # the line ends of Lightning's CSV writer, which appends to it
    w.writeheader()
    w.writerows(rows)
    write_text(csv_path, buf.getvalue())


#: the phases of a stage's metrics.json ``phases`` (:meth:`Runner.stage_phases`) in the order of
#: :func:`phase_table`, as it names them; the first four are the data's, shown once for the job
PHASE_LABELS = {
    "render_benchmark": "rendering the benchmark",
    "find_benchmark": "finding the rendered benchmark (cached)",
    "frame_cache": "reading and caching the frames",
    "depth_encoding": "encoding the depth (once per frame)",
    "stream_features": "frozen stream features",
    "training": "training",
    "validation": "validation",
    "refine_setup": "scene map and refinement thresholds (validation pass)",
    "test": "test evaluation",
    "other": "set-up and files",
}
DATA_PHASES = ("render_benchmark", "find_benchmark", "frame_cache", "depth_encoding")


def _phase_order(phase: str) -> int:
    return list(PHASE_LABELS).index(phase) if phase in PHASE_LABELS else len(PHASE_LABELS)


def phase_rows(results: dict[str, dict]) -> list[tuple[str, float]]:
    """``(what, seconds)`` of every phase the stages of ``results`` (:meth:`Runner.run`'s, or their metrics.json
    files by stage name, ``baseline`` for the baseline's) timed in this job: the data phases summed over the
    stages first, then each stage's in the order it ran; stages reused from an earlier job are left out."""
    data: dict[str, float] = {}
    rows: list[tuple[str, float]] = []
    for key, r in results.items():
        phases = r.get("phases")
        if not phases or r.get("reused"):
            continue
        if key == "baseline":
            label = f"baseline {r.get('baseline', '')}".rstrip()
        else:
            label = f"{STAGE_INFO[key].label} ({key})" if key in STAGE_INFO else key
        for phase, seconds in sorted(phases.items(), key=lambda kv: _phase_order(kv[0])):
            if phase in DATA_PHASES:
                data[phase] = data.get(phase, 0.0) + float(seconds)
            else:
                rows.append((f"{label}: {PHASE_LABELS.get(phase, phase)}", float(seconds)))
    return [(PHASE_LABELS[p], data[p]) for p in DATA_PHASES if p in data] + rows


def phase_table(results: dict[str, dict]) -> str:
    """One line per phase of :func:`phase_rows`: its seconds and share of their total, then the total."""
    rows = phase_rows(results)
    if not rows:
        return "(no phases timed)"
    total = sum(s for _, s in rows)
    width = max(40, *(len(w) for w, _ in rows))
    head = f"{'phase':<{width}} {'seconds':>9} {'share':>6}"
    lines = [head, "-" * len(head)]
    lines += [f"{what:<{width}} {s:>9.1f} {100 * s / total if total else 0:>5.0f}%" for what, s in rows]
    lines.append(f"{'total':<{width}} {total:>9.1f} {100 if total else 0:>5.0f}%")
    return "\n".join(lines)


def train(cfg: DictConfig) -> float:
    """Run the configured stage(s); returns the objective of the final stage (what a sweeper minimises).

    The objective is ``objective.metrics`` (:class:`reloc.experiment.sweep.Objective`) of the final stage's validation
    metrics: by default ``val/median_position_m + 0.02 * val/median_orientation_deg``. A metric the final stage
    does not log is an :class:`reloc.experiment.sweep.ObjectiveError` before anything trains; so is a NaN/Inf objective.
    """
    from reloc.experiment.objective import final_stage

    check_config(cfg, "reloc.train")  # every value's type and range, before anything is built
    torch.set_float32_matmul_precision("high")
    stage = final_stage(requested_stage(cfg))
    objective = Objective.from_config(cfg)
    objective.check_stage(stage)
    runner = Runner(cfg)
    results = runner.run()
    if rank_zero_only.rank == 0:  # under DDP the other ranks hold no test results
        table = results_table(results)
        print(f"\nTest results ({cfg.data.source} data, experiment folder {runner.exp_dir}):\n{table}\n", flush=True)
        print(f"Where the time went (phases of this job):\n{phase_table(results)}\n", flush=True)
    last = results[stage] if stage in results else list(results.values())[-1]
    return objective.value(last["val"], where=f"stage {stage} (its validation metrics)")


#: the errors a run reports in one line (a bad value, file or checkpoint, named in the message): logged, and in a
#: plain run the app exits with status 1 without a traceback (HYDRA_FULL_ERROR=1 keeps it; reloc.common.cli)
EXPECTED_ERRORS = (CheckpointError, FileNotFoundError, PermissionError, FloatingPointError, ValueError)


def train_job(cfg: DictConfig, overrides: list[str] | None) -> float:
    """``python -m reloc.train``: :func:`train` recorded as a sweep job (in a multirun each job trains in its own
    folder and writes ``status.json``, :mod:`reloc.experiment.sweep`); returns the objective."""
    from reloc.experiment.objective import final_stage
    from reloc.experiment.sweep import SweepJob

    job = SweepJob.start(cfg)
    try:
        check_added_keys(overrides)
        value = train(cfg)
    except BaseException as e:  # recorded (failed + traceback), then raised: Hydra's sweepers decide what follows
        job.failed(e)
        raise
    job.succeeded(value, Objective.from_config(cfg).weights, final_stage(requested_stage(cfg)), cfg.paths.exp_dir)
    return value
