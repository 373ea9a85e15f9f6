"""``python -m reloc.reproduce table=<table> [overrides]``: train what one of the paper's tables needs and write it.

The runs are :mod:`reloc.experiment.reproduce`'s, the table :mod:`reloc.report.paper_tables`'; the tables are
``conf/table/*.yaml``.
"""

import logging

import hydra
from omegaconf import DictConfig

from reloc.common.cli import errors_logged, task_overrides
from reloc.common.paths import CONF_DIR
from reloc.experiment.checkpoints import CheckpointError
from reloc.experiment.reproduce import ReproduceError
from reloc.report.paper_tables import reproduce

log = logging.getLogger("reloc.reproduce")


@hydra.main(config_path=str(CONF_DIR), config_name="reproduce", version_base="1.3")
def main(cfg: DictConfig) -> None:
    with errors_logged(log, ReproduceError, CheckpointError, FileNotFoundError, PermissionError, FloatingPointError):
        reproduce(cfg, task_overrides() or [])


if __name__ == "__main__":
    main()
