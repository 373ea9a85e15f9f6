"""What a training job returns to a sweep and what it records: :class:`Objective` (the weighted validation
metrics a sweeper minimises) and the job's ``status.json`` (:func:`read_status`).

Used by :mod:`reloc.experiment.sweep` (which writes them) and :mod:`reloc.report.sweep_summary` (which reads them).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from omegaconf import DictConfig

from reloc.common.config import to_plain
from reloc.experiment.registry import ALL, PIPELINE, STAGE_INFO

#: the file every multirun job writes into its folder
STATUS_FILE = "status.json"
#: ``objective.metrics`` when a config has none: metres + 0.02 x degrees
DEFAULT_OBJECTIVE: dict[str, float] = {"val/median_position_m": 1.0, "val/median_orientation_deg": 0.02}


class ObjectiveError(ValueError):
    """``objective.metrics`` is malformed, names a metric the run does not produce, or evaluates to NaN/Inf."""


# ------------------------------------------------------------------------------- the objective


def final_stage(requested: str) -> str:
    """The stage whose metrics a run ends with: ``all`` ends with ``finetune_all``, any other stage is itself."""
    return PIPELINE[-1] if requested == ALL else requested


def val_metric_names(stage: str) -> list[str]:
    """The validation metrics a stage logs (what ``objective.metrics`` may name).

    Every stage logs ``val/median_position_m`` and ``val/median_orientation_deg`` for its primary head
    (stage one: the mean of its two streams) and ``val/<head>/median_*`` for its other heads
    (:meth:`reloc.experiment.stages.base.PoseStage.on_validation_epoch_end`).
    """
    if stage not in STAGE_INFO:
        raise ValueError(f"unknown stage {stage!r}; expected one of {', '.join(STAGE_INFO)}")
    heads, primary = STAGE_INFO[stage].heads, STAGE_INFO[stage].primary_head
    names = ["val/median_position_m", "val/median_orientation_deg"]
    for head in heads:
        if head != primary:
            names += [f"val/{head}/median_position_m", f"val/{head}/median_orientation_deg"]
    return names


@dataclass(frozen=True)
class Objective:
    """A weighted sum of validation metrics, lower is better (``objective.metrics: {name: weight}``)."""

    weights: dict[str, float] = field(default_factory=lambda: dict(DEFAULT_OBJECTIVE))

    @classmethod
    def from_mapping(cls, metrics: Any, where: str = "objective.metrics") -> Objective:
        """Check ``{metric name: weight}`` (non-empty, names ``val/...``, finite numeric weights)."""
        metrics = to_plain(metrics)
        if not isinstance(metrics, Mapping) or not metrics:
            raise ObjectiveError(f"{where} must be a non-empty mapping of validation metric -> weight, e.g. "
                                 f"{{val/median_position_m: 1.0, val/median_orientation_deg: 0.02}}; got {metrics!r}")
        weights: dict[str, float] = {}
        for name, w in metrics.items():
            if not isinstance(name, str) or not name.startswith("val/"):
                raise ObjectiveError(f"{where}: {name!r} is not a validation metric name (they start with 'val/', "
                                     "e.g. val/median_position_m)")
            if isinstance(w, bool) or not isinstance(w, (int, float)) or not math.isfinite(w):
                raise ObjectiveError(f"{where}.{name}: the weight must be a finite number, got {w!r}")
            weights[name] = float(w)
        if not any(weights.values()):
            raise ObjectiveError(f"{where}: every weight is 0; give at least one metric a non-zero weight")
        return cls(weights)

    @classmethod
    def from_config(cls, cfg: DictConfig | Mapping) -> Objective:
        """The ``objective`` section of a training config (the default when it has none)."""
        section = cfg.get("objective") if hasattr(cfg, "get") else None
        if section is None:
            return cls()
        if not hasattr(section, "get") or section.get("metrics") is None:
            raise ObjectiveError(f"objective must have a 'metrics' mapping of validation metric -> weight; got {section!r}")
        return cls.from_mapping(section.get("metrics"))

    @classmethod
    def parse(cls, spec: str) -> Objective:
        """``"val/median_position_m=1,val/median_orientation_deg=0.02"`` (the ``--objective`` of reloc.summarize)."""
        weights: dict[str, Any] = {}
        for part in (p.strip() for p in spec.split(",")):
            if not part:
                continue
            name, eq, w = part.partition("=")
            if not eq:
                raise ObjectiveError(f"--objective: {part!r} is not METRIC=WEIGHT (e.g. val/median_position_m=1)")
            try:
                weights[name.strip()] = float(w)
            except ValueError:
                raise ObjectiveError(f"--objective: the weight of {name.strip()} must be a number, got {w.strip()!r}") from None
        return cls.from_mapping(weights, where="--objective")

    @property
    def terms(self) -> dict[str, float]:
        """The metrics with a non-zero weight (a weight of 0 turns a term off)."""
        return {name: w for name, w in self.weights.items() if w != 0}

    def describe(self) -> str:
        """``1 x val/median_position_m + 0.02 x val/median_orientation_deg``."""
        return " + ".join(f"{w:g} x {name}" for name, w in self.terms.items())

    def check_stage(self, stage: str) -> None:
        """Raise :class:`ObjectiveError` (before any training) if ``stage`` does not log every metric."""
        known = val_metric_names(stage)
        missing = [m for m in self.terms if m not in known]
        if missing:
            raise ObjectiveError(
                f"objective.metrics names {', '.join(missing)}, which the final stage ({stage}) does not log; "
                f"it logs: {', '.join(known)}"
            )

    def value(self, metrics: Mapping[str, Any], where: str = "the final stage") -> float:
        """The weighted sum over ``metrics``; :class:`ObjectiveError` if one is missing or it is not finite."""
        missing = [m for m in self.terms if m not in metrics]
        if missing:
            have = ", ".join(sorted(metrics)) or "none"
            raise ObjectiveError(f"objective.metrics names {', '.join(missing)}, which {where} did not produce; "
                                 f"it produced: {have}")
        try:
            total = sum(w * float(metrics[m]) for m, w in self.terms.items())
        except (TypeError, ValueError) as e:
            raise ObjectiveError(f"objective: a metric of {where} is not a number ({e})") from None
        if not math.isfinite(total):
            terms = ", ".join(f"{m}={metrics[m]}" for m in self.terms)
            raise ObjectiveError(f"objective is {total} ({terms}) for {where}: the run diverged or validated on no frames")
        return total


def read_status(folder: str | Path) -> dict | None:
    """A job folder's ``status.json`` as a dict; ``None`` if it is missing or unreadable (a job that died)."""
    try:
        data = json.loads((Path(folder) / STATUS_FILE).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None
