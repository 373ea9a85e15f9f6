"""Distributed stages (``trainer=ddp | ddp_cpu``, SLURM tasks; docs/cluster.md): the launch check, the spawned case, rank zero's writes."""

from __future__ import annotations

import contextlib
import logging
from pathlib import Path

import lightning as L
import torch

log = logging.getLogger("reloc.train")


def spawned(trainer: L.Trainer) -> bool:
    """Whether ``fit`` ran in spawned worker processes (``ddp_spawn``) and this is the main process, which ran no
    training loop of its own (its ``global_step`` stays 0; a stage trains at least one step)."""
    return trainer.world_size > 1 and trainer.global_step == 0


def check_ddp_launch(trainer: L.Trainer) -> None:
    """Stop before ``trainer.strategy=ddp`` starts its other processes inside a multirun.

    That strategy starts them by running the command line again (with ``LOCAL_RANK`` set), which in a multirun
    (``-m``; every job of ``hydra/launcher=local``) would start the whole sweep again. Its launcher is the one that
    holds a cluster environment (``launcher.cluster_environment``; the spawning launchers hold none).
    """
    launcher = trainer.strategy.launcher
    env = getattr(launcher, "cluster_environment", None)
    if env is None or trainer.world_size < 2 or env.creates_processes_externally:  # SLURM tasks, torchrun
        return
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    if HydraConfig.initialized() and HydraConfig.get().mode == RunMode.MULTIRUN:
        raise ValueError(
            f"trainer.strategy=ddp with trainer.devices={trainer.num_devices} starts "
            "its other processes by running the command line again, which in a multirun (-m, hydra/launcher=local) "
            "would start the sweep again; use trainer.strategy=ddp_spawn in a local sweep, or hydra/launcher=slurm "
            "(SLURM starts one task per GPU)"
        )


def fitted_steps(trainer: L.Trainer, final: Path) -> int:
    """Optimiser steps of the stage: ``trainer.global_step``, or under ``ddp_spawn`` (whose main process ran no loop)
    the workers' count saved in ``final.ckpt``."""
    if spawned(trainer):
        return int(torch.load(final, map_location="cpu", mmap=True, weights_only=False)["global_step"])
    return trainer.global_step


@contextlib.contextmanager
def rank_zero_writes(trainer: L.Trainer, what: str):
    """``with rank_zero_writes(trainer, what) as zero: if zero: ...``: the evaluation and the files of a stage happen
    on global rank zero only (the only process with ``ddp_spawn``); under DDP the other ranks wait for it at the end
    of the block and stop with an error if it failed, so none waits forever."""
    if trainer.world_size > 1 and not trainer.is_global_zero:
        log.info("%s: global rank %d of %d leaves the test evaluation and the stage's files to rank zero",
                 what, trainer.global_rank, trainer.world_size)
        yield False
        if not trainer.strategy.broadcast(True, src=0):
            raise RuntimeError(f"{what}: global rank zero failed after training (see its log); "
                               f"rank {trainer.global_rank} stops too")
        return
    try:
        yield True
    except BaseException:
        with contextlib.suppress(Exception):
            trainer.strategy.broadcast(False, src=0)  # tell the waiting ranks
        raise
    trainer.strategy.broadcast(True, src=0)
