"""What ``python -m reloc.train`` shows while it trains: per stage, its place in the job, the step out of the stage's
``max_steps`` and the job's time left.

- :class:`JobPlan`: the stages a job trains, in order (:meth:`reloc.experiment.runner.Runner.job_plan`), each with
  its place (``1/3``, ``2/3``, ``3/3``, ``baseline``) and steps; it estimates the job's time left from the seconds
  the job has taken per step so far and the steps left in this stage and the stages after it, a step weighted by
  :data:`STEP_COST` (a stage-two step trains one layer on precomputed features; a PoseNet step runs one stream).
- :class:`StageProgressBar`: in a terminal, Lightning's tqdm bar with one bar per stage instead of one per epoch:
  ``stage 1/3 separate:  45%|████▌     | 90/200 [00:41<00:50, ..., job_left=3 min]``.
- :class:`StageProgressLog`: anywhere else (CI, ``nohup``, a pipe), a log line every ``every`` steps and after
  each validation, e.g. ``stage 1/3 separate: step 100/200, 45 s elapsed, about 3 min left in the job``. It is a
  Lightning ``ProgressBar`` too, so Lightning draws no bar of its own.
- :func:`stage_progress`: the ``callbacks.progress_bar`` target of ``conf/callbacks/default.yaml``: the bar when
  standard output is a terminal, else the lines. :meth:`~reloc.experiment.runner.Runner.build_trainer` hands each
  stage's callback the job's plan and the stage (``attach``); without one it shows the stage alone (``1/1``).
"""

from __future__ import annotations

import logging
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import lightning as L
from lightning.pytorch.callbacks import ProgressBar, TQDMProgressBar

log = logging.getLogger("reloc.train")

__all__ = ["STEP_COST", "PlannedStage", "JobPlan", "StageProgressBar", "StageProgressLog", "stage_progress",
           "format_seconds"]

#: seconds of one optimiser step of each stage relative to a dual-stream step on images (rough, from the main job's
#: phases on the CPU default, docs/benchmarks.md): stage two trains one layer on precomputed features (its feature
#: pass is counted in its steps), a PoseNet runs one stream
STEP_COST = {"separate": 1.0, "finetune_fc": 0.1, "finetune_all": 1.0, "single": 0.5}


def format_seconds(s: float) -> str:
    """``45 s``, ``3 min``, ``1 h 05 min``: a duration as a person reads it (rounded; minutes from 90 s on)."""
    if not math.isfinite(s) or s < 0:
        raise ValueError(f"a duration must be a finite number of seconds >= 0, got {s!r}")
    if s < 90:
        return f"{s:.0f} s"
    m = round(s / 60)
    return f"{m} min" if m < 60 else f"{m // 60} h {m % 60:02d} min"


@dataclass(frozen=True)
class PlannedStage:
    """One stage of a :class:`JobPlan`: ``key`` the stage name (``baseline`` for the same-budget baseline),
    ``title`` what a line calls it (the stage name, the baseline's model), ``place`` (``1/3``, ``baseline``),
    ``steps`` its ``max_steps`` and ``cost`` the relative seconds of one of its steps."""

    key: str
    title: str
    place: str
    steps: int
    cost: float = 1.0

    @property
    def label(self) -> str:
        """``stage 1/3 separate``, ``baseline posenet_rgb``."""
        return f"stage {self.place} {self.title}" if self.place != "baseline" else f"baseline {self.title}"


class JobPlan:
    """The stages a job trains, in order, and how far the job is (see the module docstring).

    ``stages``: :class:`PlannedStage` rows, or ``(key, title, steps)`` triples, the non-baseline ones placed
    ``1/n`` ... ``n/n``, a ``baseline`` key placed ``baseline``, each costed by :data:`STEP_COST` (the baseline:
    ``single``'s). ``clock``: the time source (seconds).
    """

    def __init__(self, stages: Sequence[PlannedStage | tuple[str, str, int]],
                 clock: Callable[[], float] = time.monotonic):
        rows = [s for s in stages if isinstance(s, PlannedStage)]
        if len(rows) != len(stages):
            triples = [tuple(s) for s in stages]
            n = sum(1 for key, _, _ in triples if key != "baseline")
            rows, i = [], 0
            for key, title, steps in triples:
                if key != "baseline":
                    i += 1
                rows.append(PlannedStage(key, str(title), "baseline" if key == "baseline" else f"{i}/{n}", int(steps),
                                         STEP_COST.get("single" if key == "baseline" else key, 1.0)))
        keys = [s.key for s in rows]
        if not rows or len(set(keys)) != len(keys):
            raise ValueError(f"a job plan needs stages with distinct keys, got {keys}")
        for s in rows:
            if s.steps < 1 or s.cost < 0:
                raise ValueError(f"stage {s.key}: expected steps >= 1 and cost >= 0, got {s.steps} and {s.cost}")
        self.stages = rows
        self.clock = clock
        self.started_at: float | None = None  # when the job's first stage started training
        self._first: dict[str, int] = {}  # the step each stage started from in this process (a resumed one > 0)
        self._done: dict[str, int] = {}  # steps each stage trained in this process

    @classmethod
    def alone(cls, key: str, steps: int, clock: Callable[[], float] = time.monotonic) -> JobPlan:
        """A plan of one stage (``1/1``): a stage trained outside a planned job."""
        return cls([(key, key, steps)], clock=clock)

    def __contains__(self, key: str) -> bool:
        return any(s.key == key for s in self.stages)

    def stage(self, key: str) -> PlannedStage:
        for s in self.stages:
            if s.key == key:
                return s
        raise KeyError(f"stage {key!r} is not in the job plan ({', '.join(s.key for s in self.stages)})")

    def start(self, key: str, step: int) -> None:
        """Stage ``key`` starts training at ``step`` (0, or a resumed run's step)."""
        self.stage(key)
        if self.started_at is None:
            self.started_at = self.clock()
        self._first[key] = int(step)
        self._done[key] = 0

    def advance(self, key: str, step: int) -> None:
        """Stage ``key`` is at ``step``."""
        self._done[key] = max(0, int(step) - self._first.get(key, 0))

    def elapsed(self) -> float:
        """Seconds since the job's first stage started training."""
        return 0.0 if self.started_at is None else self.clock() - self.started_at

    def seconds_left(self, key: str, step: int) -> float | None:
        """The job's seconds left with stage ``key`` at ``step``: the job's seconds per (weighted) step so far times
        the weighted steps left in this stage and the stages after it; ``None`` before a step was timed."""
        self.advance(key, step)
        done = sum(self.stage(k).cost * n for k, n in self._done.items())
        if self.started_at is None or done <= 0:
            return None
        i = next(i for i, s in enumerate(self.stages) if s.key == key)
        here = self.stages[i]
        left = here.cost * max(0, here.steps - int(step)) + sum(s.cost * s.steps for s in self.stages[i + 1:])
        return self.elapsed() / done * left


class _Placed:
    """The stage a progress callback shows: its :class:`JobPlan` and key (:meth:`attach`), else the stage alone."""

    plan: JobPlan | None = None
    key: str | None = None

    def attach(self, plan: JobPlan, key: str) -> _Placed:
        """Show stage ``key`` of ``plan`` (the runner calls this for every stage's trainer)."""
        plan.stage(key)
        self.plan, self.key = plan, key
        return self

    def _placed(self, trainer: L.Trainer) -> tuple[JobPlan, PlannedStage]:
        if self.plan is None:
            self.plan, self.key = JobPlan.alone("training", max(1, int(trainer.max_steps or 1))), "training"
        return self.plan, self.plan.stage(self.key)

    def _total(self, trainer: L.Trainer, stage: PlannedStage) -> int:
        """The stage's steps: the trainer's ``max_steps`` when it has one, else the plan's."""
        return int(trainer.max_steps) if trainer.max_steps and trainer.max_steps > 0 else stage.steps

    def _left_text(self, plan: JobPlan, stage: PlannedStage, step: int) -> str:
        left = plan.seconds_left(stage.key, step)
        return "time left not known yet" if left is None else f"about {format_seconds(left)}"


class StageProgressBar(_Placed, TQDMProgressBar):
    """Lightning's tqdm bar, one bar per stage: described ``stage 1/3 separate``, counting optimiser steps up to
    the stage's ``max_steps`` (a resumed run starts at its step) across epochs, with the job's time left
    (``job_left``) beside the logged metrics. Validation keeps Lightning's own bar under it."""

    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        super().on_train_start(trainer, pl_module)
        plan, stage = self._placed(trainer)
        plan.start(stage.key, trainer.global_step)
        bar = self.train_progress_bar
        bar.reset(total=self._total(trainer, stage))
        bar.initial = bar.n = int(trainer.global_step)
        bar.set_description(stage.label)

    def on_train_epoch_start(self, trainer: L.Trainer, *_: Any) -> None:
        """One bar for the whole stage: an epoch does not start a new one."""

    def on_train_batch_end(self, trainer: L.Trainer, pl_module: L.LightningModule, outputs: Any, batch: Any,
                           batch_idx: int) -> None:
        plan, stage = self._placed(trainer)
        step, bar = int(trainer.global_step), self.train_progress_bar
        plan.advance(stage.key, step)
        if bar is not None and self._should_update(step, bar.total) and not bar.disable:
            bar.n = step
            self._postfix(trainer, pl_module)

    def _postfix(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        """The logged metrics and the job's time left beside the bar (redrawn)."""
        plan, stage = self._placed(trainer)
        left = self._left_text(plan, stage, int(trainer.global_step)).removeprefix("about ")
        self.train_progress_bar.set_postfix({**self.get_metrics(trainer, pl_module), "job_left": left})

    def on_train_epoch_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if not self.train_progress_bar.disable:
            self._postfix(trainer, pl_module)

    def on_validation_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        super().on_validation_end(trainer, pl_module)
        if trainer.state.fn == "fit" and self._train_progress_bar is not None and not self.train_progress_bar.disable:
            self._postfix(trainer, pl_module)


class StageProgressLog(_Placed, ProgressBar):
    """Progress as log lines (``reloc.train``'s logger), for output that is not a terminal: when a stage starts,
    every ``every`` optimiser steps (``None``: about ten lines a stage) and at its last step, and after each
    validation with its headline metrics, e.g.
    ``stage 1/3 separate: step 100/200, 45 s elapsed, about 3 min left in the job``."""

    def __init__(self, every: int | None = None, clock: Callable[[], float] = time.monotonic):
        super().__init__()
        if every is not None and (isinstance(every, bool) or not isinstance(every, int) or every < 1):
            raise ValueError(f"callbacks.progress_bar.every: expected an integer >= 1 (steps) or null, got {every!r}")
        self.every = every
        self.clock = clock
        self._enabled = True
        self._stage_t0: float | None = None
        self._last_logged = -1

    def disable(self) -> None:
        self._enabled = False

    def enable(self) -> None:
        self._enabled = True

    @property
    def is_enabled(self) -> bool:
        return self._enabled

    def interval(self, total: int) -> int:
        """The steps between two lines: ``every``, or a tenth of the stage (at least 1)."""
        return self.every if self.every is not None else max(1, math.ceil(total / 10))

    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        plan, stage = self._placed(trainer)
        step = int(trainer.global_step)
        plan.start(stage.key, step)
        self._stage_t0, self._last_logged = self.clock(), step
        if self._enabled:
            total = self._total(trainer, stage)
            start = f", resuming at step {step}" if step else ""
            log.info("%s: training %d steps%s", stage.label, total, start)

    def line(self, trainer: L.Trainer) -> str:
        """``stage 1/3 separate: step 100/200, 45 s elapsed, about 3 min left in the job``."""
        plan, stage = self._placed(trainer)
        step = int(trainer.global_step)
        elapsed = 0.0 if self._stage_t0 is None else self.clock() - self._stage_t0
        return (f"{stage.label}: step {step}/{self._total(trainer, stage)}, {format_seconds(elapsed)} elapsed, "
                f"{self._left_text(plan, stage, step)} left in the job")

    def on_train_batch_end(self, trainer: L.Trainer, pl_module: L.LightningModule, outputs: Any, batch: Any,
                           batch_idx: int) -> None:
        plan, stage = self._placed(trainer)
        step = int(trainer.global_step)
        plan.advance(stage.key, step)
        total = self._total(trainer, stage)
        if not self._enabled or step == self._last_logged:
            return
        if step % self.interval(total) == 0 or step >= total:
            self._last_logged = step
            log.info("%s", self.line(trainer))

    def on_validation_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if not self._enabled or trainer.sanity_checking or trainer.state.fn != "fit":
            return
        _, stage = self._placed(trainer)
        shown = [f"{k} {float(v):.3f}" for k, v in trainer.callback_metrics.items()
                 if k in ("val/median_position_m", "val/median_orientation_deg")]
        log.info("%s: validated at step %d%s", stage.label, trainer.global_step,
                 f": {', '.join(shown)}" if shown else "")


def stage_progress(refresh_rate: int = 10, every: int | None = None, terminal: bool | None = None) -> ProgressBar:
    """The progress callback for a stage's trainer: a :class:`StageProgressBar` (tqdm, redrawn every
    ``refresh_rate`` steps) when standard output is a terminal (``terminal`` ``None``: ``sys.stdout.isatty()``),
    else a :class:`StageProgressLog` (a line every ``every`` steps; ``None``: about ten a stage)."""
    if terminal is None:
        terminal = bool(getattr(sys.stdout, "isatty", lambda: False)())
    if terminal:
        if isinstance(refresh_rate, bool) or not isinstance(refresh_rate, int) or refresh_rate < 1:
            raise ValueError(f"callbacks.progress_bar.refresh_rate: expected an integer >= 1, got {refresh_rate!r}")
        return StageProgressBar(refresh_rate=refresh_rate)
    return StageProgressLog(every=every)
