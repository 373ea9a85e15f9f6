"""Learning-rate schedules that know their stage's length (``conf/scheduler``).

A stage passes its ``max_steps`` as ``total_steps`` to a scheduler factory that takes it, so one config
(``scheduler=cosine``) fits every stage and budget.
"""

from __future__ import annotations

import math

from torch.optim import Optimizer
from torch.optim.lr_scheduler import LambdaLR

__all__ = ["warmup_cosine"]


def warmup_cosine(optimizer: Optimizer, total_steps: int, warmup_fraction: float = 0.05,
                  final_factor: float = 0.01) -> LambdaLR:
    """Linear warm-up from ~0 over ``warmup_fraction`` of ``total_steps``, then a cosine decay to
    ``final_factor`` times the base learning rate at ``total_steps`` (per optimiser step)."""
    if int(total_steps) < 1:
        raise ValueError(f"scheduler: total_steps must be >= 1, got {total_steps}")
    if not 0 <= warmup_fraction < 1:
        raise ValueError(f"scheduler.warmup_fraction must be in [0, 1), got {warmup_fraction}")
    if not 0 <= final_factor <= 1:
        raise ValueError(f"scheduler.final_factor must be in [0, 1], got {final_factor}")
    total = int(total_steps)
    warmup = int(round(warmup_fraction * total))

    def factor(step: int) -> float:
        if step < warmup:
            return (step + 1) / (warmup + 1)
        t = min(1.0, (step - warmup) / max(1, total - warmup))
        return final_factor + (1 - final_factor) * 0.5 * (1 + math.cos(math.pi * t))

    return LambdaLR(optimizer, factor)
