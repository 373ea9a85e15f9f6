"""The training stages in one table: their order, chaining, heads and what each trains.

Every stage vocabulary of the package is derived from :data:`STAGE_TABLE`: the stage classes of
:mod:`reloc.experiment.stages.modules` take their ``stage_name``, ``report_heads`` and primary head from it,
and the runner, checkpoint lookup, scoring and report code read the constants below. No torch or Lightning
imports, so report code can import it cheaply.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

__all__ = [
    "ALL",
    "DUAL_ORDER",
    "FINAL_ORDER",
    "FUSION_TRAINED_STAGES",
    "HEADLINE_HEADS",
    "HEADS_DUAL",
    "HEAD_ORDER",
    "PIPELINE",
    "PREVIOUS",
    "PRIMARY_ORDER",
    "STAGE_HEADS",
    "STAGE_INFO",
    "STAGE_NAMES",
    "STAGE_TABLE",
    "StageInfo",
    "primary_of",
    "stage_chain",
]

#: the stream heads whose poses a dual-stream stage reports
HEADS_DUAL = ("color", "depth", "fused")
#: ``+stage=all``: the dual-stream pipeline in one process
ALL = "all"


@dataclass(frozen=True)
class StageInfo:
    """One training stage."""

    name: str  #: ``+stage=<name>`` and its folder in the experiment folder
    previous: str | None  #: the stage whose ``final.ckpt`` it starts from (``None``: starts fresh)
    heads: tuple[str, ...]  #: the heads it reports (``metrics.json["test"]``, the module's ``report_heads``)
    primary_head: str  #: the head logged as ``val/median_*`` (``mean``: the mean of its two streams)
    trains: tuple[str, ...]  #: the parts of the network it trains
    label: str  #: short human name (the results table of ``reloc.train``)
    model: str  #: the ``model.name`` it trains (``dual_stream`` or ``posenet``)

    @property
    def trains_fusion(self) -> bool:
        """Whether its fusion layers are trained (its fused features mean something)."""
        return "fusion" in self.trains

    @property
    def headline_heads(self) -> tuple[str, ...]:
        """The heads that stand for the stage in summaries: its primary head, or every head when the primary
        is a combination of them (stage one)."""
        return (self.primary_head,) if self.primary_head in self.heads else self.heads


#: the stages, dual-stream pipeline first (in training order), then the PoseNet baseline
STAGE_TABLE: tuple[StageInfo, ...] = (
    StageInfo("separate", None, ("color", "depth"), "mean", ("color_stream", "depth_stream"), "stage 1",
              "dual_stream"),
    StageInfo("finetune_fc", "separate", HEADS_DUAL, "fused", ("fusion",), "stage 2", "dual_stream"),
    StageInfo("finetune_all", "finetune_fc", HEADS_DUAL, "fused", ("color_stream", "depth_stream", "fusion"),
              "stage 3", "dual_stream"),
    StageInfo("single", None, ("pose",), "pose", ("network",), "PoseNet", "posenet"),
)

#: ``{name: StageInfo}`` in table order
STAGE_INFO: dict[str, StageInfo] = {s.name: s for s in STAGE_TABLE}
#: every stage name, in table order (listings sort by it)
STAGE_NAMES: tuple[str, ...] = tuple(STAGE_INFO)
#: the stage each stage starts from
PREVIOUS: dict[str, str] = {s.name: s.previous for s in STAGE_TABLE if s.previous is not None}


def _pipeline() -> tuple[str, ...]:
    """The dual-stream stages in training order: the first one, then each stage's successor."""
    starts = [s.name for s in STAGE_TABLE if s.model == "dual_stream" and s.previous is None]
    if len(starts) != 1:
        raise RuntimeError(f"registry: expected one first dual-stream stage, got {starts}")
    chain = [starts[0]]
    while nxt := [s for s, p in PREVIOUS.items() if p == chain[-1]]:
        chain.append(nxt[0])
    return tuple(chain)


#: the dual-stream stages in training order (``+stage=all`` runs them in turn)
PIPELINE: tuple[str, ...] = _pipeline()
#: the dual-stream stages whose final checkpoint is picked by default, most trained first
DUAL_ORDER: tuple[str, ...] = tuple(reversed(PIPELINE))
#: the stage folders whose ``final.ckpt`` an experiment folder stands for, most trained first
FINAL_ORDER: tuple[str, ...] = (*DUAL_ORDER, *(s for s in STAGE_NAMES if s not in PIPELINE))
#: the heads each stage reports in ``metrics.json["test"]``
STAGE_HEADS: dict[str, tuple[str, ...]] = {s.name: s.heads for s in STAGE_TABLE}
#: the stages whose fusion layers are trained
FUSION_TRAINED_STAGES: tuple[str, ...] = tuple(s.name for s in STAGE_TABLE if s.trains_fusion)
#: report order of the heads (first seen in the table)
HEAD_ORDER: tuple[str, ...] = tuple(dict.fromkeys(h for s in STAGE_TABLE for h in s.heads))
#: which head of an evaluation is primary (``predictions.csv``): the first of these it has
PRIMARY_ORDER: tuple[str, ...] = ("fused", "pose", "color", "depth")
#: the headline heads of the stages, in order of :data:`PRIMARY_ORDER` (a sweep summary shows the first present)
HEADLINE_HEADS: tuple[tuple[str, ...], ...] = tuple(
    sorted(dict.fromkeys(s.headline_heads for s in STAGE_TABLE), key=lambda hs: PRIMARY_ORDER.index(hs[0])))


def primary_of(heads: Iterable[str]) -> str:
    """The primary head among ``heads`` (the first of :data:`PRIMARY_ORDER` present); ``StopIteration`` if none."""
    heads = tuple(heads)
    return next(h for h in PRIMARY_ORDER if h in heads)


def stage_chain(stage: str) -> tuple[str, ...]:
    """The stages whose weights ``stage``'s depend on, first to last (``stage`` alone outside the pipeline)."""
    return PIPELINE[: PIPELINE.index(stage) + 1] if stage in PIPELINE else (stage,)
