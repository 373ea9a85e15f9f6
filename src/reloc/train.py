"""``python -m reloc.train [+stage=separate|finetune_fc|finetune_all|all|single] [overrides]``.

Trains the configured stage(s) of ``conf/train.yaml`` (:mod:`reloc.experiment.runner`); in a multirun (``-m``,
the ``sweeps/`` definitions) every job trains in its own folder and records ``status.json``.
"""

import logging

import hydra
from omegaconf import DictConfig

from reloc.common.cli import errors_logged, task_overrides
from reloc.common.paths import CONF_DIR
from reloc.experiment.runner import EXPECTED_ERRORS, train_job
from reloc.experiment.objective import ObjectiveError

log = logging.getLogger("reloc.train")


@hydra.main(config_path=str(CONF_DIR), config_name="train", version_base="1.3")
def main(cfg: DictConfig) -> float:
    with errors_logged(log, *EXPECTED_ERRORS, ObjectiveError):
        return train_job(cfg, task_overrides())


if __name__ == "__main__":
    main()
