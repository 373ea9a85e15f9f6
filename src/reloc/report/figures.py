"""The paper's result figures as PNGs (matplotlib, Agg backend).

* :func:`cumulative_histogram` -- Figs. 5 and 7: cumulative fraction of frames against position error (m)
  and orientation error (degrees), one curve per run.
* :func:`trajectory_plot` -- Fig. 4: top-down view of the ground-truth test path (solid), the predicted
  positions (dots) and the training path (dashed).
* :func:`activation_bars` -- the Fig. 2 analysis: mean feature activations per feature set and condition.
* :func:`reloc.scoring.predictions.load_predictions` reads the evaluation's ``predictions.csv`` they draw.

Every file is written atomically (:func:`reloc.common.atomic.atomic_open`: a temporary file in the same folder, then
``os.replace``), so a reader never sees a half-written PNG.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from reloc.common.atomic import atomic_open

from reloc.report.tables import condition_label, format_orientation, format_position, order_conditions

__all__ = [
    "activation_bars",
    "choose_up_axis",
    "cumulative_curve",
    "cumulative_histogram",
    "trajectory_plot",
]

_AXES = "xyz"

# Fig. 4's colours: training red (dashed), ground truth blue (solid), predictions green (dots)
_TRAIN_COLOUR, _GT_COLOUR, _PRED_COLOUR = "tab:red", "tab:blue", "tab:green"


# ----------------------------------------------------------------------------------- writing


def pyplot():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, out: str | Path, dpi: int) -> Path:
    """Write ``fig`` to ``out`` as PNG atomically and close it."""
    plt = pyplot()
    out = Path(out)
    try:
        with atomic_open(out, "wb") as f:
            fig.savefig(f, format="png", dpi=dpi)
    finally:
        plt.close(fig)
    return out


# ----------------------------------------------------------------------------------- Figs. 5 / 7


def _array(values, what: str) -> np.ndarray:
    """``values`` as a float64 array (ValueError naming ``what`` when they are not numbers)."""
    try:
        return np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{what}: not an array of numbers ({e})") from None


def _errors(values, what: str) -> np.ndarray:
    """``values`` as a non-empty 1-D float array of finite, non-negative errors (ValueError otherwise)."""
    a = _array(values, what)
    if a.ndim != 1:
        raise ValueError(f"{what}: expected a 1-D array, got shape {a.shape}")
    if a.size == 0:
        raise ValueError(f"{what}: empty")
    if not np.isfinite(a).all():
        raise ValueError(f"{what}: {int((~np.isfinite(a)).sum())} non-finite values")
    if (a < 0).any():
        raise ValueError(f"{what}: negative errors")
    return a


def cumulative_curve(errors) -> tuple[np.ndarray, np.ndarray]:
    """The cumulative histogram of ``errors``: sorted errors ``x`` and the fraction of frames ``y`` with an
    error <= ``x`` (``[3, 1, 2]`` -> ``x = [1, 2, 3]``, ``y = [1/3, 2/3, 1]``)."""
    x = np.sort(_errors(errors, "errors"))
    y = np.arange(1, x.size + 1, dtype=np.float64) / x.size
    return x, y


def cumulative_histogram(
    runs: dict[str, dict[str, np.ndarray]],
    out: Path,
    title: str | None = None,
    clip_percentile: float | None = 99.0,
    dpi: int = 120,
) -> Path:
    """Figs. 5 / 7: cumulative fraction of frames vs position error (m) and vs orientation error (degrees).

    ``runs`` maps a legend name to ``{"position_error_m": (N,), "orientation_error_deg": (N,)}`` (one run,
    e.g. an architecture or a condition, per curve; N may differ between runs). The legend gives each run's
    median. Each panel's x axis ends at the largest ``clip_percentile`` percentile over the runs (``None``:
    at the largest error), so a few outliers do not squash the curves. Returns ``out``.
    """
    if not isinstance(runs, Mapping) or not runs:
        raise ValueError("cumulative_histogram needs a non-empty dict of runs")
    panels = (  # key, x label, how the tables write a value, panel title
        ("position_error_m", "Position error (m)", format_position, "(a) Position"),
        ("orientation_error_deg", "Orientation error (°)", format_orientation, "(b) Orientation"),
    )
    data: dict[str, list[np.ndarray]] = {}
    for name, run in runs.items():
        if not isinstance(run, Mapping):
            raise ValueError(f"run {name!r}: expected a dict of error arrays, got {type(run).__name__}")
        arrays = []
        for key, *_ in panels:
            if key not in run:
                raise ValueError(f"run {name!r}: missing key {key!r}")
            arrays.append(_errors(run[key], f"run {name!r}, {key!r}"))
        if arrays[0].size != arrays[1].size:
            raise ValueError(
                f"run {name!r}: {arrays[0].size} position errors but {arrays[1].size} orientation errors"
            )
        data[str(name)] = arrays
    if clip_percentile is not None and not 0 < clip_percentile <= 100:
        raise ValueError(f"clip_percentile must be in (0, 100], got {clip_percentile}")

    plt = pyplot()
    # the legend below the panels (one line per run), where it cannot hide the curves' low end
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.0 + 0.17 * len(data)))
    styles = ["-", "--", "-.", ":"]
    for k, (ax, (_, xlabel, fmt, panel_title)) in enumerate(zip(axes, panels)):
        curves = [cumulative_curve(arrays[k]) for arrays in data.values()]
        xmax = max(float(x[-1] if clip_percentile is None else np.percentile(x, clip_percentile)) for x, _ in curves)
        xmax = xmax * 1.02 if xmax > 0 else 1.0
        for i, (name, (x, y)) in enumerate(zip(data, curves)):
            label = f"{name} (median {fmt(float(np.median(x)))})"
            # from (0, 0), one step per frame, then flat at 1 to the right edge
            xs = np.r_[0.0, x, max(xmax, float(x[-1]))]
            ys = np.r_[0.0, y, 1.0]
            ax.plot(xs, ys, drawstyle="steps-post", lw=1.6, ls=styles[(i // 10) % len(styles)], label=label)
        ax.set_xlim(0.0, xmax)
        ax.set_ylim(0.0, 1.01)
        ax.set_xlabel(xlabel)
        ax.set_ylabel("Fraction of frames")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.16), fontsize=8, frameon=False)
        ax.set_title(panel_title, fontsize=10)
    if title:
        fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    return save_figure(fig, out, dpi)


# ----------------------------------------------------------------------------------- Fig. 4


def _positions(values, what: str) -> np.ndarray:
    a = _array(values, what)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{what}: expected shape (N, 3), got {a.shape}")
    if a.shape[0] == 0:
        raise ValueError(f"{what}: empty")
    if not np.isfinite(a).all():
        raise ValueError(f"{what}: non-finite positions")
    return a


def choose_up_axis(xyz: np.ndarray, up_axis: int | str = "auto") -> int:
    """The index (0, 1, 2) of the vertical axis: given as 0/1/2 or ``"x"``/``"y"``/``"z"``, or with ``"auto"``
    the axis along which the positions ``xyz`` (N, 3) vary least (smallest standard deviation).

    A hand-held or robot camera moves far more across a floor than up and down, so the least-varying axis is
    taken as the vertical one. Poses are camera-to-world, so the positions are in the dataset's world frame:
    the rendered benchmark's world has z up; 7-Scenes' world frame comes from its KinectFusion
    reconstruction and is not aligned to gravity by a documented convention, hence ``auto``. For a path that
    is nearly straight in plan (a corridor), the least-varying axis can be a horizontal one: pass the axis.
    """
    if isinstance(up_axis, str):
        key = up_axis.strip().lower()
        if key == "auto":
            return int(np.argmin(_positions(xyz, "positions").std(axis=0)))
        if key in _AXES and len(key) == 1:
            return _AXES.index(key)
    elif isinstance(up_axis, (int, np.integer)) and not isinstance(up_axis, bool) and 0 <= up_axis <= 2:
        return int(up_axis)
    raise ValueError(f"up_axis must be 0, 1, 2, 'x', 'y', 'z' or 'auto', got {up_axis!r}")


def _broken(xy: np.ndarray, labels) -> np.ndarray:
    """``xy`` (N, 2) with a NaN row wherever ``labels`` changes, so one line is drawn per sequence."""
    if labels is None:
        return xy
    labels = np.asarray(labels)
    if labels.shape != (xy.shape[0],):
        raise ValueError(f"sequence labels: expected shape ({xy.shape[0]},), got {labels.shape}")
    cuts = np.flatnonzero(labels[1:] != labels[:-1]) + 1
    return np.insert(xy, cuts, np.nan, axis=0)


def trajectory_plot(
    gt_xyz: np.ndarray,
    pred_xyz: np.ndarray,
    out: Path,
    train_xyz: np.ndarray | None = None,
    title: str | None = None,
    up_axis: int | str = "auto",
    error_lines: bool = False,
    sequence: np.ndarray | None = None,
    train_sequence: np.ndarray | None = None,
    dpi: int = 120,
) -> Path:
    """Fig. 4: top-down view of the test ground truth (solid line), the predictions (dots) and, given
    ``train_xyz``, the training path (dashed line); equal aspect, metres on both axes.

    ``gt_xyz`` and ``pred_xyz`` are (N, 3) camera positions (the translation of camera-to-world poses, as in
    7-Scenes), ``train_xyz`` (M, 3). The vertical axis ``up_axis`` (see :func:`choose_up_axis`; ``"auto"``
    decides on ``gt_xyz``) is dropped and the other two are drawn in index order (x before y before z) as
    horizontal and vertical. ``error_lines`` draws a thin line from each ground-truth position to its
    prediction. ``sequence`` / ``train_sequence`` (one label per position) break the path lines between
    sequences instead of joining the end of one to the start of the next. Returns ``out``.
    """
    gt = _positions(gt_xyz, "gt_xyz")
    pred = _positions(pred_xyz, "pred_xyz")
    if gt.shape != pred.shape:
        raise ValueError(f"gt_xyz has {gt.shape[0]} positions but pred_xyz has {pred.shape[0]}")
    train = None if train_xyz is None else _positions(train_xyz, "train_xyz")
    up = choose_up_axis(gt, up_axis)
    h, v = [i for i in range(3) if i != up]
    gt2, pred2 = gt[:, [h, v]], pred[:, [h, v]]

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7.5, 6.5))
    if train is not None:
        t = _broken(train[:, [h, v]], train_sequence)
        ax.plot(t[:, 0], t[:, 1], ls="--", lw=1.0, color=_TRAIN_COLOUR, alpha=0.8, label="training path", zorder=1)
    if error_lines:
        segs = np.stack([gt2, pred2], axis=1)  # (N, 2, 2)
        from matplotlib.collections import LineCollection

        ax.add_collection(LineCollection(segs, colors="0.55", linewidths=0.5, alpha=0.6, zorder=2,
                                         label="prediction error"))
    g = _broken(gt2, sequence)
    ax.plot(g[:, 0], g[:, 1], ls="-", lw=1.6, color=_GT_COLOUR, label="test ground truth", zorder=3)
    ax.scatter(pred2[:, 0], pred2[:, 1], s=7, color=_PRED_COLOUR, alpha=0.75, linewidths=0,
               label="predicted positions", zorder=4)
    ax.set_aspect("equal", adjustable="datalim")
    ax.autoscale_view()
    ax.set_xlabel(f"{_AXES[h]} (m)")
    ax.set_ylabel(f"{_AXES[v]} (m)")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=9, framealpha=0.85)
    ax.set_title(title if title else f"Top-down view ({_AXES[up]} axis dropped)", fontsize=11)
    fig.tight_layout()
    return save_figure(fig, out, dpi)


# ----------------------------------------------------------------------------------- Fig. 2


def activation_bars(
    stats: dict[str, dict[str, float]],
    out: Path,
    title: str | None = None,
    ylabel: str = "Mean activation",
    dpi: int = 120,
) -> Path:
    """The Fig. 2 analysis: mean activation of each feature set (a group of bars) under each condition (one
    bar per condition, coloured and in the legend), each bar labelled with its value.

    ``stats`` maps condition -> feature set -> value, e.g. ``{"normal": {"colour (concat)": 0.20,
    "depth (concat)": 0.10, "fused": 0.15}, "night": {...}}``. Conditions are ordered as
    :func:`reloc.report.tables.order_conditions`, feature sets by first appearance; a feature set missing
    under a condition leaves a gap. Returns ``out``.
    """
    if not isinstance(stats, Mapping) or not stats:
        raise ValueError("activation_bars needs a non-empty dict condition -> {feature set: value}")
    features: list[str] = []
    for cond, values in stats.items():
        if not isinstance(values, Mapping) or not values:
            raise ValueError(f"condition {cond!r}: expected a non-empty dict feature set -> value")
        for feat, val in values.items():
            if isinstance(val, bool) or not isinstance(val, (int, float, np.number)) or not math.isfinite(val):
                raise ValueError(f"condition {cond!r}, feature set {feat!r}: not a finite number ({val!r})")
            if feat not in features:
                features.append(feat)
    conditions = order_conditions(stats)
    values = [float(v) for vals in stats.values() for v in vals.values()]

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(max(6.0, 1.1 + 0.55 * len(features) * (len(conditions) + 0.8)), 4.5))
    width = 0.8 / len(conditions)
    xs = np.arange(len(features), dtype=np.float64)
    top = max(abs(v) for v in values) or 1.0
    for j, cond in enumerate(conditions):
        vals = np.array([float(stats[cond].get(f, np.nan)) for f in features])
        pos = xs - 0.4 + width * (j + 0.5)
        ok = np.isfinite(vals)
        bars = ax.bar(pos[ok], vals[ok], width * 0.92, label=condition_label(cond), zorder=2)
        ax.bar_label(bars, fmt="%.2f", fontsize=8, padding=2)
    ax.set_xticks(xs)
    ax.set_xticklabels(features)
    ax.set_ylabel(ylabel)
    ax.set_xlabel("Feature set")
    lo = min(0.0, *values)
    ax.set_ylim(lo * 1.15, max(0.0, top) * 1.18 if top > 0 else 1.0)
    ax.axhline(0.0, color="0.3", lw=0.8)
    ax.grid(True, axis="y", alpha=0.3, zorder=0)
    ax.legend(title="Condition", fontsize=9, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
    ax.set_title(title if title else "Mean feature activations", fontsize=11)
    fig.tight_layout()
    return save_figure(fig, out, dpi)
