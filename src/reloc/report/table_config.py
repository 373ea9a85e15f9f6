"""The schema of a paper table (``conf/table/*.yaml``, read by :func:`reloc.report.paper_tables.table_spec`).

Registered in Hydra's ConfigStore as ``table/schema``, which every table file extends: a mistyped key
(``table.rows.posenet.stgae=single``) or a value of the wrong type (``table.rows.posenet.bayesian=many``) stops
at composition naming the key, and a row lacking one of its five names is a missing value of that key.
``table_spec`` checks what a type cannot: that a row's run, stage and head exist and the improvement's rows do.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, List, Optional

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING

__all__ = ["ImprovementConfig", "RowConfig", "TableConfig"]


@dataclass
class RowConfig:
    """One row (Table III: one column): the checkpoint it evaluates and its labels."""

    run: str = MISSING           # a key of ``runs:`` (conf/reproduce.yaml)
    stage: str = MISSING         # the run's stage whose final checkpoint the row evaluates
    head: str = MISSING          # the head of that stage shown (fused | color | depth | pose; <head>/refined: its
                                 # poses refined against the scene map)
    architecture: str = MISSING  # label: the architecture column
    input: str = MISSING         # label: the input column
    bayesian: int = 0            # 0: deterministic; N >= 2: MC dropout with N random crops per frame


@dataclass
class ImprovementConfig:
    """The improvement-in-percent table: the model row over the baseline row."""

    baseline: str = MISSING  # a row id
    model: str = MISSING     # a row id


@dataclass
class TableConfig:
    name: str = MISSING                       # the table's folder: ${paths.output_root}/tables/<name>/
    title: Optional[str] = None               # null: the name
    conditions: List[str] = MISSING           # test conditions shown (a pair of columns each); all: every test frame
    scenes: Optional[List[str]] = None        # null: the runs' own data; scene folders under a dataset root (Table III)
    scene_data: str = "sevenscenes"           # the data= config of a scene
    improvement: Optional[ImprovementConfig] = None
    rows: Dict[str, RowConfig] = MISSING      # row id -> row, in the table's order


ConfigStore.instance().store(group="table", name="schema", node=TableConfig)
