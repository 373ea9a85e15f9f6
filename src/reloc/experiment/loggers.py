"""Loggers of a stage: CSV always, plus the dashboards chosen with ``logger=`` (TensorBoard, W&B).

``logger=tensorboard`` (no account needed), ``logger=wandb``, ``logger=many`` (both)::

    python -m reloc.train logger=tensorboard     # then: tensorboard --logdir outputs/<name>/tensorboard
    python -m reloc.train logger=wandb           # offline without credentials, then:
    wandb sync outputs/<name>/wandb/offline-run-*
    python -m reloc.train logger=wandb logger.wandb.log_model=true   # + final.ckpt and best.ckpt as an artifact

In code (what :mod:`reloc.train` does for every stage)::

    loggers = build_loggers(cfg, "separate", exp_dir / "separate")  # CSVLogger + the dashboards
    trainer = L.Trainer(logger=loggers, ...); trainer.fit(...)        # train/, val/ metrics
    log_images(loggers, {"eval-test/trajectory": png}, step)          # figures on every dashboard
    finish_loggers(loggers, result)                                   # ends the stage's runs

Every stage is its own run on each dashboard, so consecutive stages, and consecutive jobs of a Hydra
multirun in one process, never merge:

- **W&B** (:class:`StageWandbLogger`): one run per stage, named ``<name>/<stage>`` (``<name>/<stage>#<job>``
  in a multirun), ``job_type`` the stage, ``group`` the experiment ``name`` (``logger.wandb.group``); in a
  multirun also the tag ``sweep:<sweep>`` (e.g. ``sweep:lambda_grid/2025-01-31_12-00-00``, the sweep folder
  under ``<output_root>/sweeps``) and ``hydra.sweep`` / ``hydra.sweep_dir`` / ``hydra.job_num`` in the run
  config, so the W&B table can filter or group a sweep's jobs. The run's config is the full resolved
  training config (plus ``hydra.overrides``, and the stage module's own hyperparameters under ``hparams``).
  With ``logger.wandb.log_model: true`` the stage's ``final.ckpt`` and ``best.ckpt`` become one artifact
  ``model-<name>-<stage>`` (type ``model``, aliases ``latest`` and the stage; offline runs keep it for
  ``wandb sync``). ``logger.wandb.add_file_policy``: ``mutable`` (default) copies the checkpoints into wandb's
  staging folder (``$WANDB_DATA_DIR``, ``~/.local/share/wandb``) until they are uploaded; ``immutable``
  uploads them from the stage folder (then do not retrain the stage before ``wandb sync``). The run is
  finished (``run.finish()``) when the stage ends; a run left active by a stage that failed is finished
  (marked failed) before the next one starts. Without ``WANDB_MODE`` and without credentials
  (``WANDB_API_KEY``, ``wandb login``), runs are written offline under ``<exp_dir>/wandb/``
  (``logger.wandb.offline: true|false`` decides explicitly). A resumed stage starts a new run of the same name.
- **TensorBoard** (:class:`StageTensorBoardLogger`): one run folder per stage, ``<exp_dir>/tensorboard/<stage>``
  (a stage trained again from scratch gets ``<stage>-1``, ``<stage>-2``..., a resumed one continues its
  folder; the jobs of a multirun have their own ``exp_dir``, so ``tensorboard --logdir <sweep folder>``
  shows ``<job>/tensorboard/<stage>``). It gets the same metrics, the resolved config as text (``config``,
  ``hydra``) and, when the stage ends, an HParams entry (the flattened config against the stage's ``val/``
  and ``test/`` metrics) for comparing runs.

Both get the end-of-stage evaluation figures as images (``eval-test/cumulative``, ...; see
:func:`reloc.scoring.scorer.evaluate_stage`).
"""

from __future__ import annotations

import contextlib
import functools
import logging
import os
import re
import warnings
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from hydra.utils import get_class, instantiate
from lightning.pytorch.loggers import CSVLogger, Logger, TensorBoardLogger, WandbLogger
from lightning.pytorch.utilities import rank_zero_only
from omegaconf import DictConfig, ListConfig, OmegaConf

from reloc.common.atomic import write_text
from reloc.common.config import flatten, to_plain
from reloc.experiment.layout import BEST, FINAL, LAST, METRICS_CSV

log = logging.getLogger(__name__)

__all__ = [
    "StageTensorBoardLogger",
    "StageWandbLogger",
    "build_loggers",
    "finish_loggers",
    "hydra_job",
    "image_loggers",
    "log_images",
    "tensorboard_version",
    "wandb_has_credentials",
]


def wandb_has_credentials() -> bool:
    """True when a W&B key is configured (environment or ``~/.netrc`` from ``wandb login``)."""
    if os.environ.get("WANDB_API_KEY") or os.environ.get("WANDB_MODE") == "online":
        return True
    netrc = Path(os.environ.get("NETRC", Path.home() / ".netrc"))
    try:
        return "api.wandb.ai" in netrc.read_text()
    except OSError:
        return False


# -- helpers ---------------------------------------------------------------------------------------
def plain(value: Any) -> Any:
    """``value`` as JSON-friendly Python: configs as containers, ``functools.partial`` (an optimiser
    config) as ``{"_target_": ..., **keywords}``, other callables by name, anything else unknown as text."""
    if isinstance(value, (DictConfig, ListConfig)):
        return to_plain(value)
    if isinstance(value, Mapping):
        return {str(k): plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, functools.partial):
        return {"_target_": _qualname(value.func), **{k: plain(v) for k, v in value.keywords.items()}}
    if callable(value):
        return _qualname(value)
    return str(value)


def _qualname(obj: Any) -> str:
    return f"{getattr(obj, '__module__', '')}.{getattr(obj, '__qualname__', repr(obj))}".lstrip(".")


def hydra_job(output_root: str | Path | None = None) -> dict[str, Any] | None:
    """The Hydra job this process runs, when started by a Hydra app: ``{"overrides": [...]}`` plus, in a
    multirun, ``sweep_dir`` (the sweep's folder), ``sweep`` (its name: the folder relative to
    ``<output_root>/sweeps`` when it is inside, e.g. ``lambda_grid/2025-01-31_12-00-00``, else the
    folder's name) and ``job_num``. ``None`` otherwise."""
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    if not HydraConfig.initialized():
        return None
    hc = HydraConfig.get()
    info: dict[str, Any] = {"overrides": [str(o) for o in hc.overrides.task]}
    if hc.mode == RunMode.MULTIRUN:
        # the job's folder is <sweep dir>/<subdir>; read back from it (the sweep dir of the job's own config
        # can differ when it interpolates a swept key)
        job_dir = Path(str(hc.runtime.output_dir))
        sweep_dir = job_dir.parents[len(Path(str(hc.sweep.subdir)).parts) - 1]
        sweep = sweep_dir.name
        if output_root is not None:
            with contextlib.suppress(ValueError):
                sweep = sweep_dir.resolve().relative_to((Path(output_root).expanduser() / "sweeps").resolve()).as_posix()
        info.update(sweep_dir=str(sweep_dir), sweep=sweep, job_num=int(hc.job.num))
    return info


def _has_events(folder: Path) -> bool:
    return folder.is_dir() and any(folder.glob("events.out.tfevents.*"))


def tensorboard_version(root: str | Path, base: str, resume: bool = False) -> str:
    """The run folder (relative to ``root``) of a stage: ``base``, or ``base-1``, ``base-2``... when
    ``base`` already holds an earlier training of the stage. ``resume`` continues the newest one."""
    root = Path(root)
    n = 1  # the first free number
    while _has_events(root / f"{base}-{n}"):
        n += 1
    if n == 1 and not _has_events(root / base):
        return base
    newest = f"{base}-{n - 1}" if n > 1 else base
    return newest if resume else f"{base}-{n}"


def _artifact_name(name: str, stage: str) -> str:
    """A W&B artifact name (letters, digits, ``-``, ``_``, ``.``) for a stage's checkpoints."""
    return re.sub(r"[^A-Za-z0-9_.-]+", "-", f"model-{name}-{stage}").strip("-")


def _metric_values(result: Mapping | None) -> dict[str, float]:
    """The stage's ``val/...`` metrics and ``test/<head>/<condition>/median_*`` of a run_stage result."""
    if not result:
        return {}
    out = {k: float(v) for k, v in (result.get("val") or {}).items()}
    for head, per_cond in (result.get("test") or {}).items():
        for cond, s in per_cond.items():
            for m in ("median_position_m", "median_orientation_deg"):
                if m in s:
                    out[f"test/{head}/{cond}/{m}"] = float(s[m])
    return out


# -- loggers ---------------------------------------------------------------------------------------
class StageWandbLogger(WandbLogger):
    """Lightning's :class:`~lightning.pytorch.loggers.WandbLogger` for one stage of :mod:`reloc.train`.

    ``run_config``: the run's W&B config (the full resolved training config); the module hyperparameters
    Lightning logs at the start of ``fit`` go under its ``hparams`` key (so they never overwrite a config
    group). ``log_model``: at :meth:`finish`, upload ``checkpoints`` (those that exist) as one artifact
    ``artifact_name`` of type ``model``. ``offline`` and the other arguments are Lightning's / ``wandb.init``'s
    (``group``, ``job_type``, ``tags``, ``mode``, ...). Lightning's own per-checkpoint upload is not used.
    """

    def __init__(self, *args: Any, log_model: bool = False, run_config: Mapping | None = None,
                 checkpoints: Sequence[str | Path] = (), artifact_name: str | None = None,
                 stage: str | None = None, **kwargs: Any):
        if not isinstance(log_model, bool):
            raise ValueError(f"logger.wandb.log_model={log_model!r}: expected true (upload each stage's {FINAL} "
                             f"and {BEST} as a W&B artifact) or false")
        if run_config is not None:
            kwargs["config"] = dict(run_config)
        super().__init__(*args, log_model=False, **kwargs)
        if self._wandb_init.get("anonymous") is None:  # Lightning always passes it; wandb 0.31 warns it is unused
            self._wandb_init.pop("anonymous", None)
        self.upload_checkpoints = log_model
        self.checkpoints = [Path(p) for p in checkpoints]
        self.artifact_name = artifact_name or _artifact_name(str(kwargs.get("group") or "run"), stage or "stage")
        self.stage = stage
        self.finished = False

    @rank_zero_only
    def log_hyperparams(self, params: Any) -> None:
        """The stage module's hyperparameters, under ``hparams`` in the run config."""
        params = {} if params is None else params if isinstance(params, Mapping) else vars(params)
        self.experiment.config.update({"hparams": plain(dict(params))}, allow_val_change=True)

    @rank_zero_only
    def finish(self, result: Mapping | None = None, status: str = "success") -> None:
        """End the stage's run: its timing in the summary, the checkpoint artifact (``log_model``), ``finish()``."""
        run = self._experiment
        if run is None or self.finished:
            return
        self.finished = True
        ok = status == "success"
        if result:
            keys = ("train_time_s", "steps", "skipped_nonfinite_batches")
            run.summary.update({k: result[k] for k in keys if k in result})
        if ok and self.upload_checkpoints:
            self._log_checkpoints(run, result)
        run.finish(exit_code=0 if ok else 1)
        log.info("wandb: run %s (%s) finished%s", run.id, run.name, "" if ok else f" ({status})")

    def _log_checkpoints(self, run, result: Mapping | None) -> None:
        import wandb

        files = [p for p in self.checkpoints if p.is_file()]
        if not files:
            log.warning("wandb: log_model is set but none of %s exists; no artifact",
                        ", ".join(map(str, self.checkpoints)))
            return
        metrics = _metric_values(result)
        metadata = {"stage": self.stage, "files": [p.name for p in files], "steps": (result or {}).get("steps"),
                    **{k: v for k, v in metrics.items() if k.startswith("val/") or "/all/" in k}}
        artifact = wandb.Artifact(self.artifact_name, type="model", metadata=metadata)
        for p in files:
            artifact.add_file(str(p), name=p.name, policy=self.add_file_policy)
        run.log_artifact(artifact, aliases=["latest", *([self.stage] if self.stage else [])])
        log.info("wandb: logged %s as artifact %s", ", ".join(p.name for p in files), self.artifact_name)


class StageTensorBoardLogger(TensorBoardLogger):
    """Lightning's :class:`~lightning.pytorch.loggers.TensorBoardLogger` for one stage of :mod:`reloc.train`.

    ``run_config`` (the full resolved training config) is written as text (``config``; and ``hydra``, the
    Hydra job's overrides and sweep, :func:`hydra_job`) when training starts, and as the run's HParams
    entry by :meth:`finish` together with the stage's metrics. The module hyperparameters Lightning logs at
    the start of ``fit`` only go to ``hparams.yaml`` (no ``hp_metric`` placeholder).
    """

    def __init__(self, *args: Any, run_config: Mapping | None = None, hydra: Mapping | None = None, **kwargs: Any):
        kwargs.setdefault("default_hp_metric", False)
        super().__init__(*args, **kwargs)
        self.run_config = dict(run_config) if run_config is not None else None
        self.hydra = dict(hydra) if hydra else None
        self._config_logged = False
        self.finished = False

    @rank_zero_only
    def log_hyperparams(self, params: Any, metrics: Any = None, step: int | None = None) -> None:
        params = {} if params is None else params if isinstance(params, Mapping) else vars(params)
        self.hparams.update(plain(dict(params)))
        self._log_config_text()

    def _log_config_text(self) -> None:
        if self._config_logged or self.run_config is None:
            return
        self._config_logged = True
        # indented: TensorBoard's markdown shows it verbatim
        for tag, tree in (("config", self.run_config), ("hydra", self.hydra)):
            if tree:
                text = OmegaConf.to_yaml(OmegaConf.create(tree))
                self.experiment.add_text(tag, "\n".join("    " + line for line in text.splitlines()), global_step=0)

    @rank_zero_only
    def finish(self, result: Mapping | None = None, status: str = "success") -> None:
        """The HParams entry (flattened config against the stage's ``val/``/``test/`` metrics); close the files."""
        if self.finished:
            return
        self.finished = True
        metrics = _metric_values(result)
        if self.run_config is not None and metrics and status == "success":
            from torch.utils.tensorboard.summary import hparams

            self._log_config_text()
            flat = {k: v if isinstance(v, (bool, int, float, str)) else str(v)
                    for k, v in flatten(self.run_config).items()}
            writer = self.experiment._get_file_writer()  # as Lightning does: reopens the writer finalize() closed
            # the values shown are the metrics' last scalars in this run; the dict only names them
            for summary in hparams(flat, metrics):  # the experiment, session start and session end summaries
                writer.add_summary(summary)
        self.finalize(status)


# -- building --------------------------------------------------------------------------------------
def _finish_stale_wandb_run() -> None:
    """Finish (as failed) a W&B run still active from an earlier stage or job of this process, so the
    next stage does not log into it (Lightning's WandbLogger reuses an active run)."""
    import wandb

    if wandb.run is not None:
        log.warning("wandb: run %s (%s) is still active (its stage did not finish); finishing it as failed",
                    wandb.run.id, wandb.run.name)
        wandb.run.finish(exit_code=1)


def _wandb_mode(offline: bool | None, save_dir: str) -> str | None:
    """``wandb.init``'s ``mode``: ``logger.wandb.offline`` when set; else ``WANDB_MODE`` when set (None: wandb
    reads it), online with credentials, offline without."""
    env = os.environ.get("WANDB_MODE")
    if offline is not None:
        mode = "offline" if offline else "online"
    else:
        mode = None if env or wandb_has_credentials() else "offline"
    if mode == "offline" or (mode is None and env in ("offline", "dryrun")):
        log.info("wandb: logging offline (upload later with `wandb sync %s`)",
                 Path(save_dir) / "wandb" / "offline-run-*")
    return mode


class HistoryCSVLogger(CSVLogger):
    """Lightning's CSVLogger, continuing an existing ``metrics.csv`` (a resumed stage's history, trimmed to its
    checkpoint by ``reloc.train``): the file's header is taken as the columns already written, so new rows are
    appended under it (and a new column rewrites the file with every old row kept)."""

    @property
    def experiment(self):
        if getattr(self, "_history_read", False) or rank_zero_only.rank != 0:  # other DDP ranks write nothing
            return super().experiment
        self._history_read = True
        path = Path(self.log_dir) / METRICS_CSV
        old = path.read_text(encoding="utf-8") if path.is_file() else None
        with warnings.catch_warnings():  # "previous log files will be deleted": not this history, it is put back
            warnings.filterwarnings("ignore", message="Experiment logs directory")
            exp = super().experiment  # Lightning's writer removes an existing metrics.csv when it starts
        if old:
            import csv
            import io

            write_text(path, old)
            exp.metrics_keys = sorted(next(csv.reader(io.StringIO(old)), []))
        return exp


def build_loggers(cfg: DictConfig, stage: str, stage_dir: Path) -> list[Logger]:
    """The loggers of one stage: a CSVLogger writing ``stage_dir/metrics.csv``, and one logger per entry of
    ``cfg.logger`` with a ``_target_`` (``tensorboard``, ``wandb``), set up as described in the module docs."""
    stage_dir = Path(stage_dir)
    # flushed at every logging step: a killed run keeps its history up to its last checkpoint (a resume continues it)
    loggers: list[Logger] = [HistoryCSVLogger(save_dir=str(stage_dir), name="", version="", flush_logs_every_n_steps=1)]
    entries = [(k, v) for k, v in (cfg.get("logger") or {}).items() if v is not None and "_target_" in v]
    if not entries:
        return loggers
    job = hydra_job(cfg.paths.output_root)
    sweep = job.get("sweep") if job else None
    run_config = to_plain(cfg)
    wandb_config = {**run_config, **({"hydra": job} if job else {})}
    # the stage continues an interrupted run (reloc.train resumes from last.ckpt when final.ckpt is missing)
    resume = (stage_dir / LAST).is_file() and not (stage_dir / FINAL).is_file()
    for key, lcfg in entries:
        lcfg = to_plain(lcfg)
        target = lcfg["_target_"]
        extra: dict[str, Any] = {}
        try:
            cls = get_class(target)
        except Exception as e:
            raise ValueError(f"logger.{key}._target_={target}: cannot import it ({e})") from e
        if issubclass(cls, TensorBoardLogger):
            if not lcfg.get("version"):
                lcfg["version"] = tensorboard_version(Path(lcfg["save_dir"]) / (lcfg.get("name") or ""), stage, resume)
            if issubclass(cls, StageTensorBoardLogger):
                extra.update(run_config=run_config, hydra=job)
        elif issubclass(cls, WandbLogger):
            _finish_stale_wandb_run()
            save_dir = str(lcfg.get("save_dir") or ".")
            Path(save_dir).mkdir(parents=True, exist_ok=True)
            lcfg["name"] = lcfg.get("name") or f"{cfg.name}/{stage}" + (f"#{job['job_num']}" if sweep else "")
            lcfg.setdefault("job_type", stage)
            if sweep:
                lcfg["tags"] = [*(lcfg.get("tags") or []), f"sweep:{sweep}"[:64]]
            if issubclass(cls, StageWandbLogger):
                mode = _wandb_mode(lcfg.pop("offline", None), save_dir)
                if mode is not None:
                    lcfg["mode"] = mode
                extra.update(run_config=wandb_config, stage=stage, artifact_name=_artifact_name(str(cfg.name), stage),
                             checkpoints=[stage_dir / FINAL, stage_dir / BEST])
            else:  # Lightning's own class: its offline flag (and its log_model rules)
                if lcfg.get("offline") is None:
                    lcfg["offline"] = _wandb_mode(None, save_dir) == "offline"
                extra["config"] = wandb_config
        # the logger's own settings through Hydra; the config trees passed as they are (not instantiated)
        loggers.append(instantiate(lcfg, _partial_=True)(**extra))
        log.debug("logger %s: %s", key, target)
    return loggers


# -- using -----------------------------------------------------------------------------------------
def image_loggers(loggers: Iterable[Logger]) -> list[Logger]:
    """The loggers that show images (TensorBoard, W&B)."""
    return [lg for lg in loggers or () if isinstance(lg, (TensorBoardLogger, WandbLogger))]


def log_images(loggers: Iterable[Logger], images: Mapping[str, str | Path], step: int = 0) -> None:
    """Log PNG/JPEG files ``{tag: path}`` as images: TensorBoard ``add_image`` (RGB), W&B ``wandb.Image``
    (one ``log`` call, at ``trainer/global_step`` ``step``). Other loggers are skipped."""
    if not images:
        return
    paths = {tag: Path(p) for tag, p in images.items()}
    missing = [str(p) for p in paths.values() if not p.is_file()]
    if missing:
        raise FileNotFoundError(f"log_images: no such image file: {', '.join(missing)}")
    for lg in image_loggers(loggers):
        if isinstance(lg, TensorBoardLogger):
            from torchvision.io import ImageReadMode, read_image

            for tag, p in paths.items():
                lg.experiment.add_image(tag, read_image(str(p), mode=ImageReadMode.RGB), global_step=step)
            lg.experiment.flush()
        else:
            import wandb

            lg.log_metrics({tag: wandb.Image(str(p), caption=p.name) for tag, p in paths.items()}, step=step)


def finish_loggers(loggers: Iterable[Logger], result: Mapping | None = None, status: str = "success") -> None:
    """End a stage on every logger: ``finish`` our stage loggers (W&B run finished, TensorBoard HParams and
    files closed); a plain Lightning WandbLogger's run is finished with ``wandb.finish``; others finalized."""
    for lg in loggers or ():
        if isinstance(lg, (StageWandbLogger, StageTensorBoardLogger)):
            lg.finish(result, status)
        else:
            lg.finalize(status)
            if isinstance(lg, WandbLogger):
                import wandb

                if wandb.run is not None:
                    wandb.run.finish(exit_code=0 if status == "success" else 1)
