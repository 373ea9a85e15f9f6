"""The Lightning callbacks of a stage: ``final.ckpt`` when ``fit`` ends, its validation passes' clock, the keep-better-start guard."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import lightning as L
from omegaconf import DictConfig

from reloc.common.timing import PhaseClock
from reloc.experiment.checkpoints import load_weights
from reloc.experiment.layout import FINAL, LAST, ExperimentLayout, stage_dir_of
from reloc.experiment.objective import Objective, ObjectiveError
from reloc.experiment.registry import PREVIOUS

log = logging.getLogger("reloc.train")


class FinalCheckpoint(L.Callback):
    """Writes the stage's ``final.ckpt`` when ``fit`` ends, in the training processes.

    ``trainer.save_checkpoint`` writes on global rank zero only (all ranks meet in its barrier). It runs here rather
    than after ``fit`` because with ``ddp_spawn`` only the workers hold the step count and the optimiser state (the
    main process gets the weights back, nothing else).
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


def describe_worse(worse: dict[str, list[float]]) -> str:
    """``val/median_orientation_deg 12.37 against 11.14, ...``: the validation metrics a stage ended worse in."""
    return ", ".join(f"{m} {end:.3f} against {start:.3f}" for m, (end, start) in worse.items())


class KeepBetterStart(L.Callback):
    """``stages.<name>.keep_better_start``: when ``fit`` ends (before
    :class:`FinalCheckpoint` writes), compare the stage's last validation with the
    previous stage's (its ``metrics.json`` ``val``, the same weights the stage started from) on each term of the sweep
    objective (``objective.metrics``: the primary head's position and orientation by default), and where the stage
    ended worse in any of them put the previous stage's weights back, so ``final.ckpt`` holds a stage no worse than the
    one before it. ``decision`` says what happened (``metrics.json`` ``kept_start``: the terms that got worse, both
    objectives, the trained weights' validation)."""

    def __init__(self, init: Path, previous: str, previous_val: dict, objective: Objective):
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


def keep_better_start(cfg: DictConfig, dm, name: str, init: Path | None) -> KeepBetterStart | None:
    """The :class:`KeepBetterStart` callback of stage ``name`` (data module ``dm``), or None where it is off or there is
    nothing to compare (no previous stage, its ``metrics.json`` has no validation metrics, or the validation frames are
    the test frames: choosing by them would be choosing by the test split)."""
    if init is None or not cfg.stages[name].get("keep_better_start", False):
        return None
    if dm.val_is_test():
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
    return KeepBetterStart(init, prev, val, Objective.from_config(cfg))
