"""Hyper-parameter sweeps: the objective a job returns, one folder and one status file per job, failure tolerance.

A Hydra multirun of ``reloc.train`` (ad hoc, or one of the sweep definitions in ``sweeps/``)::

    python -m reloc.train -m model.fusion=final,regression1,regression2 experiment=smoke
    python -m reloc.train -m --config-name lambda_optuna +stage=separate
    python -m reloc.summarize outputs/sweeps/lambda_optuna/<time>      # rank the jobs (also written at the end)

- Every job trains in its own folder, ``${paths.output_root}/sweeps/<sweep.name>/<time>/<job number>/``
  (``hydra.sweep`` in ``conf/hydra/default.yaml``): :class:`SweepJob` makes it the job's ``paths.exp_dir``
  (unless ``paths.exp_dir`` is given as an override), so the stage folders sit next to Hydra's ``.hydra/``
  and the job's log. A single run (no ``-m``) keeps ``${paths.output_root}/${name}``.
- The value a job returns to the sweeper is :class:`~reloc.experiment.objective.Objective`: ``objective.metrics`` weights the final
  stage's validation metrics (default ``val/median_position_m`` + 0.02 ``val/median_orientation_deg``: metres
  plus 0.02 x degrees, 1 degree counting like 2 cm; lower is better). A metric the final stage does not log
  stops the run before training with :class:`~reloc.experiment.objective.ObjectiveError` listing those it logs; a non-finite objective
  is an error too (a NaN handed to the Optuna sweeper would crash it instead of failing the trial).
- Each job writes ``status.json`` atomically: ``{"status": "running", ...}`` when it starts, then
  ``{"status": "ok", "objective", "objective_metrics", "stage", "metrics_file", "val", ...}`` or
  ``{"status": "failed", "error", "traceback", ...}`` (with ``job``, ``overrides``, ``host``, ``pid``,
  ``started``, ``finished``, ``duration_s``).
- :class:`SweepCallback` (``hydra.callbacks.sweep_jobs`` of ``conf/train.yaml``): with Hydra's basic sweeper a
  failed job does not stop the sweep until more than ``sweep.max_failure_rate`` of its jobs have failed
  (then it stops with a message naming the failed jobs and their errors); with the Optuna sweeper a failed job
  is a failed trial, and the sweeper's own ``hydra.sweeper.max_failure_rate`` (checked per batch of
  ``hydra.sweeper.n_jobs`` trials; the ``sweeps/`` files set it to ``${sweep.max_failure_rate}``) decides.
  When the sweep ends (or is stopped) it writes ``summary.csv``, ``summary.md`` and ``objective.png`` into the
  sweep folder (``sweep.summarize``; :mod:`reloc.summarize`).

A configuration error (an unknown key, a bad value type) is not a failed job: Hydra refuses it when it
composes the job, before anything runs, with a message naming the key.

In code::

    obj = Objective.from_config(cfg)        # checks objective.metrics
    obj.check_stage("separate")             # ObjectiveError unless stage one logs every metric
    obj.value({"val/median_position_m": 0.4, "val/median_orientation_deg": 10.0})   # 0.4 + 0.02 * 10 = 0.6
"""

from __future__ import annotations

import datetime as _dt
import json
import logging
import os
import socket
import time
import traceback
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from hydra.core.hydra_config import HydraConfig
from hydra.core.utils import JobReturn, JobStatus
from hydra.experimental.callback import Callback
from hydra.types import RunMode
from omegaconf import DictConfig, OmegaConf

from reloc.common.atomic import write_json
from reloc.experiment.layout import ExperimentLayout
from reloc.experiment.objective import STATUS_FILE, read_status

log = logging.getLogger(__name__)

BASIC_SWEEPER = "hydra._internal.core_plugins.basic_sweeper.BasicSweeper"


class SweepAborted(SystemExit):
    """More than ``sweep.max_failure_rate`` of a sweep's jobs failed: the sweep stops, the process exits with status 1.

    A :class:`SystemExit` because Hydra turns an ``Exception`` raised by a callback into a warning and goes on;
    uncaught, Python prints the message and exits with status 1.
    """


# ---------------------------------------------------------------------------------- job status


def in_multirun() -> bool:
    """True inside a job of a Hydra multirun (``-m``)."""
    return HydraConfig.initialized() and HydraConfig.get().mode == RunMode.MULTIRUN


def override_keys(overrides: Sequence[str]) -> set[str]:
    """The keys of Hydra overrides (``+a.b=1`` -> ``a.b``)."""
    return {str(o).split("=", 1)[0].lstrip("+~") for o in overrides}


def _now() -> str:
    return _dt.datetime.now().astimezone().isoformat(timespec="seconds")


def _error_line(exc: BaseException) -> str:
    message = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {message}" if message else type(exc).__name__


def global_rank() -> int:
    """This process's global rank in a distributed job (0 when not distributed): torchrun/Lightning's ``RANK``,
    a SLURM task's ``SLURM_PROCID`` (one task per GPU under hydra/launcher=slurm), else ``LOCAL_RANK``."""
    for var in ("RANK", "SLURM_PROCID", "LOCAL_RANK"):
        if os.environ.get(var, "").strip().isdigit():
            return int(os.environ[var])
    return 0


class SweepJob:
    """The ``status.json`` of one multirun job; every method does nothing outside a multirun.

    ``reloc.train``'s ``main`` calls :meth:`start` (before training: the job's folder becomes its
    ``paths.exp_dir``, status ``running``), then :meth:`succeeded` or :meth:`failed`.
    """

    def __init__(self, folder: Path | None, overrides: Sequence[str] = (), num: int | None = None) -> None:
        self.folder = folder
        self.overrides = list(overrides)
        self.num = num
        self.started = _now()
        self.t0 = time.perf_counter()

    @property
    def active(self) -> bool:
        return self.folder is not None

    @classmethod
    def start(cls, cfg: DictConfig) -> SweepJob:
        """In a multirun: use the job's folder as ``paths.exp_dir`` (unless overridden) and write ``running``."""
        if not in_multirun():
            return cls(None)
        hc = HydraConfig.get()
        folder = Path(hc.runtime.output_dir)
        overrides = [str(o) for o in hc.overrides.task]
        job = cls(folder, overrides, num=hc.job.get("num"))
        if "paths.exp_dir" in override_keys(overrides):
            log.info("multirun job %s: paths.exp_dir=%s (overridden) instead of the job folder", job.num, cfg.paths.exp_dir)
        else:
            OmegaConf.update(cfg, "paths.exp_dir", str(folder), merge=False)
        job.write("running")
        return job

    def write(self, status: str, **extra: Any) -> None:
        # under DDP every rank runs the job; the first one writes its status
        if not self.active or global_rank() != 0:
            return
        record = {"status": status, "job": self.num, "overrides": self.overrides, "host": socket.gethostname(),
                  "pid": os.getpid(), "started": self.started}
        if status != "running":
            record.update(finished=_now(), duration_s=round(time.perf_counter() - self.t0, 3))
        record.update(extra)
        write_json(self.folder / STATUS_FILE, record)

    def succeeded(self, objective: float, objective_metrics: Mapping[str, float], stage: str, exp_dir: str | Path) -> None:
        """Status ``ok``: the objective, its weights, the final stage and its validation metrics."""
        if not self.active:
            return
        metrics_file = ExperimentLayout(Path(exp_dir).expanduser().resolve()).metrics_json(stage)
        try:
            val = json.loads(metrics_file.read_text(encoding="utf-8")).get("val", {})
        except (OSError, ValueError) as e:
            log.warning("status.json of job %s: could not read %s (%s)", self.num, metrics_file, e)
            val = {}
        try:
            shown = metrics_file.relative_to(self.folder.resolve())
        except ValueError:
            shown = metrics_file
        self.write("ok", objective=objective, objective_metrics=dict(objective_metrics), stage=stage,
                   metrics_file=str(shown), val=val)

    def failed(self, exc: BaseException) -> None:
        """Status ``failed``: the error (one line) and its traceback."""
        if not self.active:
            return
        tb = "".join(traceback.format_exception(type(exc), exc, exc.__traceback__))
        try:
            self.write("failed", error=_error_line(exc), traceback=tb)
        except OSError as e:  # the failure itself may be an unwritable folder
            log.error("could not write %s of job %s: %s", self.folder / STATUS_FILE, self.num, e)


# ------------------------------------------------------------------------------ the callback


def planned_jobs(config: DictConfig) -> int | None:
    """How many jobs a sweep launches: the basic sweeper's grid size, the Optuna sweeper's ``n_trials``.

    ``config`` is the multirun's config (``multirun.yaml``); ``None`` when it cannot be told.
    """
    target = str(OmegaConf.select(config, "hydra.sweeper._target_", default="") or "")
    if target == BASIC_SWEEPER:
        from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
        from hydra.core.override_parser.overrides_parser import OverridesParser

        params = OmegaConf.select(config, "hydra.sweeper.params") or {}
        args = [f"{k}={v}" for k, v in params.items()] + [str(o) for o in config.hydra.overrides.task]
        try:
            batches = BasicSweeper.split_arguments(OverridesParser.create().parse_overrides(args), None)
        except Exception:  # noqa: BLE001  (e.g. a glob() sweep, which needs the config loader)
            return None
        return sum(len(b) for b in batches)
    n = OmegaConf.select(config, "hydra.sweeper.n_trials", default=None)
    return int(n) if isinstance(n, int) else None


def _failure_rate(config: DictConfig) -> float:
    rate = OmegaConf.select(config, "sweep.max_failure_rate", default=0.0)
    if isinstance(rate, bool) or not isinstance(rate, (int, float)) or not 0.0 <= rate <= 1.0:
        raise ValueError(f"sweep.max_failure_rate must be a number in [0, 1] (the fraction of a sweep's jobs that "
                         f"may fail), got {rate!r}")
    return float(rate)


class SweepCallback(Callback):
    """Hydra callback of ``reloc.train`` multiruns: failure tolerance and the end-of-sweep summary.

    Args:
        summarize: write ``summary.csv`` / ``summary.md`` / ``objective.png`` into the sweep folder when the
            sweep ends or is stopped; ``None`` (default): the config's ``sweep.summarize`` (default true).
    """

    def __init__(self, summarize: bool | None = None) -> None:
        self.summarize = summarize
        self.planned: int | None = None
        self.sweep_dir: Path | None = None

    # -- helpers --------------------------------------------------------------------------
    @staticmethod
    def _basic(config: DictConfig) -> bool:
        return str(OmegaConf.select(config, "hydra.sweeper._target_", default="")) == BASIC_SWEEPER

    def _planned(self, config: DictConfig, sweep_dir: Path) -> int | None:
        if self.planned is None:  # a job on another host (a cluster launcher): the sweep's own config
            try:
                self.planned = planned_jobs(OmegaConf.load(sweep_dir / "multirun.yaml"))
            except Exception:  # noqa: BLE001  (no readable multirun.yaml: the jobs seen so far count)
                self.planned = None
        return self.planned

    def _write_summary(self, config: DictConfig, sweep_dir: Path) -> None:
        enabled = self.summarize if self.summarize is not None else OmegaConf.select(config, "sweep.summarize", default=True)
        if not enabled or not (any(sweep_dir.glob(f"*/{STATUS_FILE}")) and any(sweep_dir.glob("*/.hydra"))):
            return  # not a reloc.train sweep (e.g. python -m reloc.evaluate -m), or no job started
        from reloc.report.sweep_summary import SummaryError, summarize

        try:
            summary = summarize(sweep_dir)
        except SummaryError as e:
            log.warning("no sweep summary: %s", e)
            return
        except Exception as e:  # noqa: BLE001  (the summary must never turn a finished sweep into a failed one)
            log.warning("could not write the sweep summary into %s: %s", sweep_dir, e)
            return
        log.info("sweep summary: %s (python -m reloc.summarize %s)", sweep_dir / "summary.md", sweep_dir)
        if summary.best is not None:
            log.info("best job %s (objective %.6g): %s", summary.best.name, summary.best.objective, summary.best_command())

    # -- Hydra's hooks ------------------------------------------------------------------------
    def on_multirun_start(self, config: DictConfig, **kwargs: Any) -> None:
        try:
            rate = _failure_rate(config)
        except ValueError as e:  # before any job runs (an Exception here would only be a warning)
            raise SweepAborted(f"error: {e}") from None
        self.sweep_dir = Path(str(config.hydra.sweep.dir)).expanduser()
        self.planned = planned_jobs(config)
        # the basic sweeper saves the sweep's config as multirun.yaml; others (Optuna) do not: reloc.summarize reads it
        if not (self.sweep_dir / "multirun.yaml").exists():
            from reloc.common.atomic import write_text

            write_text(self.sweep_dir / "multirun.yaml", OmegaConf.to_yaml(config))
        how = ("jobs may fail" if self._basic(config)
               else "trials of a batch may fail (the Optuna sweeper's hydra.sweeper.max_failure_rate)")
        log.info("sweep %s: %s jobs; up to a fraction %.2f of the %s", self.sweep_dir,
                 self.planned if self.planned is not None else "an unknown number of", rate, how)

    def on_job_end(self, config: DictConfig, job_return: JobReturn, **kwargs: Any) -> None:
        if config.hydra.mode != RunMode.MULTIRUN:
            return
        job_dir = Path(str(config.hydra.runtime.output_dir))
        sweep_dir = self.sweep_dir or Path(str(config.hydra.sweep.dir)).expanduser()
        if job_return.status != JobStatus.FAILED:
            return
        exc = job_return._return_value  # the job's exception (reading .return_value would raise it)
        status = read_status(job_dir)
        if not status or status.get("status") != "failed":  # a task that does not record its own failure
            SweepJob(job_dir, [str(o) for o in config.hydra.overrides.task], config.hydra.job.get("num")).failed(exc)
        if not self._basic(config):  # Optuna & co: the failed job is a failed trial, the sweeper decides
            log.warning("job %s failed: %s (recorded in %s)", job_dir.name, _error_line(exc), job_dir / STATUS_FILE)
            return
        rate = _failure_rate(config)
        failed = sorted((d for d in sweep_dir.iterdir() if d.is_dir() and (read_status(d) or {}).get("status") == "failed"),
                        key=lambda d: (len(d.name), d.name))
        planned = self._planned(config, sweep_dir)
        seen = sum(1 for d in sweep_dir.iterdir() if (d / ".hydra").is_dir())
        limit = rate * (planned if planned is not None else seen)
        if len(failed) > limit:
            errors = "\n".join(f"  job {d.name}: {(read_status(d) or {}).get('error', '?')}" for d in failed)
            self._write_summary(config, sweep_dir)
            message = (f"sweep stopped: {len(failed)} of {planned if planned is not None else seen} jobs failed, more "
                       f"than sweep.max_failure_rate={rate:g} allows (each job's status.json in {sweep_dir} has its "
                       f"traceback):\n{errors}")
            log.error("%s", message)
            raise SweepAborted(message)
        log.warning("job %s failed: %s (recorded in %s); the sweep goes on (%d failed so far, sweep.max_failure_rate=%g)",
                    job_dir.name, _error_line(exc), job_dir / STATUS_FILE, len(failed), rate)
        # the basic sweeper raises the first failed job's error once its batch ends: a tolerated failure is
        # handed back as a finished job without a value (its status.json says failed)
        job_return.status = JobStatus.COMPLETED
        job_return.return_value = float("nan")

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        sweep_dir = self.sweep_dir or Path(str(config.hydra.sweep.dir)).expanduser()
        if not sweep_dir.is_dir():
            return
        states = [(read_status(d) or {}).get("status", "no status") for d in sweep_dir.iterdir() if (d / ".hydra").is_dir()]
        counts = ", ".join(f"{states.count(s)} {s}" for s in sorted(set(states)))
        log.info("sweep %s finished: %d jobs (%s)", sweep_dir, len(states), counts or "none")
        self._write_summary(config, sweep_dir)
