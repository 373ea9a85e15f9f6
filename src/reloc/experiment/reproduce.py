"""The runs of a paper table (``python -m reloc.reproduce``): composed from the table's rows, each stage reused or trained.

A run (``runs:`` of ``conf/reproduce.yaml``: a run key and its training overrides) is composed exactly as
``python -m reloc.train <the command line's training overrides> <the run's overrides> name=runs/<key>`` (Table III:
``name=runs/7scenes-<scene>/<key>`` after the scene's data overrides) and trained with
:class:`reloc.experiment.runner.Runner`, only the stages the table's rows need.

A finished stage folder (``final.ckpt``, ``metrics.json``, ``config.yaml``) is reused when its recorded config equals
the run's on what determines the weights (:func:`reloc.experiment.provenance.weight_config`; a key the recorded config
lacks counts only when its value differs from the current ``conf/`` default). A stage whose config differs, or whose
previous stage was trained after it, stops the command before anything trains, naming the folder and the keys,
unless ``retrain=true``, which retrains it and the stages after it. Missing stages are trained, interrupted ones
resumed. The table itself is :mod:`reloc.report.paper_tables`'.
"""

from __future__ import annotations

import logging
import re
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import yaml
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from hydra.core.override_parser.overrides_parser import OverridesParser
from omegaconf import DictConfig, ListConfig, OmegaConf

from reloc.common.paths import CONF_DIR
from reloc.experiment.layout import CONFIG, FINAL, LAST, METRICS_JSON, ExperimentLayout
from reloc.experiment.provenance import REPRODUCE_KEYS, config_differences, weight_config
from reloc.experiment.registry import PIPELINE, stage_chain
from reloc.experiment.runner import Runner

log = logging.getLogger("reloc.reproduce")

FOLDER_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
_MAX_LISTED = 12  # differing keys listed per stage in a message


class ReproduceError(ValueError):
    """A table cannot be reproduced as configured (the message names the key or folder and what is expected)."""


@dataclass
class Row:
    """One row (Table III: one column) of a table: which run, stage and head, and its labels."""

    id: str
    run: str
    stage: str
    head: str
    architecture: str
    input: str
    bayesian: int = 0  # > 1: evaluated with Bayesian sampling (MC dropout, that many random crops per frame)

    @property
    def label(self) -> str:
        return f"{self.architecture} ({self.input})"


@dataclass
class TableSpec:
    """A validated ``conf/table/<table>.yaml``."""

    name: str
    title: str
    conditions: list[str]
    rows: list[Row]
    scenes: list[str] | None = None
    scene_data: str = "sevenscenes"
    improvement: tuple[str, str] | None = None  # (baseline row id, model row id)

    def row(self, row_id: str) -> Row:
        return next(r for r in self.rows if r.id == row_id)

# ------------------------------------------------------------------------------ composing the runs


def _parse(overrides: Sequence[str], where: str):
    try:
        return OverridesParser.create().parse_overrides([str(o) for o in overrides])
    except Exception as e:  # hydra's OverrideParseException carries the position of the error
        raise ReproduceError(f"{where}: cannot parse the overrides {list(overrides)}: {e}") from e


def _override_key(o) -> str:
    return o.key_or_group + (f"@{o.package}" if o.package else "")


def training_overrides(overrides: Sequence[str]) -> list[str]:
    """The command line's overrides that are training keys (``table=...``, ``runs.*``, ``sevenscenes_root``,
    ``retrain`` and ``hydra.*`` left out); ``name`` and ``stage`` are left out with a warning (every run is
    named ``runs/<key>``, and the table's rows choose the stages)."""
    keep = []
    for o in _parse(overrides, "command line"):
        top = o.key_or_group.split(".")[0].split("/")[0]
        if top in REPRODUCE_KEYS:
            continue
        if top in ("name", "stage"):
            log.warning("%s ignored: %s", o.input_line,
                        "each run is named runs/<run key>" if top == "name" else "the table's rows choose the stages")
            continue
        keep.append(o.input_line)
    return keep


def merge_overrides(*groups: Sequence[str]) -> list[str]:
    """The override lists concatenated, a later override of the same key replacing an earlier one."""
    merged: dict[str, str] = {}
    for group in groups:
        for o in _parse(group, f"overrides {list(group)}"):
            key = _override_key(o)
            merged.pop(key, None)  # re-insert: the later one's position
            merged[key] = o.input_line
    return list(merged.values())


def group_overrides(overrides: Sequence[str]) -> list[str]:
    """The config-group choices among ``overrides`` (``model=posenet_rgb``, ``experiment=smoke``; not
    ``model.backbone=tiny``): what the defaults of a run are composed from."""
    return [o.input_line for o in _parse(overrides, "overrides")
            if "." not in o.key_or_group and not o.is_delete() and (CONF_DIR / o.key_or_group.split("@")[0]).is_dir()]


def _quote(value: str) -> str:
    """``value`` as a quoted Hydra override value (any path, spaces and commas included): quotes are escaped,
    and so are the backslashes before a quote or at the end (Hydra's quoted-string rule)."""
    escaped = re.sub(r"(\\*)'", lambda m: m.group(1) * 2 + "\\'", value)
    escaped = re.sub(r"(\\+)$", lambda m: m.group(1) * 2, escaped)
    return f"'{escaped}'"


def compose_run(overrides: Sequence[str]) -> DictConfig:
    """``conf/train.yaml`` composed with ``overrides`` (within the running Hydra app's search path if there is
    one, else from :data:`reloc.common.paths.CONF_DIR`)."""
    if GlobalHydra.instance().is_initialized():
        return compose(config_name="train", overrides=list(overrides))
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return compose(config_name="train", overrides=list(overrides))


@dataclass
class RunPlan:
    """One run of a table (a run key, on one scene for Table III): its composed config and what to train."""

    key: str
    scene: str | None
    overrides: list[str]
    cfg: DictConfig
    stages: list[str]  # the stages the table needs, in training order
    _defaults: DictConfig | None = field(default=None, repr=False)
    train: list[str] = field(default_factory=list)  # the stages this invocation trains
    reasons: dict[str, str] = field(default_factory=dict)  # stage -> why it is (re)trained
    blocked: dict[str, str] = field(default_factory=dict)  # stage -> why it would be replaced (needs retrain=true)

    @property
    def label(self) -> str:
        return self.key if self.scene is None else f"{self.key} ({self.scene})"

    @property
    def exp_dir(self) -> Path:
        return Path(self.cfg.paths.exp_dir).expanduser().resolve()

    @property
    def layout(self) -> ExperimentLayout:
        return ExperimentLayout(self.exp_dir)

    @property
    def defaults(self) -> DictConfig:
        """The config of the same config-group choices without the value overrides (composed when first needed)."""
        if self._defaults is None:
            self._defaults = compose_run(group_overrides(self.overrides))
        return self._defaults


def _scene_root(cfg: DictConfig, spec: TableSpec) -> Path:
    """``sevenscenes_root``, checked to hold every scene folder of ``spec``."""
    root = cfg.get("sevenscenes_root")
    if root in (None, ""):
        raise ReproduceError(
            f"table={spec.name} trains on Microsoft 7-Scenes: set sevenscenes_root=/path/to/7scenes, the folder "
            f"holding the scene folders {', '.join(spec.scenes)} (or choose scenes with table.scenes=[...])"
        )
    path = Path(str(root)).expanduser()
    if not path.is_dir():
        raise ReproduceError(f"sevenscenes_root={root}: no such folder (expected the folder holding "
                             f"{', '.join(spec.scenes)})")
    missing = [s for s in spec.scenes if not (path / s).is_dir()]
    if missing:
        raise ReproduceError(
            f"sevenscenes_root={root}: missing scene folder(s) {', '.join(missing)} "
            f"(expected {', '.join(str(path / s) for s in missing)}); table.scenes=[...] picks the scenes to use"
        )
    return path


def plan_runs(cfg: DictConfig, overrides: Sequence[str], spec: TableSpec) -> list[RunPlan]:
    """The runs the table ``spec`` needs, each composed from the command line's training overrides (``overrides``),
    the run's overrides, the scene's data (Table III) and ``name=runs/...``."""
    user = training_overrides(overrides)
    scenes: list[str | None] = list(spec.scenes) if spec.scenes else [None]
    root = _scene_root(cfg, spec) if spec.scenes else None
    plans: list[RunPlan] = []
    for scene in scenes:
        for key in dict.fromkeys(r.run for r in spec.rows):
            if not FOLDER_NAME.match(key):
                raise ReproduceError(f"runs.{key}: a run key is a folder name (letters, digits, _ . -)")
            run = [] if cfg.runs[key] is None else cfg.runs[key]
            if isinstance(run, str) or not isinstance(run, (list, tuple, ListConfig)):
                raise ReproduceError(f"runs.{key}: expected a list of training overrides, got {run!r}")
            extra = [str(o) for o in run]
            if scene is None:
                place = [f"name=runs/{key}"]
            else:
                place = [f"data={spec.scene_data}", f"data.root={_quote(str(root / scene))}",
                         f"name=runs/7scenes-{scene}/{key}"]
            ovr = merge_overrides(user, extra, place, ["evaluate_at_end=true"])
            try:
                run_cfg = compose_run(ovr)
            except Exception as e:  # a composition error (unknown key or option), named with the run
                raise ReproduceError(f"run {key}{'' if scene is None else f' (scene {scene})'}: cannot compose "
                                     f"`python -m reloc.train {' '.join(ovr)}`: {e}") from e
            model = str(run_cfg.model.name)
            wanted = [r for r in spec.rows if r.run == key]
            for r in wanted:
                if (model == "dual_stream") != (r.stage in PIPELINE):
                    raise ReproduceError(
                        f"table={spec.name}: table.rows.{r.id}.stage={r.stage}, but run {key} is a {model} model "
                        f"(stages: {', '.join(PIPELINE) if model == 'dual_stream' else 'single'})"
                    )
            if model == "dual_stream":
                deepest = max(PIPELINE.index(r.stage) for r in wanted)
                stages = list(stage_chain(PIPELINE[deepest]))
            else:
                stages = ["single"]
            plans.append(RunPlan(key=key, scene=scene, overrides=ovr, cfg=run_cfg, stages=stages))
    return plans

# ------------------------------------------------------------------------------ reuse


def _stage_state(plan: RunPlan, stage: str, previous: str | None) -> tuple[str, str]:
    """``("train" | "reuse" | "differs", why)`` for one stage folder of ``plan``."""
    layout = plan.layout
    d = layout.stage_dir(stage)
    final, metrics, recorded = layout.final(stage), layout.metrics_json(stage), layout.config(stage)
    if not final.is_file() or not metrics.is_file():
        if layout.last(stage).is_file():
            return "train", f"{d} holds an interrupted run ({LAST}, no {FINAL}): resuming it"
        return "train", f"{d} has no {FINAL} and {METRICS_JSON} yet"
    if not recorded.is_file():
        return "differs", f"{d} has no {CONFIG}"
    try:
        trained = OmegaConf.to_container(OmegaConf.load(recorded), resolve=False)
    except (OSError, ValueError, yaml.YAMLError) as e:
        return "differs", f"{recorded} cannot be read ({type(e).__name__}: {e})"
    trained_w, now_w = weight_config(trained, stage), weight_config(plan.cfg, stage)
    defaults = weight_config(plan.defaults, stage) if set(now_w) - set(trained_w) else None
    diff = config_differences(trained_w, now_w, defaults)
    if diff:
        shown = "; ".join(diff[:_MAX_LISTED]) + (f"; and {len(diff) - _MAX_LISTED} more" if len(diff) > _MAX_LISTED else "")
        return "differs", f"{d} was trained with a different configuration ({shown})"
    if previous is not None:
        prev = plan.layout.final(previous)
        if prev.is_file() and prev.stat().st_mtime > final.stat().st_mtime:
            return "differs", f"{d} started from an older {previous} checkpoint ({prev} was trained again after it)"
    return "reuse", f"{d} matches (reused)"


def check_plans(plans: Sequence[RunPlan], retrain: bool) -> None:
    """Decide per stage whether to reuse or train it; a finished stage whose config differs stops the command
    (before anything trains) unless ``retrain``. Sets ``plan.train``, ``plan.reasons`` and ``plan.blocked``."""
    blocked = []
    for plan in plans:
        plan.train, plan.reasons, plan.blocked = [], {}, {}
        for i, stage in enumerate(plan.stages):
            previous = plan.stages[i - 1] if i else None
            if plan.train:  # an earlier stage of the chain trains: this one starts from new weights
                plan.train.append(stage)
                plan.reasons[stage] = f"it starts from stage {previous}, trained in this invocation"
                continue
            state, why = _stage_state(plan, stage, previous)
            if state == "reuse":
                log.info("run %s: stage %s reused (%s)", plan.label, stage, plan.layout.final(stage))
                continue
            if state == "differs":
                plan.blocked[stage] = why
                blocked.append(f"run {plan.label}, stage {stage}: {why}")
            plan.train.append(stage)
            plan.reasons[stage] = why
    if blocked and not retrain:
        raise ReproduceError(
            "these finished stages would be replaced, so nothing was trained:\n  - " + "\n  - ".join(blocked)
            + "\nRerun with retrain=true to retrain them (their checkpoints are replaced; matching runs are still "
            "reused), or write the runs elsewhere with paths.output_root=..."
        )
    for plan in plans:
        for stage in plan.train:
            level = logging.WARNING if stage in plan.blocked else logging.INFO
            log.log(level, "run %s: training stage %s (%s)", plan.label, stage, plan.reasons[stage])

def train_plan(plan: RunPlan) -> None:
    """Train the stages of ``plan.train`` (each from the previous stage's ``final.ckpt`` in the run's folder)."""
    if not plan.train:
        return
    t0 = time.perf_counter()
    runner = Runner(plan.cfg)
    for stage in plan.train:
        runner.run_stage(stage, requested=True, init_from="auto")
    log.info("run %s: trained %s in %.1fs -> %s", plan.label, ", ".join(plan.train), time.perf_counter() - t0,
             plan.exp_dir)


def train_runs(cfg: DictConfig, overrides: Sequence[str], spec: TableSpec) -> list[RunPlan]:
    """The runs of ``spec`` (:func:`plan_runs`), each stage reused or trained (:func:`check_plans`, stopping before
    anything trains when a finished stage would be replaced without ``retrain=true``; :func:`train_plan`)."""
    plans = plan_runs(cfg, overrides, spec)
    check_plans(plans, retrain=bool(cfg.get("retrain", False)))
    for plan in plans:
        train_plan(plan)
    return plans
