"""The files of an experiment folder (``${paths.exp_dir}``): the one place that spells their names.

::

    <exp_dir>/<stage>/final.ckpt        weights at the end of the stage (what the next stage starts from)
                      last.ckpt         while it trains (resuming a killed run); removed once final.ckpt exists
                      best.ckpt         by val/median_position_m, weights only
                      metrics.csv       the training history (Lightning's CSVLogger)
                      metrics.json      the stage's result (test medians per condition)
                      config.yaml       the resolved config it was trained with
                      eval-<split>/     evaluation outputs (predictions*.csv, metrics.json)
    <exp_dir>/baseline-<model>/         the same-budget PoseNet baseline's experiment folder

No torch or Lightning imports.
"""

from __future__ import annotations

from pathlib import Path

__all__ = [
    "BASELINE_PREFIX",
    "BEST",
    "BEST_STEM",
    "CONFIG",
    "EVAL_PREFIX",
    "ExperimentLayout",
    "FINAL",
    "FINAL_STEM",
    "LAST",
    "LAST_STEM",
    "METRICS_CSV",
    "METRICS_JSON",
    "STAGE_FILES",
    "eval_folder_name",
    "stage_dir_of",
]

#: the weights at the end of a stage
FINAL = "final.ckpt"
#: the checkpoint of a stage that is still training (with optimiser state, for resuming)
LAST = "last.ckpt"
#: the best validation checkpoint (weights only)
BEST = "best.ckpt"
#: a stage's result, and an evaluation folder's metrics
METRICS_JSON = "metrics.json"
#: a stage's training history (the file name Lightning's CSVLogger writes)
METRICS_CSV = "metrics.csv"
#: the resolved config a stage was trained with
CONFIG = "config.yaml"
#: the stems Lightning's ``ModelCheckpoint(filename=...)`` takes, and that name evaluation folders
FINAL_STEM, LAST_STEM, BEST_STEM = Path(FINAL).stem, Path(LAST).stem, Path(BEST).stem
#: evaluation folders are ``eval-<split>...``
EVAL_PREFIX = "eval"
#: a baseline's experiment folder is ``baseline-<model>``
BASELINE_PREFIX = "baseline"
#: the files of a stage folder that a fresh start of the stage removes
STAGE_FILES = (LAST, BEST, FINAL, METRICS_JSON, CONFIG, METRICS_CSV)


def eval_folder_name(split: str, samples: int = 0, checkpoint_stem: str = FINAL_STEM,
                     prefix: str = EVAL_PREFIX) -> str:
    """``<prefix>-<split>[-bayes<N>][-<checkpoint stem unless final>]``, e.g. ``eval-test``, ``eval-test-bayes30``."""
    name = f"{prefix}-{split}"
    if samples > 1:
        name += f"-bayes{samples}"
    if checkpoint_stem != FINAL_STEM:
        name += f"-{checkpoint_stem}"
    return name


def stage_dir_of(checkpoint: str | Path) -> Path:
    """The stage folder a checkpoint file lies in."""
    return Path(checkpoint).parent


class ExperimentLayout:
    """The paths of one experiment folder (nothing is created or checked)."""

    def __init__(self, exp_dir: str | Path):
        self.exp_dir = Path(exp_dir)

    def __repr__(self) -> str:
        return f"ExperimentLayout({str(self.exp_dir)!r})"

    def stage_dir(self, stage: str) -> Path:
        return self.exp_dir / stage

    def final(self, stage: str) -> Path:
        return self.stage_dir(stage) / FINAL

    def last(self, stage: str) -> Path:
        return self.stage_dir(stage) / LAST

    def best(self, stage: str) -> Path:
        return self.stage_dir(stage) / BEST

    def metrics_json(self, stage: str) -> Path:
        return self.stage_dir(stage) / METRICS_JSON

    def metrics_csv(self, stage: str) -> Path:
        return self.stage_dir(stage) / METRICS_CSV

    def config(self, stage: str) -> Path:
        return self.stage_dir(stage) / CONFIG

    def eval_dir(self, stage: str, split: str = "test", samples: int = 0) -> Path:
        """The evaluation folder of the stage's ``final.ckpt`` (``reloc.train`` writes ``eval-test``)."""
        return self.stage_dir(stage) / eval_folder_name(split, samples)

    def baseline_dir(self, model: str) -> Path:
        """The experiment folder of the same-budget baseline ``model`` (a ``conf/model`` name)."""
        return self.exp_dir / f"{BASELINE_PREFIX}-{model}"
