"""Loggers of a stage: CSV always, plus the dashboards chosen with ``logger=``."""

from __future__ import annotations

import logging
import os
from pathlib import Path

from hydra.utils import instantiate
from lightning.pytorch.loggers import CSVLogger, Logger
from omegaconf import DictConfig, OmegaConf

log = logging.getLogger(__name__)


def wandb_has_credentials() -> bool:
    """True when a W&B key is configured (environment or ``~/.netrc`` from ``wandb login``)."""
    if os.environ.get("WANDB_API_KEY") or os.environ.get("WANDB_MODE") == "online":
        return True
    netrc = Path(os.environ.get("NETRC", Path.home() / ".netrc"))
    try:
        return "api.wandb.ai" in netrc.read_text()
    except OSError:
        return False


def build_loggers(cfg: DictConfig, stage: str, stage_dir: Path) -> list[Logger]:
    loggers: list[Logger] = [CSVLogger(save_dir=str(stage_dir), name="", version="")]
    for key, lcfg in (cfg.get("logger") or {}).items():
        if lcfg is None or "_target_" not in lcfg:
            continue
        lcfg = OmegaConf.to_container(lcfg, resolve=True)
        target = lcfg["_target_"]
        if target.endswith("TensorBoardLogger"):
            lcfg["version"] = lcfg.get("version") or stage
        if target.endswith("WandbLogger"):
            if lcfg.get("offline") is None:
                lcfg["offline"] = not wandb_has_credentials()
                if lcfg["offline"]:
                    log.info("wandb: no credentials found, logging offline (upload later with `wandb sync %s`)",
                             Path(lcfg.get("save_dir", ".")) / "wandb")
            lcfg.setdefault("name", f"{cfg.name}/{stage}")
            lcfg["job_type"] = stage
            Path(lcfg.get("save_dir", ".")).mkdir(parents=True, exist_ok=True)
        loggers.append(instantiate(lcfg))
        log.debug("logger %s: %s", key, target)
    return loggers
