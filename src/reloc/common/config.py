"""Config values read in many places: an OmegaConf node as plain Python, and the check of an MC-dropout sample count."""

from __future__ import annotations

from typing import Any

from omegaconf import DictConfig, ListConfig, OmegaConf


def to_plain(value: Any) -> Any:
    """``value`` as plain containers, interpolations resolved, when it is an OmegaConf node; anything else as it is
    (checkpoints, JSON files and ``instantiate`` get these, not OmegaConf objects)."""
    if isinstance(value, (DictConfig, ListConfig)):
        return OmegaConf.to_container(value, resolve=True)
    return value


def check_samples(samples: Any, key: str = "samples", least: int = 0) -> int:
    """``samples``, the random crops per frame of MC-dropout sampling (0 or 1: one centre crop, deterministic; N > 1:
    Bayesian), when it is an integer ``>= least``; else a one-line ``ValueError`` naming ``key``."""
    if isinstance(samples, bool) or not isinstance(samples, int) or samples < least:
        raise ValueError(f"{key}={samples!r}: expected an integer >= {least} (random crops per frame; 0 or 1: "
                         "deterministic, N > 1: Bayesian)")
    return samples
