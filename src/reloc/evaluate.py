"""``python -m reloc.evaluate [overrides]``: evaluate a trained checkpoint (:mod:`reloc.scoring.run`).

With a training run's overrides it finds that run's final checkpoint; ``ckpt_path=``, ``split=``,
``bayesian.samples=`` and ``out_dir=`` are described in ``conf/evaluate.yaml``.
"""

import logging

import hydra
from omegaconf import DictConfig

from reloc.common.cli import errors_logged, task_overrides
from reloc.common.paths import CONF_DIR
from reloc.experiment.checkpoints import CheckpointError
from reloc.report.evaluation import write_report
from reloc.scoring.run import evaluate
from reloc.scoring.scorer import EvaluationError

log = logging.getLogger("reloc.evaluate")


@hydra.main(config_path=str(CONF_DIR), config_name="evaluate", version_base="1.3")
def main(cfg: DictConfig) -> float:
    with errors_logged(log, CheckpointError, EvaluationError, FileNotFoundError, PermissionError, ValueError):
        metrics = evaluate(cfg, task_overrides(), report=write_report)
    return float(metrics["heads"][metrics["primary_head"]]["all"]["median_position_m"])


if __name__ == "__main__":
    main()
