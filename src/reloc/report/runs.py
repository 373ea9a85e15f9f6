"""Finished runs' evaluation folders: find them, load them, summarise them (what ``notebooks/analysis.ipynb`` uses).

An *evaluation folder* is what :func:`reloc.scoring.scorer.write_outputs` writes: ``metrics.json`` (per head and
condition the medians, means and threshold fractions; with Bayesian sampling the uncertainty metrics; for a
dual-stream network the activation statistics) and ``predictions.csv`` / ``predictions-<head>.csv`` (one row per
frame). Training writes one per stage (``outputs/<name>/<stage>/eval-test/``), ``python -m reloc.evaluate`` one
per call (``eval-test-bayes30/`` with ``bayesian.samples=30``)::

    from reloc.report import runs
    evals = runs.find_evaluations(["outputs/default", "outputs/posenet/single"])   # also globs, eval folders
    [e.label for e in evals]            # ['default/separate/eval-test', ..., 'posenet/single/eval-test']
    ev = runs.load_evaluation(evals[-1])          # metrics.json + every head's predictions as numpy arrays
    ev.metrics["heads"]["fused"]["night"]["median_position_m"]
    ev.predictions["fused"]["position_error_m"]   # (N,) float64, reloc.scoring.predictions.load_predictions
    print(runs.summary_markdown(runs.summary_rows(evals)))   # run | stage | head | condition | medians | fractions

Nothing is recomputed from the network: every number comes from the files (the rejection curve of
:func:`rejection_curve` re-sorts the per-frame uncertainties of ``predictions*.csv`` exactly as
:func:`reloc.scoring.metrics.uncertainty_metrics` does, so it agrees with ``metrics.json`` where both exist).

A folder without evaluation outputs, a ``metrics.json`` that is not an evaluation's (unreadable JSON, a training
stage's ``metrics.json``, missing keys) and a missing or malformed ``predictions*.csv`` raise :class:`RunsError`
(or ``FileNotFoundError`` for a path that does not exist) naming the file and what was expected.

Command line (the notebook runner uses nbclient and ipykernel, the ``dev`` extras)::

    python -m reloc.report.runs outputs/default                    # list the evaluations and print the summary
    python -m reloc.report.runs --execute --out analysis-executed.ipynb outputs/default
    python -m reloc.report.runs --execute my-analysis.ipynb --out my-analysis-executed.ipynb outputs/default

``--execute`` without a path runs the analysis notebook that comes with reloc
(:data:`reloc.common.paths.ANALYSIS_NOTEBOOK`, the checkout's ``notebooks/analysis.ipynb``). The notebook runs in a
fresh kernel of this Python (it reads the runs from ``$RELOC_RUNS``, which the paths given here set) with the
current folder as its working directory, and the executed copy is written atomically; a failing cell still
writes it (with the traceback) and exits with status 1.
"""

from __future__ import annotations

import argparse
import glob
import json
import logging
import math
import os
import sys
import tempfile
from collections import Counter
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from reloc.common.atomic import atomic_open
from reloc.experiment.layout import EVAL_PREFIX, METRICS_JSON, eval_folder_name
from reloc.experiment.registry import FINAL_ORDER, STAGE_NAMES
from reloc.models.regressors import head_label
from reloc.report.evaluation import table_rows
from reloc.scoring.metrics import KEEP_FRACTIONS
from reloc.common.errors import THRESHOLDS
from reloc.common.paths import ANALYSIS_NOTEBOOK
from reloc.report.figures import pyplot, save_figure
from reloc.scoring.predictions import load_predictions, refined_view
from reloc.report.tables import markdown_table, order_conditions

log = logging.getLogger(__name__)

__all__ = [
    "RUNS_ENV",
    "RunsError",
    "EvaluationFolder",
    "Evaluation",
    "default_output_root",
    "runs_from_env",
    "find_evaluations",
    "read_metrics",
    "load_evaluation",
    "summary_rows",
    "summary_markdown",
    "paper_rows",
    "improvement_args",
    "uncertainty_markdown",
    "cumulative_runs",
    "condition_runs",
    "pick_focus",
    "rejection_curve",
    "uncertainty_figure",
    "activation_conditions",
    "execute_notebook",
    "main",
]

#: the environment variable the notebook reads its runs from (``os.pathsep``-separated paths or globs)
RUNS_ENV = "RELOC_RUNS"
#: what an evaluation folder holds (for error messages)
EXPECTED = f"{METRICS_JSON} and predictions*.csv (an {EVAL_PREFIX}-* folder written by reloc.train or reloc.evaluate)"
_SUMMARY_KEYS = ("median_position_m", "median_orientation_deg")
_NEEDS_NBCLIENT = ("executing a notebook needs nbclient, nbformat and ipykernel: pip install 'reloc[dev]' "
                   "(or nbclient nbformat ipykernel)")
_FRACTION_KEYS = tuple(f"within_{m:g}m_{d:g}deg" for m, d in THRESHOLDS)


class RunsError(ValueError):
    """A folder or file is not the evaluation output it was expected to be."""


# ------------------------------------------------------------------------------- records


@dataclass
class EvaluationFolder:
    """One evaluation folder found by :func:`find_evaluations` (its ``metrics.json`` already checked)."""

    folder: Path  # the evaluation folder (absolute)
    label: str  # "<run>/<stage>/<folder name>", longer when that is not unique among the found ones
    run: str  # the experiment name (metrics.json's ``name``, else the folder two levels up)
    stage: str  # separate | finetune_fc | finetune_all | single
    split: str  # test | val | train
    samples: int  # 0: deterministic; N > 1: Bayesian sampling with N crops per frame
    heads: tuple[str, ...]  # heads in metrics.json order (color, depth, fused | pose)
    primary_head: str  # the head of predictions.csv
    metrics_path: Path
    predictions: dict[str, Path]  # head -> predictions-<head>.csv (predictions.csv for the primary if alone)

    @property
    def bayesian(self) -> bool:
        return self.samples > 1


@dataclass
class Evaluation:
    """An evaluation folder's contents (:func:`load_evaluation`)."""

    info: EvaluationFolder
    metrics: dict[str, Any]  # metrics.json as written by reloc.scoring.scorer
    predictions: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)  # head -> load_predictions columns

    @property
    def label(self) -> str:
        return self.info.label

    def errors(self, head: str | None = None, condition: str | None = None) -> dict[str, np.ndarray]:
        """``{"position_error_m", "orientation_error_deg"}`` of ``head`` (default primary), optionally one condition."""
        cols = self.head(head)
        sel = slice(None) if condition is None else cols["condition"] == condition
        return {k: cols[k][sel] for k in ("position_error_m", "orientation_error_deg")}

    def head(self, head: str | None = None) -> dict[str, np.ndarray]:
        """The prediction columns of ``head`` (default: the primary head); ``RunsError`` for an unknown head."""
        h = head or self.info.primary_head
        if h not in self.predictions:
            raise RunsError(f"{self.info.folder}: no predictions of head {h!r} (it has {', '.join(self.predictions)})")
        return self.predictions[h]


# ------------------------------------------------------------------------------- finding


def default_output_root(cwd: str | Path | None = None) -> Path:
    """``outputs/`` of the current folder if it exists, else of its parent.

    Training writes to ``outputs/`` of the folder it ran in; Jupyter runs a notebook in its own folder
    (``notebooks/`` of the checkout), so the parent's ``outputs/`` is the second guess. When neither exists the
    current folder's is returned (so the error names it).
    """
    here = Path(cwd) if cwd is not None else Path.cwd()
    candidates = [here / "outputs", here.parent / "outputs"]
    return next((c for c in candidates if c.is_dir()), candidates[0])


def runs_from_env(env: Mapping[str, str] | None = None, cwd: str | Path | None = None) -> list[str]:
    """The run paths of ``$RELOC_RUNS`` (``os.pathsep``-separated; blanks dropped), else :func:`default_output_root`."""
    value = (os.environ if env is None else env).get(RUNS_ENV, "")
    paths = [p.strip() for p in value.split(os.pathsep) if p.strip()]
    return paths or [str(default_output_root(cwd))]


def _is_glob(s: str) -> bool:
    return any(ch in s for ch in "*?[")


def _stage_rank(stage: str) -> int:
    """Listing order: the registry's stage order (the pipeline's, then the PoseNet's); anything else after it."""
    return STAGE_NAMES.index(stage) if stage in STAGE_NAMES else len(STAGE_NAMES)


def read_metrics(path: str | Path) -> dict[str, Any]:
    """An evaluation's ``metrics.json``, checked; :class:`RunsError` naming the file and what is wrong otherwise."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: no such file; an evaluation folder holds {EXPECTED}") from None
    except (OSError, UnicodeDecodeError) as e:
        raise RunsError(f"{path}: cannot be read ({e})") from None
    try:
        m = json.loads(text)
    except json.JSONDecodeError as e:
        raise RunsError(
            f"{path}: not valid JSON ({e.msg} at line {e.lineno}, column {e.colno}); expected the {METRICS_JSON} "
            "that reloc.scoring.scorer writes (a half-written or hand-edited file?)"
        ) from None
    if not isinstance(m, dict) or not isinstance(m.get("heads"), dict) or not m["heads"]:
        hint = ""
        if isinstance(m, dict) and "test" in m and "stage" in m:
            hint = (f" It is a training stage's {METRICS_JSON}; that stage's evaluation folder is "
                    f"{path.parent / eval_folder_name('test')}.")
        raise RunsError(
            f"{path}: not an evaluation's {METRICS_JSON}: expected a JSON object with 'heads' "
            "({head: {condition: {median_position_m, ...}}}) and 'primary_head', as reloc.scoring.scorer writes."
            f"{hint}"
        )
    for h, per_cond in m["heads"].items():
        if not isinstance(per_cond, dict) or "all" not in per_cond:
            raise RunsError(f"{path}: heads.{h}: expected a mapping condition -> summary with an 'all' entry")
        for c, s in per_cond.items():
            for key in ("n", *_SUMMARY_KEYS):
                v = s.get(key) if isinstance(s, dict) else None
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                    raise RunsError(f"{path}: heads.{h}.{c}.{key}: expected a finite number, got {v!r}")
    primary = m.get("primary_head")
    if primary not in m["heads"]:
        raise RunsError(f"{path}: primary_head {primary!r} is not one of its heads ({', '.join(m['heads'])})")
    samples = m.get("samples", 0)
    if isinstance(samples, bool) or not isinstance(samples, int) or samples < 0:
        raise RunsError(f"{path}: samples: expected an integer >= 0, got {samples!r}")
    return m


def _prediction_files(folder: Path, metrics: dict) -> dict[str, Path]:
    """head -> CSV for the heads of ``metrics`` whose file exists."""
    per_head = ((metrics.get("files") or {}).get("per_head") or {}) if isinstance(metrics.get("files"), dict) else {}
    # a refined head's rows are its network head's file, in the refined_* columns (reloc.scoring.predictions)
    candidates = {h: folder / per_head.get(h.partition("/")[0], f"predictions-{h.partition('/')[0]}.csv")
                  for h in metrics["heads"]}
    out = {h: path for h, path in candidates.items() if path.is_file()}
    primary = metrics["primary_head"]
    if primary not in out and (folder / "predictions.csv").is_file():
        out[primary] = folder / "predictions.csv"
    return out


def _has_outputs(folder: Path) -> bool:
    return (folder / METRICS_JSON).is_file() and any(folder.glob("predictions*.csv"))


def _record(folder: Path) -> EvaluationFolder:
    metrics_path = folder / METRICS_JSON
    m = read_metrics(metrics_path)
    preds = _prediction_files(folder, m)
    if not preds:
        raise RunsError(f"{folder}: {METRICS_JSON} but no predictions-<head>.csv for its heads "
                        f"({', '.join(m['heads'])})")
    stage = str(m.get("stage") or folder.parent.name)
    run = str(m.get("name") or (folder.parent.parent.name if folder.parent.name == stage else folder.parent.name))
    split = str(m.get("split") or (folder.name.split("-")[1] if folder.name.startswith(f"{EVAL_PREFIX}-") else "test"))
    return EvaluationFolder(
        folder=folder, label=f"{run}/{stage}/{folder.name}", run=run, stage=stage, split=split,
        samples=int(m.get("samples", 0)), heads=tuple(m["heads"]), primary_head=str(m["primary_head"]),
        metrics_path=metrics_path, predictions=preds,
    )


def _search(root: Path) -> list[Path]:
    """Evaluation folders at or below ``root`` (hidden folders, e.g. Hydra's ``.hydra``, skipped)."""
    if _has_outputs(root):
        return [root]
    found = []
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
        if METRICS_JSON in filenames and any(f.startswith("predictions") and f.endswith(".csv") for f in filenames):
            found.append(Path(dirpath))
    return found


def _unique_labels(records: list[EvaluationFolder]) -> None:
    """Lengthen duplicate labels with the folders' ancestors until every label is unique."""
    for depth in range(1, 64):
        counts = Counter(r.label for r in records)
        dupes = [r for r in records if counts[r.label] > 1]
        if not dupes:
            return
        for r in dupes:
            above = r.folder.parts[1:-3]  # the folders above <run>/<stage>/<eval>, without the root
            r.label = "/".join([*above[max(0, len(above) - depth):], r.run, r.stage, r.folder.name])
            if depth > len(above):
                r.label = str(r.folder)


def find_evaluations(paths: str | Path | Iterable[str | Path]) -> list[EvaluationFolder]:
    """The evaluation folders at or under ``paths`` (experiment folders, stage folders, evaluation folders,
    a ``metrics.json``, or glob patterns of any of these), each once, in the order given and within one path
    by run, stage (separate, finetune_fc, finetune_all, single) and folder name.

    A path that does not exist (or a pattern that matches nothing) raises ``FileNotFoundError``; one with no
    evaluation outputs at or under it raises :class:`RunsError` saying what was expected.
    """
    if isinstance(paths, (str, Path)):
        paths = [paths]
    paths = [str(p) for p in paths]
    if not paths:
        raise RunsError(f"no run paths given (set {RUNS_ENV} or pass experiment / evaluation folders)")
    # the folders / files of each given path (a pattern's matches together, with the pattern)
    groups: list[tuple[str | None, list[Path]]] = []
    for p in paths:
        expanded = os.path.expanduser(p)
        if _is_glob(expanded):
            matches = sorted(glob.glob(expanded, recursive=True))
            if not matches:
                raise FileNotFoundError(f"{p}: the pattern matches no file or folder")
            groups.append((p, [Path(m) for m in matches]))
        else:
            if not os.path.exists(expanded):
                raise FileNotFoundError(
                    f"{p}: no such file or folder (expected an experiment, stage or evaluation folder)")
            groups.append((None, [Path(expanded)]))
    records: list[EvaluationFolder] = []
    seen: set[Path] = set()
    for pattern, roots in groups:
        found: list[EvaluationFolder] = []
        hits = 0
        for root in roots:
            root = root.resolve()
            if root.is_file():
                if pattern is not None and (root.name != METRICS_JSON or not _has_outputs(root.parent)):
                    continue  # a pattern's other matches (checkpoints, a stage's metrics.json, ...)
                if root.name != METRICS_JSON:
                    raise RunsError(f"{root}: expected a folder or an evaluation's {METRICS_JSON}, not a "
                                    f"{root.suffix or 'plain'} file")
                root = root.parent
                if not _has_outputs(root):
                    raise RunsError(
                        f"{root}: has {METRICS_JSON} but no predictions*.csv; an evaluation folder holds {EXPECTED}")
            folders = _search(root)
            if not folders and pattern is None:
                raise RunsError(
                    f"{root}: no evaluation outputs in or under it: expected {EXPECTED}, or an experiment / stage "
                    "folder containing such folders"
                )
            hits += len(folders)
            for f in folders:
                if f not in seen:
                    seen.add(f)
                    found.append(_record(f))
        if pattern is not None and not hits:
            raise RunsError(
                f"{pattern}: none of its {len(roots)} matches holds evaluation outputs (expected {EXPECTED})")
        found.sort(key=lambda r: (r.run, _stage_rank(r.stage), r.stage, r.folder.name, str(r.folder)))
        records += found
    _unique_labels(records)
    return records


# ------------------------------------------------------------------------------- loading


def load_evaluation(folder: str | Path | EvaluationFolder) -> Evaluation:
    """``metrics.json`` and every head's predictions (:func:`reloc.scoring.predictions.load_predictions`) of a folder.

    ``folder`` is an :class:`EvaluationFolder` or a path to an evaluation folder. Each head's CSV must have
    one row per evaluated frame (``heads.<head>.all.n`` of ``metrics.json``).
    """
    if isinstance(folder, EvaluationFolder):
        info = folder
    else:
        path = Path(folder).expanduser().resolve()
        if not path.is_dir():
            raise FileNotFoundError(f"{folder}: no such evaluation folder (expected a folder holding {EXPECTED})")
        if not _has_outputs(path):
            raise RunsError(f"{path}: not an evaluation folder: expected {EXPECTED}")
        info = _record(path)
    metrics = read_metrics(info.metrics_path)
    predictions: dict[str, dict[str, np.ndarray]] = {}
    for h in metrics["heads"]:
        csv_path = info.predictions.get(h)
        if csv_path is None:
            raise RunsError(f"{info.folder}: {METRICS_JSON} lists head {h!r} but there is no predictions-{h}.csv")
        cols = load_predictions(csv_path)
        if h.endswith("/refined"):
            cols = refined_view(cols)
        n_rows, n_expected = len(cols["position_error_m"]), int(metrics["heads"][h]["all"]["n"])
        if n_rows != n_expected:
            raise RunsError(
                f"{csv_path}: {n_rows} frames, but {METRICS_JSON} (heads.{h}.all.n) says {n_expected}; the folder "
                "mixes the outputs of two evaluations"
            )
        predictions[h] = cols
    return Evaluation(info=info, metrics=metrics, predictions=predictions)


def _info(e: EvaluationFolder | Evaluation) -> EvaluationFolder:
    return e.info if isinstance(e, Evaluation) else e


def _metrics(e: EvaluationFolder | Evaluation) -> dict:
    return e.metrics if isinstance(e, Evaluation) else read_metrics(e.metrics_path)


# ------------------------------------------------------------------------------- tables


def summary_rows(evals: Iterable[EvaluationFolder | Evaluation]) -> list[dict[str, Any]]:
    """One dict per (evaluation, head, condition): ``label, run, stage, split, samples, head, condition, n``,
    the median and mean errors and the threshold fractions, straight from ``metrics.json``. Conditions are in
    table order (normal, fast, dynamic, night, others, all)."""
    rows = []
    for e in evals:
        info, m = _info(e), _metrics(e)
        for head, per_cond in m["heads"].items():
            for cond in order_conditions(per_cond):
                s = per_cond[cond]
                row = {"label": info.label, "run": info.run, "stage": info.stage, "split": info.split,
                       "samples": info.samples, "head": head, "condition": cond, "n": int(s["n"])}
                for key in ("median_position_m", "median_orientation_deg", "mean_position_m", "mean_orientation_deg",
                            *_FRACTION_KEYS):
                    row[key] = s.get(key)
                rows.append(row)
    return rows


def _cell(v: Any, fmt: str) -> str:
    return "—" if v is None else format(v, fmt)


def _percent(v: Any) -> str:
    return "—" if v is None else f"{100.0 * v:.1f} %"


def summary_markdown(rows: Sequence[Mapping[str, Any]], title: str | None = None) -> str:
    """:func:`summary_rows` as a Markdown table (errors with 3 decimals, fractions as percentages)."""
    if not rows:
        raise RunsError("no summary rows (no evaluations?)")
    header = ["Evaluation", "Head", "Condition", "Frames", "Median position (m)", "Median orientation (°)",
              *(f"≤ {m:g} m, {d:g}°" for m, d in THRESHOLDS)]
    body = []
    for r in rows:
        body.append([r["label"], head_label(r["head"]), r["condition"], str(r["n"]),
                     _cell(r["median_position_m"], ".3f"), _cell(r["median_orientation_deg"], ".2f"),
                     *(_percent(r.get(k)) for k in _FRACTION_KEYS)])
    return markdown_table(header, body, ["l", "l", "l", "r", "r", "r", "r", "r", "r"], title)


def paper_rows(evals: Iterable[EvaluationFolder | Evaluation], heads: Sequence[str] | None = None) -> list[dict]:
    """Rows for :func:`reloc.report.tables.paper_table` over several evaluations: each (evaluation, head) is one
    table line, its architecture and input named as :func:`reloc.report.evaluation.table_rows` does, prefixed with the
    evaluation's label, plus ``head``. ``heads`` keeps only those heads (default: all)."""
    rows = []
    for e in evals:
        info, m = _info(e), _metrics(e)
        for head in m["heads"]:
            if heads is not None and head not in heads:
                continue
            one = {**m, "heads": {head: m["heads"][head]}}
            for r in table_rows(one):
                rows.append({**r, "architecture": f"{info.label}: {r['architecture']}", "head": head})
    return rows


def improvement_args(evals: Sequence[Evaluation], focus: Evaluation) -> dict[str, Any] | None:
    """Arguments of :func:`reloc.report.tables.improvement_table` (Table IV) for ``focus``'s fused head over a
    baseline: a deterministic PoseNet evaluation among ``evals`` when there is one (the paper's baseline), else
    ``focus``'s own colour stream. ``None`` when ``focus`` has no fused head (stage one, a PoseNet)."""
    if "fused" not in focus.metrics["heads"]:
        return None
    posenet = [e for e in evals if "pose" in e.metrics["heads"] and not e.info.bayesian]
    base, head, name = (posenet[0], "pose", "PoseNet") if posenet else (focus, "color", "Colour stream")
    return {
        "baseline": base.metrics["heads"][head],
        "model": focus.metrics["heads"]["fused"],
        "baseline_name": name,
        "model_name": "Dual-stream",
        "title": f"Improvement of {focus.label} (fused) over {base.label} ({head_label(head)})",
    }


def uncertainty_markdown(ev: Evaluation) -> str:
    """A Bayesian evaluation's uncertainty metrics from ``metrics.json`` as Markdown: per head the correlation
    (Pearson, Spearman) of uncertainty with error, and the median errors of the most certain frames."""
    unc = ev.metrics.get("uncertainty") or {}
    if not unc:
        raise RunsError(f"{ev.info.metrics_path}: no 'uncertainty' entry (not a Bayesian evaluation)")
    header = ["Head", "Frames kept", "Median position (m), by position std",
              "Median orientation (°), by orientation std", "Spearman ρ position", "Spearman ρ orientation"]
    body = []

    def rho(u: dict, what: str) -> str:
        return _cell((u.get(what) or {}).get("spearman"), ".2f")

    for h, u in unc.items():
        if not u:
            continue
        s = ev.metrics["heads"][h]["all"]
        body.append([head_label(h), f"100 % ({s['n']})", f"{s['median_position_m']:.3f}",
                     f"{s['median_orientation_deg']:.2f}", rho(u, "position"), rho(u, "orientation")])
        for r in u.get("rejection") or []:
            body.append([head_label(h), f"{100 * r['keep']:g} % ({r['n']})",
                         f"{r['by_position_std']['median_position_m']:.3f}",
                         f"{r['by_orientation_std']['median_orientation_deg']:.2f}", "", ""])
    return markdown_table(header, body, ["l", "r", "r", "r", "r", "r"],
                          f"{ev.label}: {ev.info.samples} samples per frame")


# ------------------------------------------------------------------------------- figures' data


def cumulative_runs(evals: Iterable[Evaluation], head: str | None = None) -> dict[str, dict[str, np.ndarray]]:
    """``{legend: errors}`` for :func:`reloc.report.figures.cumulative_histogram`: one curve per evaluation (its
    primary head, or ``head`` where it has one), named ``<label> · <head label>``."""
    out = {}
    for e in evals:
        h = head if head in e.predictions else e.info.primary_head
        out[f"{e.label} · {head_label(h)}"] = e.errors(h)
    if not out:
        raise RunsError("no evaluations to plot")
    return out


def condition_runs(ev: Evaluation, head: str | None = None) -> dict[str, dict[str, np.ndarray]]:
    """``{condition: errors}`` of one head (default primary), conditions in table order (Fig. 7)."""
    cols = ev.head(head)
    return {c: ev.errors(head, c) for c in order_conditions(cols["condition"].tolist())}


def pick_focus(evals: Sequence[EvaluationFolder | Evaluation], label: str | None = None,
               bayesian: bool | None = False) -> EvaluationFolder | Evaluation:
    """The evaluation called ``label`` (a label or its unique ending), else the most trained deterministic one
    (the last stage of the pipeline; ``bayesian=None``: either kind, ``True``: Bayesian only)."""
    if not evals:
        raise RunsError("no evaluations")
    if label:
        hits = [e for e in evals if _info(e).label == label] or [e for e in evals if _info(e).label.endswith(label)]
        if len(hits) != 1:
            known = ", ".join(_info(e).label for e in evals)
            raise RunsError(f"focus {label!r}: {'no' if not hits else 'several'} evaluation(s) match; known: {known}")
        return hits[0]
    pool = [e for e in evals if bayesian is None or _info(e).bayesian == bayesian] or list(evals)
    trained = {s: len(FINAL_ORDER) - 1 - i for i, s in enumerate(FINAL_ORDER)}  # finetune_all 3, ..., single 0
    return max(pool, key=lambda e: (trained.get(_info(e).stage, -1), -pool.index(e)))


def rejection_curve(std: np.ndarray, error: np.ndarray, keep: Sequence[float] | None = None
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Median error of the most certain frames: for each fraction ``k`` of ``keep`` (default 10 %..100 % and
    :data:`reloc.scoring.metrics.KEEP_FRACTIONS`), the ``max(1, round(k·N))`` frames with the smallest ``std`` (stable
    order, as :func:`reloc.scoring.metrics.uncertainty_metrics`). Returns ``(keep, n_kept, median_error)``."""
    std, error = np.asarray(std, np.float64), np.asarray(error, np.float64)
    if std.shape != error.shape or std.ndim != 1 or std.size == 0:
        raise ValueError(
            f"std and error: expected two non-empty 1-D arrays of one length, got {std.shape} and {error.shape}")
    if keep is None:
        keep = np.unique(np.round(np.r_[np.linspace(0.1, 1.0, 19), KEEP_FRACTIONS], 10))[::-1]
    keep = np.asarray(keep, np.float64)
    if ((keep <= 0) | (keep > 1)).any():
        raise ValueError(f"keep fractions must be in (0, 1], got {keep.tolist()}")
    order = np.argsort(std, kind="mergesort")
    n = np.array([max(1, round(k * std.size)) for k in keep])
    return keep, n, np.array([float(np.median(error[order[:m]])) for m in n])


def uncertainty_figure(ev: Evaluation, out: str | Path, head: str | None = None, dpi: int = 110) -> Path:
    """The Bayesian model's uncertainty against its error (scatter, position and orientation) and the
    rejection curves (median error of the most certain frames vs the fraction kept; ``metrics.json``'s
    rejection points marked), as a PNG written atomically. Needs a Bayesian evaluation (``*_std`` columns)."""
    cols = ev.head(head)
    h = head or ev.info.primary_head
    if "position_std_m" not in cols or "orientation_std_deg" not in cols:
        raise RunsError(f"{ev.info.folder}: head {h!r} has no uncertainty columns (not a Bayesian evaluation)")
    plt = pyplot()
    unc = (ev.metrics.get("uncertainty") or {}).get(h) or {}
    panels = (("position", "position_std_m", "position_error_m", "m", "by_position_std", "median_position_m"),
              ("orientation", "orientation_std_deg", "orientation_error_deg", "°", "by_orientation_std",
               "median_orientation_deg"))
    fig, axes = plt.subplots(2, 2, figsize=(10.5, 8.0))
    for j, (what, std_key, err_key, unit, by, med_key) in enumerate(panels):
        std, err = cols[std_key], cols[err_key]
        ax = axes[0, j]
        for cond in order_conditions(cols["condition"].tolist()):
            sel = cols["condition"] == cond
            ax.scatter(std[sel], err[sel], s=10, alpha=0.7, linewidths=0, label=cond)
        rho = (unc.get(what) or {}).get("spearman")
        ax.set_title(f"{what.capitalize()}: Spearman ρ = {'n/a' if rho is None else f'{rho:.2f}'}", fontsize=10)
        ax.set_xlabel(f"{what.capitalize()} uncertainty (std, {unit})")
        ax.set_ylabel(f"{what.capitalize()} error ({unit})")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8, title="Condition")
        keep, _, med = rejection_curve(std, err)
        ax = axes[1, j]
        ax.plot(100 * keep, med, "-", lw=1.6, label="from predictions")
        points = [(r["keep"], r[by][med_key]) for r in unc.get("rejection") or []]
        if points:
            ax.plot([100 * k for k, _ in points], [v for _, v in points], "o", ms=6, mfc="none",
                    label=METRICS_JSON)
        ax.invert_xaxis()
        ax.set_xlabel(f"Frames kept, least uncertain first (%) — rejected by {what} std")
        ax.set_ylabel(f"Median {what} error ({unit})")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(f"{ev.label} · {head_label(h)} · {ev.info.samples} samples per frame", fontsize=11)
    fig.tight_layout()
    return save_figure(fig, out, dpi)


def activation_conditions(ev: EvaluationFolder | Evaluation, conditions: Sequence[str] = ("normal", "night")
                          ) -> dict[str, dict[str, float]]:
    """``metrics.json``'s activation statistics of ``conditions`` (Fig. 2: normal vs night) for
    :func:`reloc.report.figures.activation_bars`; every condition when none of them is present, ``{}`` when the
    evaluation has no activation statistics (a PoseNet)."""
    acts = {c: v for c, v in (_metrics(ev).get("activations") or {}).items() if c != "all"}
    chosen = {c: acts[c] for c in conditions if c in acts}
    return chosen or acts


# ------------------------------------------------------------------------------- notebook runner


def execute_notebook(notebook: str | Path, out: str | Path, runs: Sequence[str | Path] | None = None,
                     cwd: str | Path | None = None, timeout: int = 600, env: Mapping[str, str] | None = None) -> Path:
    """Execute ``notebook`` in a fresh ipykernel of this Python and write the executed copy to ``out`` atomically.

    ``runs`` sets ``$RELOC_RUNS`` for the kernel (absolute paths; default: the environment's). The kernel runs
    in ``cwd`` (default: the current folder); ``timeout`` bounds each cell (seconds). The kernel spec is written
    to a temporary folder for ``sys.executable``, so a user's other Jupyter kernels cannot be picked instead. A
    failing cell raises ``nbclient.exceptions.CellExecutionError`` after ``out`` is written with its traceback.
    """
    try:
        import nbformat
        from ipykernel.kernelspec import write_kernel_spec
        from jupyter_client.kernelspec import KernelSpecManager
        from jupyter_client.manager import AsyncKernelManager
        from nbclient import NotebookClient
    except ImportError as e:
        raise RunsError(f"{_NEEDS_NBCLIENT} ({e})") from None
    notebook, out = Path(notebook), Path(out)
    try:
        nb = nbformat.read(notebook, as_version=4)
    except FileNotFoundError:
        raise FileNotFoundError(f"{notebook}: no such notebook") from None
    except (ValueError, TypeError, AttributeError, KeyError, nbformat.ValidationError) as e:  # not a notebook
        raise RunsError(f"{notebook}: not a readable Jupyter notebook ({type(e).__name__}: {e})") from None
    kernel_env = dict(os.environ if env is None else env)
    if runs is not None:
        kernel_env[RUNS_ENV] = os.pathsep.join(str(Path(p).expanduser().resolve()) if not _is_glob(str(p)) else str(p)
                                               for p in runs)
    kernel_env.setdefault("MPLBACKEND", "Agg")
    workdir = Path(cwd) if cwd else Path.cwd()
    log.info("executing %s in %s (%s=%s)", notebook, workdir, RUNS_ENV, kernel_env.get(RUNS_ENV, "<unset>"))
    with tempfile.TemporaryDirectory(prefix="reloc-kernel-") as kdir:
        write_kernel_spec(Path(kdir) / "python3")
        km = AsyncKernelManager(kernel_name="python3", kernel_spec_manager=KernelSpecManager(kernel_dirs=[kdir]))
        client = NotebookClient(nb, km=km, timeout=timeout, kernel_name="python3",
                                resources={"metadata": {"path": str(workdir)}})
        try:
            client.execute(env=kernel_env)
        finally:
            with atomic_open(out, "w") as f:
                nbformat.write(nb, f)
    return out


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m reloc.report.runs",
        description="List and summarise finished runs' evaluation folders, or execute the analysis notebook on them.",
    )
    p.add_argument("paths", nargs="*", help=f"experiment / stage / evaluation folders or globs (default: ${RUNS_ENV}, "
                                            "else outputs/)")
    p.add_argument("--execute", type=Path, nargs="?", const=ANALYSIS_NOTEBOOK, metavar="NOTEBOOK",
                   help="execute this notebook on the runs (without a path, before another option: the analysis "
                        "notebook that comes with reloc)")
    p.add_argument("--out", type=Path, help="where the executed notebook goes (with --execute)")
    p.add_argument("--timeout", type=int, default=600, help="seconds each cell may take (default 600)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    paths = args.paths or runs_from_env()
    if args.execute is not None:
        if args.out is None:
            _parser().error("--execute needs --out EXECUTED.ipynb")
        find_evaluations(paths)  # a bad path fails here, before a kernel starts
        try:
            from nbclient.exceptions import CellExecutionError, CellTimeoutError, DeadKernelError
        except ImportError as e:
            raise RunsError(f"{_NEEDS_NBCLIENT} ({e})") from None
        try:
            out = execute_notebook(args.execute, args.out, runs=args.paths or None, timeout=args.timeout)
        except (CellExecutionError, CellTimeoutError, DeadKernelError) as e:
            print(f"running {args.execute} failed ({type(e).__name__}); the executed notebook with the traceback "
                  f"is {args.out}\n{e}", file=sys.stderr)
            return 1
        print(f"executed {args.execute} -> {out}")
        return 0
    evals = find_evaluations(paths)
    for e in evals:
        kind = f"Bayesian, {e.samples} samples" if e.bayesian else "deterministic"
        print(f"{e.label}: {e.split} split, {kind}, heads {', '.join(e.heads)} ({e.folder})")
    print()
    print(summary_markdown(summary_rows(evals)), end="")
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except (RunsError, FileNotFoundError) as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)
