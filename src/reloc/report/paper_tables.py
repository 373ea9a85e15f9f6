"""The paper's tables (``python -m reloc.reproduce``): a table's schema checked, its rows evaluated, written as Markdown, JSON and figures.

``python -m reloc.reproduce table=table4`` (any training override applies to every run; ``-m table=table1,table2``:
several tables, shared runs train once). A table (``conf/table/<table>.yaml``, :mod:`reloc.report.table_config`)
maps row ids to a run key, the stage and head whose test results fill the row, its labels and optionally
``bayesian: N`` (the same checkpoint evaluated with MC dropout over N random crops per frame into the stage's
``eval-test-bayes<N>/``, as ``python -m reloc.evaluate bayesian.samples=N`` does, reused while newer than
``final.ckpt``); ``conditions`` are the test conditions shown; ``improvement`` names a baseline and a model row;
``scenes`` (Table III) trains every run once per scene folder of ``sevenscenes_root`` and shows one line per scene.
The runs are planned, reused or trained by :mod:`reloc.experiment.reproduce`; a reused stage without test results is
evaluated with :func:`reloc.scoring.scorer.evaluate_stage`, the end-of-stage evaluation of training.

Outputs (atomically) in ``${paths.output_root}/tables/<table>/``: ``table.md`` (the table in the paper's layout, its
title and data, Table IV's improvement in percent, each row's checkpoint), ``table.json`` (the numbers, the run,
stage, head, checkpoint and config of every row, the improvements), ``cumulative.png`` (cumulative error histograms
of every row over the table's conditions) and, for several conditions, ``cumulative-<condition>.png`` (Fig. 7).
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from reloc.common.atomic import check_writable, write_json, write_text
from reloc.common.config import to_plain
from reloc.experiment.layout import METRICS_JSON
from reloc.experiment.registry import STAGE_HEADS
from reloc.experiment.reproduce import FOLDER_NAME, ReproduceError, Row, RunPlan, TableSpec, train_runs, training_overrides
from reloc.report.figures import cumulative_histogram
from reloc.report.table_config import TableConfig
from reloc.report.tables import (
    ORIENTATION_KEY,
    POSITION_KEY,
    condition_label,
    improvement_percent,
    improvement_table,
    order_conditions,
    paper_table,
    scene_label,
    scene_table,
)
from reloc.scoring.predictions import load_predictions, refined_view

log = logging.getLogger("reloc.reproduce")


def table_spec(cfg: DictConfig) -> TableSpec:
    """The ``table`` of ``cfg`` as a :class:`TableSpec`; ReproduceError naming the key when it is malformed."""
    t = cfg.get("table")
    if not isinstance(t, (DictConfig, Mapping)) or not t.get("name"):
        raise ReproduceError("table: no table selected; pick one with table=table1|table2|table3|table4|bayesian")
    where = f"table={t['name']}"
    try:  # the schema's keys and types (a composed table has them, but ``+table.x=...`` may add a key) and required keys
        t = OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(TableConfig), to_plain(OmegaConf.create(t))))
    except OmegaConfBaseException as e:
        raise ReproduceError(f"{where}: table.{e.full_key}: {str(e.msg).splitlines()[0]}") from None
    runs = cfg.get("runs") or {}
    rows = [Row(str(rid), **asdict(r)) for rid, r in t.rows.items()]
    if not rows:
        raise ReproduceError(f"{where}: table.rows is empty: map a row id to {{run, stage, head, architecture, input}}")
    for row in rows:
        key = f"{where}: table.rows.{row.id}"
        if row.bayesian < 0 or row.bayesian == 1:
            raise ReproduceError(f"{key}.bayesian={row.bayesian}: expected 0 (deterministic) or a number of samples >= 2 "
                                 "(the paper's Bayesian networks use 30)")
        if row.run not in runs:
            raise ReproduceError(f"{key}.run={row.run} is not a key of runs: (defined: {', '.join(runs) or 'none'})")
        if row.stage not in STAGE_HEADS:
            raise ReproduceError(f"{key}.stage={row.stage}: expected one of {', '.join(STAGE_HEADS)}")
        head, _, refined = row.head.partition("/")
        if head not in STAGE_HEADS[row.stage] or refined not in ("", "refined"):
            raise ReproduceError(f"{key}.head={row.head}: stage {row.stage} reports the heads "
                                 f"{', '.join(STAGE_HEADS[row.stage])} (each also as <head>/refined: its poses "
                                 "refined against the scene map)")
        if refined and row.bayesian:
            raise ReproduceError(f"{key}: head={row.head} with bayesian={row.bayesian}: a Bayesian evaluation is not "
                                 "refined; show the network head or bayesian: 0")
    if not t.conditions:
        raise ReproduceError(f"{where}: table.conditions is empty")
    if t.scenes is not None:
        bad = [s for s in t.scenes if not FOLDER_NAME.match(s)]
        if bad or not t.scenes:
            raise ReproduceError(f"{where}: table.scenes: {bad or 'an empty list'}: expected folder names")
        if len(t.conditions) != 1:
            raise ReproduceError(f"{where}: a table over scenes shows one condition; table.conditions={t.conditions}")
    improvement = None
    if t.improvement is not None:
        ids = [r.id for r in rows]
        for k in ("baseline", "model"):
            if getattr(t.improvement, k) not in ids:
                raise ReproduceError(f"{where}: table.improvement.{k}={getattr(t.improvement, k)} is not a row id "
                                     f"({', '.join(ids)})")
        improvement = (t.improvement.baseline, t.improvement.model)
    return TableSpec(name=t.name, title=t.title or t.name, conditions=list(t.conditions), rows=rows,
                     scenes=None if t.scenes is None else list(t.scenes), scene_data=t.scene_data,
                     improvement=improvement)


def _evaluate(plan: RunPlan, stage: str, out: Path, samples: int = 0) -> dict:
    """The end-of-stage evaluation of reloc.train of the stage's ``final.ckpt`` into ``out``; with ``samples`` > 1
    Bayesian, seeded with ``seed`` as ``python -m reloc.evaluate`` seeds it. Returns ``{head: {condition: ...}}``."""
    import lightning as L

    from reloc.experiment.checkpoints import load_module
    from reloc.models import pick_device
    from reloc.scoring.refinement import stage_refiner
    from reloc.scoring.scorer import evaluate_stage

    ckpt = plan.layout.final(stage)
    module = load_module(ckpt, plan.cfg)
    dm = instantiate(plan.cfg.data, _recursive_=False)
    device, precision = pick_device(plan.cfg.trainer.get("accelerator", "auto")), plan.cfg.trainer.get("precision")
    refiner = None
    if samples:
        L.seed_everything(int(plan.cfg.get("seed", 0)), verbose=False)  # the random crops
    else:  # the stage's map and thresholds, as its training made them (the <head>/refined rows)
        refiner = stage_refiner(plan.cfg.get("refine"), module, dm, ckpt.parent, device=device, precision=precision)
    return evaluate_stage(module, dm, out, checkpoint=ckpt, samples=samples, device=device, precision=precision,
                          refiner=refiner)


def _evaluate_reused(plan: RunPlan, stage: str) -> dict:
    """Evaluate a reused stage that has no test results (the end-of-stage evaluation of reloc.train)."""
    layout = plan.layout
    log.info("run %s: stage %s has no test results: evaluating %s", plan.label, stage, layout.final(stage))
    heads = _evaluate(plan, stage, layout.eval_dir(stage, "test"))
    result = json.loads(layout.metrics_json(stage).read_text())
    result["test"] = heads
    write_json(layout.metrics_json(stage), result)
    return result


def _bayesian_results(plan: RunPlan, stage: str, samples: int) -> tuple[dict, Path]:
    """``({head: {condition: summary}}, metrics.json)`` of the stage's Bayesian evaluation with ``samples``
    crops per frame: reused when its ``metrics.json`` is newer than ``final.ckpt`` and records the same
    checkpoint and samples, computed otherwise (seeded with ``seed``, like ``python -m reloc.evaluate``)."""
    from reloc.experiment.checkpoints import default_out_dir

    ckpt = plan.layout.final(stage)
    out = default_out_dir(ckpt, "test", samples)  # eval-test-bayes<N>/, where reloc.evaluate writes it
    metrics_file = out / METRICS_JSON
    if metrics_file.is_file() and metrics_file.stat().st_mtime >= ckpt.stat().st_mtime:
        old = json.loads(metrics_file.read_text())
        if old.get("samples") == samples and old.get("checkpoint") == str(ckpt) and "heads" in old:
            log.info("run %s: reusing the Bayesian evaluation %s", plan.label, out)
            return old["heads"], metrics_file
    log.info("run %s: Bayesian evaluation of stage %s, %d samples per frame -> %s", plan.label, stage, samples, out)
    return _evaluate(plan, stage, out, samples), metrics_file


# ------------------------------------------------------------------------------ the results


def _row_record(spec: TableSpec, row: Row, plan: RunPlan) -> dict:
    layout = plan.layout
    if row.bayesian:
        test, metrics_file = _bayesian_results(plan, row.stage, row.bayesian)
        predictions = metrics_file.parent / f"predictions-{row.head}.csv"
    else:
        metrics_file = layout.metrics_json(row.stage)
        metrics = json.loads(metrics_file.read_text())
        # a refined head's poses are its network head's file, in the refined_* columns (reloc.scoring.predictions)
        predictions = layout.eval_dir(row.stage, "test") / f"predictions-{row.head.partition('/')[0]}.csv"
        if "test" not in metrics or not predictions.is_file():
            metrics = _evaluate_reused(plan, row.stage)
        test = metrics["test"]
    if row.head not in test:
        hint = " (a refined head needs the run trained or evaluated with refine=gicp)" if "/" in row.head else ""
        raise ReproduceError(f"table={spec.name}, row {row.id}: {metrics_file} has no test results of head "
                             f"{row.head!r} (it has {', '.join(test)}){hint}")
    per = test[row.head]
    results = {c: dict(per[c]) for c in spec.conditions if c in per}
    missing = [c for c in spec.conditions if c not in per]
    if not results:
        raise ReproduceError(
            f"table={spec.name}, row {row.id}: the test split of run {plan.label} has no frames of condition(s) "
            f"{', '.join(spec.conditions)} ({metrics_file} has {', '.join(per)}); choose them with "
            "table.conditions=[...]"
        )
    if missing:
        log.warning("table %s, row %s: the test split of run %s has no %s frames (shown as —)",
                    spec.name, row.id, plan.label, ", ".join(missing))
    return {
        "id": row.id,
        "architecture": row.architecture,
        "input": row.input,
        "run": row.run,
        "scene": plan.scene,
        "stage": row.stage,
        "head": row.head,
        "bayesian_samples": row.bayesian,
        "experiment_dir": str(plan.exp_dir),
        "checkpoint": str(layout.final(row.stage)),
        "metrics_file": str(metrics_file),
        "predictions": str(predictions),
        "config": str(layout.config(row.stage)),
        "overrides": list(plan.overrides),
        "trained_now": row.stage in plan.train,
        "results": results,
    }


def _mean_errors(entries: Sequence[Mapping]) -> dict[str, float]:
    return {k: float(np.mean([e[k] for e in entries])) for k in (POSITION_KEY, ORIENTATION_KEY)}


def _curves(records: Sequence[dict], spec: TableSpec, conditions: Sequence[str] | None) -> dict[str, dict]:
    """``{legend: {"position_error_m", "orientation_error_deg"}}`` of every row, from its predictions CSV, for
    the frames of ``conditions`` (``None`` or containing ``all``: every frame)."""
    runs = {}
    for rec in records:
        p = load_predictions(rec["predictions"])
        if rec["head"].endswith("/refined"):
            p = refined_view(p)
        keep = np.ones(len(p["condition"]), dtype=bool)
        if conditions is not None and "all" not in conditions:
            keep = np.isin(p["condition"], list(conditions))
        if not keep.any():
            continue
        name = f"{rec['architecture']} ({rec['input']})" + (f" · {scene_label(rec['scene'])}" if rec["scene"] else "")
        if name in runs:  # two rows with the same labels keep a curve each
            name += f" [{rec['id']}]"
        runs[name] = {k: p[k][keep] for k in ("position_error_m", "orientation_error_deg")}
    return runs


def _relative(path: str, base: Path) -> str:
    try:
        return str(Path(path).relative_to(base))
    except ValueError:
        return path


def _data_line(spec: TableSpec, plans: Sequence[RunPlan], cfg: DictConfig, records: Sequence[dict]) -> str:
    """The sentence under the title: which data, which split, how many test frames."""
    if spec.scenes:
        where = f"Microsoft 7-Scenes (`sevenscenes_root={cfg.sevenscenes_root}`), the test split of each scene"
        counts = [(scene_label(r["scene"]), next(iter(r["results"].values()))["n"])
                  for r in records if r["id"] == spec.rows[0].id]
    else:
        data = plans[0].cfg.data
        if data.source == "rendered" and data.get("root") is None:
            where = f"the rendered benchmark (data.synth, seed {data.synth.seed}), test split"
        else:
            where = f"{data.source} data (`data.root={data.get('root')}`), test split"
        n = records[0]["results"]
        counts = [(condition_label(c), n[c]["n"]) for c in order_conditions(n)]
    frames = ", ".join(f"{name} {count}" for name, count in counts)
    return f"Median position / orientation error on {where}; test frames: {frames}."


def render_markdown(spec: TableSpec, records: Sequence[dict], improvement: dict | None, data_line: str,
                    user_overrides: Sequence[str], base: Path) -> str:
    """``table.md``: title, data, the table in the paper's layout, the improvement table, the checkpoints."""
    parts = [f"# {spec.title}", "", data_line,
             f"Training overrides (every run): `{' '.join(user_overrides)}`." if user_overrides
             else "Training settings: the defaults of `conf/train.yaml`.", ""]
    if spec.scenes:
        cond = spec.conditions[0]
        cells: dict[str, dict] = {}
        for rec in records:
            if cond in rec["results"]:
                cells.setdefault(rec["scene"], {})[f"{rec['architecture']} ({rec['input']})"] = rec["results"][cond]
        cells = {s: cells.get(s, {}) for s in spec.scenes}
        parts.append(scene_table(cells, [r.label for r in spec.rows]))
    else:
        rows = [{"architecture": rec["architecture"], "input": rec["input"], "condition": c, **e}
                for rec in records for c, e in rec["results"].items()]
        parts.append(paper_table(rows))
    if improvement is not None:
        b, m = spec.row(improvement["baseline"]), spec.row(improvement["model"])
        caption = (f"**Improvement of {m.architecture} ({m.input}) over {b.architecture} ({b.input})** "
                   "(100 × (baseline − model) / baseline; positive: smaller error)")
        parts += [caption, "",
                  improvement_table(improvement["baseline_errors"], improvement["model_errors"], b.architecture,
                                    m.architecture)]
    parts += ["Checkpoints:", ""]
    for rec in records:
        scene = f" · {scene_label(rec['scene'])}" if rec["scene"] else ""
        state = "trained now" if rec["trained_now"] else "reused"
        bayes = f", Bayesian: {rec['bayesian_samples']} samples per frame" if rec.get("bayesian_samples") else ""
        parts.append(f"- {rec['architecture']} ({rec['input']}){scene}: run `{rec['run']}`, stage `{rec['stage']}`, "
                     f"head `{rec['head']}`{bayes}: `{_relative(rec['checkpoint'], base)}` ({state})")
    return "\n".join(parts) + "\n"


def _improvement(spec: TableSpec, records: Sequence[dict]) -> dict | None:
    if spec.improvement is None:
        return None
    bid, mid = spec.improvement
    if spec.scenes:
        cond = spec.conditions[0]
        base = {scene_label(r["scene"]): r["results"][cond] for r in records if r["id"] == bid and cond in r["results"]}
        model = {scene_label(r["scene"]): r["results"][cond] for r in records if r["id"] == mid and cond in r["results"]}
        if len(base) == len(model) == len(spec.scenes):  # the mean over the scenes, as the table's last line
            base["Average"], model["Average"] = _mean_errors(list(base.values())), _mean_errors(list(model.values()))
    else:
        base = next(r for r in records if r["id"] == bid)["results"]
        model = next(r for r in records if r["id"] == mid)["results"]
    percent = {c: improvement_percent(base[c], model[c], f"improvement, {c}") for c in base if c in model}
    return {"baseline": bid, "model": mid, "percent": percent, "baseline_errors": base, "model_errors": model}


def _write_figures(spec: TableSpec, records: Sequence[dict], out_dir: Path) -> list[str]:
    figures = [("cumulative.png", spec.conditions, spec.title)]  # (file, conditions, title)
    present = order_conditions(c for r in records for c in r["results"])
    if len(present) > 1 and not spec.scenes:
        figures += [(f"cumulative-{c}.png", [c], f"{spec.title}: {condition_label(c)}") for c in present if c != "all"]
    written = []
    for name, conditions, title in figures:
        runs = _curves(records, spec, conditions)
        if runs:
            cumulative_histogram(runs, out_dir / name, title=title)
            written.append(name)
    return written


def reproduce(cfg: DictConfig, overrides: Sequence[str]) -> dict:
    """Train (or reuse) the runs of ``cfg.table`` and write its table; returns the ``table.json`` payload.

    ``cfg`` is the composed ``conf/reproduce.yaml``; ``overrides`` are the command line's overrides (the
    training ones among them are applied to every run).
    """
    torch.set_float32_matmul_precision("high")  # as reloc.train does
    spec = table_spec(cfg)
    base = Path(str(cfg.paths.output_root)).expanduser().resolve()
    out_dir = check_writable(base / "tables" / spec.name, "set paths.output_root=... to a writable folder")
    t0 = time.perf_counter()
    plans = train_runs(cfg, overrides, spec)
    by_run = {(p.key, p.scene): p for p in plans}
    scenes: list[str | None] = list(spec.scenes) if spec.scenes else [None]
    records = [_row_record(spec, row, by_run[row.run, scene]) for scene in scenes for row in spec.rows]
    improvement = _improvement(spec, records)
    user = training_overrides(overrides)
    md = render_markdown(spec, records, improvement, _data_line(spec, plans, cfg, records), user, base)
    write_text(out_dir / "table.md", md)
    figures = _write_figures(spec, records, out_dir)
    payload = {
        "table": spec.name,
        "title": spec.title,
        "conditions": spec.conditions,
        "scenes": spec.scenes,
        "training_overrides": user,
        "rows": records,
        "improvement": None if improvement is None else
        {k: improvement[k] for k in ("baseline", "model", "percent")},
        "files": ["table.md", "table.json", *figures],
    }
    if spec.scenes:
        cond = spec.conditions[0]
        payload["average"] = {}
        for row in spec.rows:
            entries = [r["results"][cond] for r in records if r["id"] == row.id and cond in r["results"]]
            if len(entries) == len(spec.scenes):
                payload["average"][row.id] = _mean_errors(entries)
    write_json(out_dir / "table.json", payload)
    trained = sum(len(p.train) for p in plans)
    print(f"\n{md}\n{spec.name}: {trained} stage(s) trained in {time.perf_counter() - t0:.1f}s, "
          f"{sum(len(p.stages) for p in plans) - trained} reused -> {out_dir}\n", flush=True)
    return payload
