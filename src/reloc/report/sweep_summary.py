"""Summary of a multirun sweep (``python -m reloc.summarize <multirun folder>``, the app :mod:`reloc.summarize`).

Reads every job folder of a sweep (``outputs/sweeps/<sweep>/<time>/<job>/``, any folder holding a Hydra
``.hydra/``): its overrides (``.hydra/overrides.yaml``), its ``status.json`` (:mod:`reloc.experiment.sweep`: ok with the
objective, failed with the error, running) and the final stage's ``metrics.json`` (validation medians, test
medians per head and condition). Writes, atomically, into the multirun folder (or ``--out``):

- ``summary.csv``: one row per job, ranked by the objective (lower is better; failed and unfinished jobs
  last): ``rank, job, status, objective, <swept parameters>, val/..., test/<head>/<condition>/median_*,
  stage, duration_s, error, overrides, folder``;
- ``summary.md``: the same as a Markdown table (swept parameters, objective, validation medians, test medians
  of the primary head(s) per condition), the failed/unfinished jobs with their error line, Optuna's result
  (``optimization_results.yaml``) when there is one, and the command that reproduces the best job;
- ``objective.png``: the objective against each swept parameter (one panel each; categories for
  categorical parameters, a log axis for log-spaced numeric ones), the best job marked.

It prints the table and the best configuration as a full ``python -m reloc.train ...`` command. A partial
sweep (jobs still running, jobs that died leaving missing or truncated files) is summarised with what is
there; a folder without jobs is an error, and so is one where no job has finished (the files are still
written, listing the failed/running jobs)::

    python -m reloc.summarize outputs/sweeps/lambda_optuna/2025-01-31_12-00-00
    python -m reloc.summarize outputs/sweeps/fusion/2025-01-31_12-00-00 --objective val/median_position_m=1
    python -m reloc.summarize outputs/sweeps/models --out /tmp/models-summary   # every sweep under a folder

``--objective METRIC=WEIGHT,...`` re-ranks with other weights of the final stage's validation metrics
(default: the objective each job computed with its ``objective.metrics``).

In code::

    from reloc.report.sweep_summary import summarize
    s = summarize("outputs/sweeps/fusion/2025-01-31_12-00-00")    # writes the three files, returns a Summary
    s.best.params, s.best.objective, s.best_command()
"""

from __future__ import annotations

import itertools
import json
import logging
import math
import os
import re
import shlex
import socket
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pandas as pd
import yaml

from reloc.common.atomic import write_text
from reloc.experiment.layout import METRICS_JSON
from reloc.experiment.objective import STATUS_FILE, Objective, ObjectiveError, read_status
from reloc.experiment.registry import HEADLINE_HEADS

log = logging.getLogger(__name__)

__all__ = ["Job", "Summary", "SummaryError", "find_jobs", "load_job", "objective_figure", "summarize"]

STATUS_ORDER = {"ok": 0, "running": 1, "failed": 2}
OPTUNA_RESULTS = "optimization_results.yaml"


class SummaryError(RuntimeError):
    """The folder holds no jobs, or none has finished."""


@dataclass
class Job:
    """One job folder of a sweep, as far as its files can be read."""

    folder: Path
    name: str
    overrides: list[str] = field(default_factory=list)
    status: str = "running"
    error: str = ""
    objective: float | None = None
    stage: str | None = None
    metrics: dict[str, float] = field(default_factory=dict)  # val/... and test/<head>/<condition>/median_*
    duration_s: float | None = None
    notes: list[str] = field(default_factory=list)
    #: ``--config-dir D --config-name N`` when the job's primary config is not conf/train.yaml (a sweeps/ file)
    config_args: list[str] = field(default_factory=list)

    @property
    def params(self) -> dict[str, str]:
        """``{key: value}`` of the overrides (``+stage=separate`` -> ``stage: separate``)."""
        out = {}
        for o in self.overrides:
            key, _, value = o.partition("=")
            out[key.lstrip("+~")] = value
        return out

    def command(self) -> str:
        """The ``python -m reloc.train`` command line with this job's overrides."""
        return " ".join(["python -m reloc.train", *map(shlex.quote, self.config_args),
                         *(shlex.quote(o) for o in self.overrides)])


@dataclass
class Summary:
    """What :func:`summarize` found and wrote."""

    folder: Path
    jobs: list[Job]
    swept: list[str]
    common: list[str]
    objective: str
    optuna: dict | None = None
    files: dict[str, Path] = field(default_factory=dict)

    @property
    def best(self) -> Job | None:
        ranked = [j for j in self.jobs if j.status == "ok" and j.objective is not None]
        return ranked[0] if ranked else None

    def best_command(self) -> str:
        return self.best.command() if self.best else ""

    def counts(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for j in self.jobs:
            out[j.status] = out.get(j.status, 0) + 1
        return out

    def counts_text(self) -> str:
        """``"2 ok, 1 failed"``: the jobs by status."""
        return ", ".join(f"{n} {k}" for k, n in self.counts().items())


# ---------------------------------------------------------------------------------- reading


def _natural(name: str) -> tuple:
    return tuple(int(t) if t.isdigit() else t for t in re.split(r"(\d+)", name))


def find_jobs(folder: str | Path) -> list[Path]:
    """The job folders under ``folder`` (every folder with a Hydra ``.hydra/``), in job order."""
    folder = Path(folder).expanduser()
    if not folder.is_dir():
        raise SummaryError(f"{folder} is not a folder (expected a multirun folder such as outputs/sweeps/<sweep>/<time>)")
    jobs = {p.parent for p in folder.rglob(".hydra") if p.is_dir() and not _single_run(p)}
    return sorted(jobs, key=lambda p: _natural(str(p.relative_to(folder))))


def _single_run(hydra_dir: Path) -> bool:
    """True for the ``.hydra/`` of a single run (``outputs/<name>/hydra/<time>/``), which is not a sweep's job."""
    try:
        text = (hydra_dir / "hydra.yaml").read_text(encoding="utf-8")
    except OSError:
        return False
    return re.search(r"^  mode: RUN\s*$", text, flags=re.MULTILINE) is not None


def _read_yaml(path: Path, notes: list[str]) -> Any:
    try:
        return yaml.safe_load(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        notes.append(f"no {path.name}")
    except (OSError, yaml.YAMLError) as e:
        notes.append(f"unreadable {path.name} ({type(e).__name__})")
    return None


def _read_json(path: Path, notes: list[str]) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        notes.append(f"no {path.name}")
    except (OSError, ValueError) as e:
        notes.append(f"unreadable {path.name} ({type(e).__name__})")
    return None


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OSError):
        return True
    return True


def _number(v: Any) -> float | None:
    if isinstance(v, bool):
        return None
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f


def _stage_metrics(data: Any, notes: list[str], name: str) -> dict[str, float]:
    """Flat ``val/...`` and ``test/<head>/<condition>/median_*`` of a stage's metrics.json."""
    out: dict[str, float] = {}
    if not isinstance(data, dict):
        if data is not None:
            notes.append(f"{name} is not a training stage's {METRICS_JSON}")
        return out
    for k, v in (data.get("val") or {}).items() if isinstance(data.get("val"), dict) else ():
        if (f := _number(v)) is not None:
            out[str(k)] = f
    test = data.get("test")
    if isinstance(test, dict):
        for head, conds in test.items():
            if not isinstance(conds, dict):
                continue
            for cond, s in conds.items():
                if not isinstance(s, dict):
                    continue
                for key in ("median_position_m", "median_orientation_deg"):
                    if (f := _number(s.get(key))) is not None:
                        out[f"test/{head}/{cond}/{key}"] = f
    return out


def _config_args(hydra_cfg) -> list[str]:
    """``--config-dir``/``--config-name`` of a job whose primary config was another than ``train``."""
    try:
        name = hydra_cfg["hydra"]["job"]["config_name"]
        sources = hydra_cfg["hydra"]["runtime"]["config_sources"]
    except (TypeError, KeyError):
        return []
    if not name or name == "train":
        return []
    extra = [s["path"] for s in sources if isinstance(s, dict) and s.get("provider") == "command-line"]
    return (["--config-dir", str(extra[0])] if extra else []) + ["--config-name", str(name)]


def load_job(folder: str | Path, objective: Objective | None = None) -> Job:
    """Read one job folder; never raises on missing or damaged files (they become notes)."""
    folder = Path(folder)
    job = Job(folder=folder, name=folder.name)
    overrides = _read_yaml(folder / ".hydra" / "overrides.yaml", job.notes)
    if isinstance(overrides, list):
        job.overrides = [str(o) for o in overrides]
    elif overrides is not None:
        job.notes.append("overrides.yaml is not a list")
    if (folder / ".hydra" / "hydra.yaml").is_file():
        job.config_args = _config_args(_read_yaml(folder / ".hydra" / "hydra.yaml", job.notes))
    status = read_status(folder)
    if status is None:
        job.status = "running"
        job.notes.append(f"no readable {STATUS_FILE}" if (folder / STATUS_FILE).exists() else f"no {STATUS_FILE} yet")
        return job
    state = str(status.get("status", "running"))
    job.status = state if state in STATUS_ORDER else "running"
    job.stage = status.get("stage")
    job.duration_s = _number(status.get("duration_s"))
    if job.status == "failed":
        job.error = str(status.get("error") or "failed (no error recorded)")
        return job
    if job.status == "running":
        pid, host = status.get("pid"), status.get("host")
        if isinstance(pid, int) and host == socket.gethostname() and not _pid_alive(pid):
            job.notes.append(f"process {pid} is gone: the job was interrupted")
        return job
    # ok: the final stage's metrics.json (val from status.json when that file is unreadable)
    metrics: dict[str, float] = {}
    if status.get("metrics_file"):
        path = Path(str(status["metrics_file"]))
        path = path if path.is_absolute() else folder / path
        metrics = _stage_metrics(_read_json(path, job.notes), job.notes, path.name)
    for k, v in (status.get("val") or {}).items() if isinstance(status.get("val"), dict) else ():
        if (f := _number(v)) is not None:
            metrics.setdefault(str(k), f)
    job.metrics = metrics
    if objective is None:
        job.objective = _number(status.get("objective"))
        if job.objective is None:
            job.notes.append(f"{STATUS_FILE} has no objective")
    else:
        try:
            job.objective = objective.value(metrics, where=f"job {job.name}")
        except ObjectiveError as e:
            job.notes.append(str(e))
    return job


# ---------------------------------------------------------------------------------- summary


def _swept(jobs: Sequence[Job]) -> tuple[list[str], list[str]]:
    """(keys whose value differs between jobs, overrides every job shares)."""
    keys: list[str] = []
    for j in jobs:
        for k in j.params:
            if k not in keys:
                keys.append(k)
    swept = [k for k in keys if len({j.params.get(k) for j in jobs}) > 1]
    common = [o for o in (jobs[0].overrides if jobs else []) if o.partition("=")[0].lstrip("+~") not in swept]
    return swept, common


def _sort_key(j: Job) -> tuple:
    obj = j.objective if j.objective is not None and math.isfinite(j.objective) else math.inf
    return (STATUS_ORDER.get(j.status, 1), obj, _natural(j.name))


def _metric_columns(jobs: Sequence[Job]) -> list[str]:
    names = {k for j in jobs for k in j.metrics}
    order = {"median_position_m": 0, "median_orientation_deg": 1}
    val = sorted((k for k in names if k.startswith("val/")),
                 key=lambda k: (k.count("/") > 1, k.rpartition("/")[0], order.get(k.rpartition("/")[2], 2), k))
    test = [k.split("/") for k in names if k.startswith("test/") and k.count("/") == 3]
    heads = list(dict.fromkeys(h for _, h, _, _ in sorted(test)))
    conds = _conditions(c for _, _, c, _ in test)
    cols = val
    for h in heads:
        for c in conds:
            for m in ("median_position_m", "median_orientation_deg"):
                if f"test/{h}/{c}/{m}" in names:
                    cols.append(f"test/{h}/{c}/{m}")
    return cols


def _conditions(conds) -> list[str]:
    """``all`` first, then the conditions in the paper's table order (reloc.report.tables)."""
    from reloc.report.tables import order_conditions

    ordered = order_conditions(conds)
    return (["all"] if "all" in ordered else []) + [c for c in ordered if c != "all"]


def _load_sweep_config(folder: Path) -> dict:
    for path in (folder / "multirun.yaml", *sorted(folder.glob("*/multirun.yaml"))):
        if path.is_file():
            try:
                data = yaml.safe_load(path.read_text(encoding="utf-8"))
            except (OSError, yaml.YAMLError):
                continue
            if isinstance(data, dict):
                return data
    return {}


def _log_params(sweep_cfg: dict) -> set[str]:
    params = ((sweep_cfg.get("hydra") or {}).get("sweeper") or {}).get("params") or {}
    return {str(k) for k, v in params.items() if isinstance(v, str) and re.search(r"tag\([^)]*\blog\b", v)}


def _fmt(v: float | None, digits: int = 4) -> str:
    if v is None:
        return ""
    return f"{v:.{digits}g}" if math.isfinite(v) else str(v)


def _short(text: str, n: int = 160) -> str:
    text = " ".join(str(text).split())
    return text if len(text) <= n else text[: n - 1] + "…"


def _md_escape(text: str) -> str:
    return str(text).replace("|", "\\|")


def _primary_heads(jobs: Sequence[Job]) -> list[str]:
    heads = {k.split("/")[1] for j in jobs for k in j.metrics if k.startswith("test/")}
    for choice in HEADLINE_HEADS:  # the first present of fused, pose, color + depth (summary.csv has every head)
        if any(h in heads for h in choice):
            return [h for h in choice if h in heads]
    return sorted(heads)


def _markdown(s: Summary, metric_cols: list[str]) -> str:
    counts = s.counts()
    lines = [f"# Sweep summary: {s.folder}", "",
             f"{len(s.jobs)} jobs: " + ", ".join(f"{n} {k}" for k, n in sorted(counts.items(), key=lambda x: STATUS_ORDER.get(x[0], 1))),
             "", f"Objective (lower is better): {s.objective}", ""]
    if s.common:
        lines += ["Overrides shared by every job: " + " ".join(f"`{o}`" for o in s.common), ""]
    heads = _primary_heads(s.jobs)
    conds = _conditions(k.split("/")[2] for j in s.jobs for k in j.metrics
                        if k.startswith("test/") and k.count("/") == 3 and k.split("/")[1] in heads)
    header = ["rank", "job", "status", *s.swept, "objective", "val position (m)", "val orientation (°)"]
    header += [f"test {h} {c}" for h in heads for c in conds]
    lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for rank, j in enumerate(s.jobs, 1):
        row = [str(rank) if j.status == "ok" else "", j.name, j.status, *(_md_escape(j.params.get(k, "")) for k in s.swept),
               _fmt(j.objective), _fmt(j.metrics.get("val/median_position_m")), _fmt(j.metrics.get("val/median_orientation_deg"))]
        for h in heads:
            for c in conds:
                p, o = j.metrics.get(f"test/{h}/{c}/median_position_m"), j.metrics.get(f"test/{h}/{c}/median_orientation_deg")
                row.append(f"{p:.3f} m / {o:.2f}°" if p is not None and o is not None else "")
        lines.append("| " + " | ".join(row) + " |")
    lines.append("")
    bad = [j for j in s.jobs if j.status != "ok" or j.notes]
    if bad:
        lines += ["## Failed, unfinished and incomplete jobs", ""]
        for j in bad:
            what = j.error or "; ".join(j.notes) or "no result yet"
            if j.error and j.notes:
                what += " (" + "; ".join(j.notes) + ")"
            lines.append(f"- job {j.name} ({j.status}): {_md_escape(_short(what, 400))} — `{j.folder}`")
        lines.append("")
    if s.optuna:
        lines += ["## Optuna (optimization_results.yaml)", ""]
        if "best_params" in s.optuna:
            params = " ".join(f"`{k}={v}`" for k, v in (s.optuna.get("best_params") or {}).items())
            lines.append(f"best value {_fmt(_number(s.optuna.get('best_value')), 6)} with {params}")
        else:
            lines.append("```\n" + yaml.safe_dump(s.optuna, sort_keys=False).strip() + "\n```")
        lines.append("")
    best = s.best
    lines += ["## Best configuration", ""]
    if best is None:
        lines.append("No job has finished yet.")
    else:
        lines += [f"job {best.name}, objective {_fmt(best.objective, 6)}; to train it again:", "",
                  "```bash", best.command(), "```"]
    lines.append("")
    return "\n".join(lines)


def _csv(s: Summary, metric_cols: list[str]) -> str:
    """``summary.csv``: one row per job, each cell as ``str`` writes it (object columns: pandas infers no types)."""
    rows = [[rank if j.status == "ok" else "", j.name, j.status, "" if j.objective is None else repr(j.objective),
             *(j.params.get(k, "") for k in s.swept),
             *("" if j.metrics.get(c) is None else repr(j.metrics[c]) for c in metric_cols),
             j.stage or "", "" if j.duration_s is None else j.duration_s, _short(j.error or "; ".join(j.notes), 1000),
             " ".join(j.overrides), str(j.folder)] for rank, j in enumerate(s.jobs, 1)]
    columns = ["rank", "job", "status", "objective", *s.swept, *metric_cols, "stage", "duration_s", "error",
               "overrides", "folder"]
    return pd.DataFrame(rows, columns=columns, dtype=object).to_csv(index=False, lineterminator="\n")


def _is_log_spaced(values: Sequence[float]) -> bool:
    """Positive values spanning a factor of 10 or more whose logs are more evenly spread than the values."""
    v = sorted(set(values))
    if len(v) < 2 or v[0] <= 0 or v[-1] / v[0] < 10:
        return False
    if len(v) == 2:
        return True
    def spread(d: list[float]) -> float:
        return (max(d) - min(d)) / (sum(d) / len(d))

    return spread([math.log(b / a) for a, b in itertools.pairwise(v)]) <= spread([b - a for a, b in itertools.pairwise(v)])


def objective_figure(s: Summary, log_params: set[str] = frozenset()):
    """The objective against each swept parameter (a matplotlib figure; ``None`` when no job has finished).

    One panel per parameter: numeric values on a linear axis, or a log axis for the parameters in
    ``log_params`` (``tag(log, ...)`` in the sweep's ``hydra.sweeper.params``) and for values spread
    evenly in log space; other values as categories in job order. Failed and unfinished jobs are grey
    crosses at the top, the best job red.
    """
    ok = [j for j in s.jobs if j.status == "ok" and j.objective is not None and math.isfinite(j.objective)]
    if not ok:
        return None
    import textwrap

    from reloc.report.figures import pyplot

    plt = pyplot()
    from matplotlib.ticker import FuncFormatter, NullFormatter

    params = s.swept or ["job"]
    in_order = sorted(s.jobs, key=lambda j: _natural(j.name))
    rest = [j for j in in_order if j not in ok]  # failed / unfinished: marked at the top of each panel
    ys = [j.objective for j in ok]
    top = max(ys) + 0.05 * ((max(ys) - min(ys)) or abs(max(ys)) or 1.0)
    fig, axes = plt.subplots(1, len(params), figsize=(4.2 * len(params), 3.8), squeeze=False)
    best = s.best

    def value(j: Job, key: str) -> str:
        return j.name if key == "job" else j.params.get(key, "")

    for ax, key in zip(axes[0], params):
        nums = [_number(value(j, key)) for j in in_order]
        numeric = key != "job" and all(n is not None for n in nums)
        if numeric:
            x = {j.name: _number(value(j, key)) for j in in_order}
            if key in log_params or _is_log_spaced([v for v in x.values() if v is not None]):
                ax.set_xscale("log")
                vals = sorted({v for v in x.values() if v is not None and v > 0})
                ax.xaxis.set_minor_formatter(NullFormatter())
                if vals and vals[-1] / vals[0] < 10:  # less than a decade: label the values themselves
                    ax.set_xticks(_spread_ticks(vals, min_gap=math.log10(vals[-1] / vals[0]) / 8))
                    ax.xaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:.3g}"))
        else:
            cats = list(dict.fromkeys(value(j, key) for j in in_order))
            x = {j.name: cats.index(value(j, key)) for j in in_order}
            ax.set_xticks(range(len(cats)))
            wide = max(len(c) for c in cats) > 8
            ax.set_xticklabels(cats, rotation=30 if wide else 0, ha="right" if wide else "center")
            ax.set_xlim(-0.5, len(cats) - 0.5)
        ax.scatter([x[j.name] for j in ok], ys, c=["tab:red" if j is best else "tab:blue" for j in ok], zorder=3,
                   label="finished (red: best)")
        if rest:
            ax.scatter([x[j.name] for j in rest], [top] * len(rest), marker="x", c="0.5", zorder=3,
                       label="failed / unfinished")
        ax.ticklabel_format(axis="y", useOffset=False, style="plain")
        ax.set_xlabel(key)
        ax.grid(True, alpha=0.3)
    axes[0][0].set_ylabel("objective (lower is better)")
    axes[0][0].legend(fontsize=7, loc="best")
    fig.suptitle("\n".join(textwrap.wrap(f"{s.folder.parent.name}/{s.folder.name}: {s.objective}", 60 * len(params))), fontsize=9)
    fig.tight_layout()
    return fig


def _spread_ticks(vals: list[float], min_gap: float, most: int = 6) -> list[float]:
    """At most ``most`` of the sorted positive ``vals`` as log-axis ticks, each at least ``min_gap`` decades from
    the one before, the first and the last kept (labels of close values would print over each other)."""
    keep = [vals[0]]
    for v in vals[1:]:
        if math.log10(v / keep[-1]) >= min_gap:
            keep.append(v)
    if keep[-1] != vals[-1]:
        keep[-1] = vals[-1]  # the last one replaces the one too close before it
    return keep[:: max(1, -(-len(keep) // most))] if len(keep) > most else keep


def _plot(s: Summary, out: Path, log_params: set[str]) -> Path | None:
    fig = objective_figure(s, log_params)
    if fig is None:
        return None
    from reloc.report.figures import save_figure

    return save_figure(fig, out, dpi=110)


def summarize(folder: str | Path, objective: Objective | str | None = None, out: str | Path | None = None) -> Summary:
    """Summarise the sweep in ``folder``: write ``summary.csv``, ``summary.md`` and ``objective.png`` (into ``out``).

    ``objective``: re-rank with these weights of the final stage's validation metrics (an
    :class:`reloc.experiment.objective.Objective` or its ``METRIC=WEIGHT,...`` text); default: the objective each job recorded.
    Raises :class:`SummaryError` when there is no job folder (nothing written); when no job has finished the
    files are written and the returned summary has ``best`` ``None``.
    """
    folder = Path(folder).expanduser().resolve()
    if isinstance(objective, str):
        objective = Objective.parse(objective)
    dirs = find_jobs(folder)
    if not dirs:
        raise SummaryError(f"no jobs under {folder}: a multirun folder holds one folder per job with a .hydra/ inside "
                           "(python -m reloc.train -m ... writes outputs/sweeps/<sweep>/<time>/<job>/)")
    jobs = sorted((load_job(d, objective) for d in dirs), key=_sort_key)
    if len({j.folder.parent for j in jobs}) > 1:  # several sweeps under one folder: tell the jobs apart
        for j in jobs:
            j.name = str(j.folder.relative_to(folder))
    if objective is not None:
        produced = {k for j in jobs for k in j.metrics if k.startswith("val/")}
        missing = [m for m in objective.terms if m not in produced]
        if missing and produced:
            raise ObjectiveError(f"--objective names {', '.join(missing)}, which no job produced; "
                                 f"they produced: {', '.join(sorted(produced))}")
        described = objective.describe()
    else:
        recorded = [st["objective_metrics"] for st in (read_status(j.folder) or {} for j in jobs)
                    if isinstance(st.get("objective_metrics"), dict) and st["objective_metrics"]]
        if not recorded:
            described = "as recorded in each job's status.json"
        elif all(r == recorded[0] for r in recorded):
            try:
                described = Objective.from_mapping(recorded[0]).describe()
            except ObjectiveError:
                described = str(recorded[0])
        else:
            described = "each job's own objective.metrics (they differ between jobs)"
    swept, common = _swept(jobs)
    optuna_notes: list[str] = []
    optuna = _read_yaml(folder / OPTUNA_RESULTS, optuna_notes) if (folder / OPTUNA_RESULTS).exists() else None
    summary = Summary(folder=folder, jobs=jobs, swept=swept, common=common, objective=described,
                      optuna=optuna if isinstance(optuna, dict) else None)
    out_dir = Path(out).expanduser() if out is not None else folder
    cols = _metric_columns(jobs)
    summary.files["csv"] = write_text(out_dir / "summary.csv", _csv(summary, cols))
    summary.files["md"] = write_text(out_dir / "summary.md", _markdown(summary, cols))
    png = _plot(summary, out_dir / "objective.png", _log_params(_load_sweep_config(folder)))
    if png is not None:
        summary.files["png"] = png
    else:
        (out_dir / "objective.png").unlink(missing_ok=True)  # an old figure would contradict the tables
    return summary


# -------------------------------------------------------------------------------------- CLI
