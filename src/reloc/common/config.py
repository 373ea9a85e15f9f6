"""Config values read in many places: an OmegaConf node as plain Python, a nested mapping flattened, an MC-dropout sample count checked."""

from __future__ import annotations

from collections.abc import Mapping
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


def flatten(tree: Mapping, sep: str = "/", prefix: str = "") -> dict[str, Any]:
    """``{"a": {"b": 1}}`` → ``{"a/b": 1}`` (lists are kept as values)."""
    out: dict[str, Any] = {}
    for k, v in tree.items():
        key = f"{prefix}{sep}{k}" if prefix else str(k)
        if isinstance(v, Mapping) and v:
            out.update(flatten(v, sep, key))
        else:
            out[key] = v
    return out
