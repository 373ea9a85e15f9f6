"""``python -m reloc.predict input=/path/to/frames [overrides]``: poses for folders of frames, no ground truth needed.

The library is :mod:`reloc.inference.folders`; inputs, formats and outputs are described in ``conf/predict.yaml``.
"""

import logging

import hydra
from omegaconf import DictConfig

from reloc.common.cli import errors_logged, task_overrides
from reloc.common.paths import CONF_DIR
from reloc.data.io import DataError
from reloc.experiment.checkpoints import CheckpointError
from reloc.inference.folders import predict

log = logging.getLogger("reloc.predict")


@hydra.main(config_path=str(CONF_DIR), config_name="predict", version_base="1.3")
def main(cfg: DictConfig) -> int:
    with errors_logged(log, CheckpointError, DataError, FileNotFoundError, PermissionError, ValueError):
        payload = predict(cfg, task_overrides())
    return int(payload["frames"])


if __name__ == "__main__":
    main()
