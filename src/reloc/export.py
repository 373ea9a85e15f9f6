"""``python -m reloc.export [overrides]``: a trained network to TorchScript and ONNX (:mod:`reloc.inference.deploy`).

The checkpoint is found as ``reloc.evaluate`` finds it (or ``ckpt_path=``); options in ``conf/export.yaml``.
"""

import logging

import hydra
from omegaconf import DictConfig

from reloc.common.cli import errors_logged, task_overrides
from reloc.common.paths import CONF_DIR
from reloc.experiment.checkpoints import CheckpointError
from reloc.inference.deploy import ExportError, export_from_config

log = logging.getLogger("reloc.export")


@hydra.main(config_path=str(CONF_DIR), config_name="export", version_base="1.3")
def main(cfg: DictConfig) -> None:
    with errors_logged(log, CheckpointError, ExportError, FileNotFoundError, PermissionError, ValueError):
        print(f"\n{export_from_config(cfg, task_overrides())}\n", flush=True)


if __name__ == "__main__":
    main()
