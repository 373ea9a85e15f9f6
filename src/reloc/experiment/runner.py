"""A training job (``python -m reloc.train``): its stages chained through the experiment folder, each built, fitted, evaluated and written; the baseline.

Stages (``+stage=``): ``separate`` → ``finetune_fc`` → ``finetune_all`` for the dual-stream network (``all`` runs
the three in one process), ``single`` for a PoseNet baseline; without ``+stage`` a dual-stream model runs ``all`` and
a PoseNet model ``single``. Each writes the files of :mod:`reloc.experiment.layout` into ``${paths.exp_dir}/<stage>/``;
``stage.init_from`` names the checkpoint it starts from (``auto``: the previous stage's ``final.ckpt`` in the same
folder, trained first when missing).

``train(cfg)`` returns the sweep objective (``objective.metrics``, :mod:`reloc.experiment.objective`); in a multirun
every job trains in its own folder and writes ``status.json`` (:mod:`reloc.experiment.sweep`). Under DDP
(``trainer=ddp``, docs/cluster.md) global rank zero writes the files.
"""

from __future__ import annotations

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
from omegaconf import DictConfig, OmegaConf, open_dict
from torch.utils.data import TensorDataset

from reloc.common.atomic import check_writable, write_json, write_text
from reloc.common.config import to_plain
from reloc.common.paths import CONF_DIR
from reloc.common.timing import PhaseClock
from reloc.data.datamodule import precomputed_encoding, resumable_loader
from reloc.experiment.callbacks import FinalCheckpoint, TimedValidation, keep_better_start
from reloc.experiment.checkpoints import CheckpointError, build_module, load_weights
from reloc.experiment.checkpoints import requested_stage as asked_stage
from reloc.experiment.config_check import check_added_keys, check_config
from reloc.experiment.distributed import check_ddp_launch, fitted_steps, rank_zero_writes, spawned
from reloc.experiment.layout import BEST_STEM, LAST_STEM, STAGE_FILES, ExperimentLayout
from reloc.experiment.loggers import build_loggers, finish_loggers
from reloc.experiment.objective import Objective
from reloc.experiment.progress import JobPlan
from reloc.experiment.registry import ALL, PIPELINE, PREVIOUS
from reloc.experiment.resume import keep_history, resume_point
from reloc.experiment.stages.modules import FinetuneFCStage, FrozenStreamCache
from reloc.experiment.summary import phase_order, phase_table
from reloc.report.evaluation import write_report
from reloc.scoring.refinement import stage_refiner
from reloc.scoring.scorer import evaluate_stage
from reloc.scoring.summary import results_table

log = logging.getLogger("reloc.train")

class FeatureDataModule(L.LightningDataModule):
    """Stage two's data: precomputed (features, pose) pairs for training, the images for validation."""

    def __init__(self, feats: torch.Tensor, poses: torch.Tensor, batch_size: int, images: L.LightningDataModule):
        super().__init__()
        self.train_set = TensorDataset(feats, poses)
        self.batch_size = batch_size
        self.images = images

    def train_dataloader(self):
        return resumable_loader(self.train_set, self.batch_size, self.images.seed, drop_last=False)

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


def requested_stage(cfg: DictConfig) -> str:
    """The stage ``+stage=`` names (without it: ``all`` for a dual-stream model, ``single`` for a PoseNet), checked
    against the model."""
    name = asked_stage(cfg) or (ALL if cfg.model.name == "dual_stream" else "single")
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
        """Stage ``name``'s module from this run's config (:func:`reloc.experiment.checkpoints.build_module`)."""
        module = build_module(self.cfg, name)
        # stage one's last validation and test pass give stage two, whose streams are those weights frozen, their
        # streams' outputs; stage three trains the streams, so nothing is kept for it
        if name in ("separate", "finetune_fc"):
            module.stream_cache = self.stream_cache
        else:
            self.stream_cache.clear()
        return module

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
            TimedValidation(self.clock),  # the validation passes inside fit: the stage's "validation" phase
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
        module.run_config = to_plain(cfg)  # recorded in every checkpoint (resume check)
        resume, resumed = resume_point(cfg, name, stage_dir)
        if resume is None:  # a fresh start: nothing of an earlier run of this stage stays
            for old in STAGE_FILES:
                (stage_dir / old).unlink(missing_ok=True)
            shutil.rmtree(self.layout.eval_dir(name, "test"), ignore_errors=True)  # the old weights' predictions
        else:
            keep_history(self.layout.metrics_csv(name), resumed["step"])
        trainer = self.build_trainer(name, stage_dir)
        check_ddp_launch(trainer)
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
        guard = keep_better_start(cfg, self.dm, name, init)
        if guard is not None:  # before final.ckpt is written
            trainer.callbacks.append(guard)
        trainer.callbacks.append(FinalCheckpoint(final))  # final.ckpt: written by rank zero when fit ends
        if resume is not None and trainer.world_size > 1:
            log.warning("stage %s: resuming under DDP (%d processes): weights, optimiser and RNG states are restored, but "
                        "Lightning's distributed sampler orders the remaining frames differently from an uninterrupted "
                        "run, so its metrics will differ slightly (exact resume holds for one process)",
                        name, trainer.world_size)
        module.train_time_before = resumed["train_time_s"] if resumed else 0.0
        with self.clock.phase("training"):
            trainer.fit(module, datamodule=data, ckpt_path=str(resume) if resume else None)
        steps = fitted_steps(trainer, final)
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
        eval_loggers = () if spawned(trainer) else trainer.loggers
        # the test evaluation in the default memory layout, as `python -m reloc.evaluate` runs it: the same digits
        module.accelerate(channels_last=False)
        with rank_zero_writes(trainer, f"stage {name}") as zero:  # DDP: rank zero evaluates and writes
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
        return {k: round(v, 3) for k, v in sorted(phases.items(), key=lambda kv: phase_order(kv[0]))}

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


def train(cfg: DictConfig) -> float:
    """Run the configured stage(s); returns the objective of the final stage (what a sweeper minimises).

    The objective is ``objective.metrics`` (:class:`reloc.experiment.objective.Objective`) of the final stage's validation
    metrics: by default ``val/median_position_m + 0.02 * val/median_orientation_deg``. A metric the final stage
    does not log is an :class:`reloc.experiment.objective.ObjectiveError` before anything trains; so is a NaN/Inf objective.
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
