"""Markdown tables in the format of the paper's Tables II-IV (median position / orientation errors).

:func:`paper_table` turns result rows into the paper's table::

    | Architecture          | Input     | Median position error | Median orientation error |
    |:----------------------|:----------|----------------------:|-------------------------:|
    | PoseNet               | RGB       |                0.55 m |                    5.13° |

When the rows hold more than one condition (Table IV: normal, fast movement, dynamic, night-time) there is
one row per (architecture, input) and a pair of columns (position, orientation) per condition, in the order
of :data:`CONDITION_ORDER`, then any other condition in order of first appearance, then ``all`` last.

:func:`improvement_table` gives Table IV's "improvement in percent" of a model over a baseline,
``100 * (baseline - model) / baseline`` (positive: the model's median error is smaller), computed from the
unrounded medians. :func:`write_table` writes a table atomically.

Values are shown with two decimals, as in the paper (``0.38 m``, ``16.70°``); a cell with no result is ``—``.
Bad input (a missing key, a value that is not a finite non-negative number) raises :class:`ValueError`
naming the row and the key.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Iterable, Mapping
from itertools import chain
from pathlib import Path

from reloc.common.atomic import write_text

__all__ = [
    "CONDITION_LABELS",
    "CONDITION_ORDER",
    "POSITION_KEY",
    "ORIENTATION_KEY",
    "condition_label",
    "format_orientation",
    "format_percent",
    "format_position",
    "improvement_table",
    "markdown_table",
    "order_conditions",
    "paper_table",
    "write_table",
]

POSITION_KEY = "median_position_m"
ORIENTATION_KEY = "median_orientation_deg"

#: the paper's challenging conditions (Table IV, Fig. 7), in table order; other conditions follow, ``all`` is last
CONDITION_ORDER = ("normal", "fast", "dynamic", "night")
#: how a condition is named in a table header (anything else is shown as given)
CONDITION_LABELS = {
    "normal": "Normal",
    "fast": "Fast movement",
    "dynamic": "Dynamic",
    "night": "Night-time",
    "all": "All",
}
MISSING = "—"


# ----------------------------------------------------------------------------------- helpers


def order_conditions(conditions: Iterable[str]) -> list[str]:
    """Distinct ``conditions`` in table order: normal, fast, dynamic, night, any others (first seen first), all."""
    seen = list(dict.fromkeys(conditions))

    def rank(c: str) -> tuple[int, int]:
        key = str(c).strip().lower()
        if key in CONDITION_ORDER:
            return (0, CONDITION_ORDER.index(key))
        if key == "all":
            return (2, 0)
        return (1, seen.index(c))

    return sorted(seen, key=rank)


def condition_label(condition: str) -> str:
    """The header name of ``condition`` (``night`` -> ``Night-time``; unknown names unchanged)."""
    return CONDITION_LABELS.get(str(condition).strip().lower(), str(condition))


def format_position(metres: float) -> str:
    """Metres to the centimetre as the paper writes them; below 0.1 m (refined poses) to the millimetre."""
    return f"{metres:.3f} m" if metres < 0.1 else f"{metres:.2f} m"


def format_orientation(degrees: float) -> str:
    return f"{degrees:.2f}°"


def format_percent(percent: float) -> str:
    return f"{percent:+.1f}%"


def _escape(cell: object) -> str:
    """A Markdown table cell: one line, ``|`` escaped."""
    return " ".join(str(cell).split()).replace("|", "\\|")


def markdown_table(header: list[str], rows: list[list[str]], align: list[str], title: str | None = None) -> str:
    """A padded Markdown table; ``align`` holds ``"l"`` or ``"r"`` per column; ``title`` a bold caption line."""
    if any(len(r) != len(header) for r in rows) or len(align) != len(header):
        raise ValueError("every row and the alignment need one entry per header column")
    header = [_escape(h) for h in header]
    rows = [[_escape(c) for c in r] for r in rows]
    widths = [max(3, len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(header)]

    def line(cells: list[str]) -> str:
        padded = [c.rjust(w) if a == "r" else c.ljust(w) for c, w, a in zip(cells, widths, align)]
        return "| " + " | ".join(padded) + " |"

    dashes = [(":" + "-" * (w + 1)) if a == "l" else ("-" * (w + 1) + ":") for w, a in zip(widths, align)]
    sep = "|" + "|".join(dashes) + "|"
    text = "\n".join([line(header), sep, *(line(r) for r in rows)]) + "\n"
    return f"**{_escape(title)}**\n\n{text}" if title else text


def _cells(errors: tuple[float, float] | None) -> list[str]:
    """A (position, orientation) pair as two table cells; ``—`` twice where there is no result."""
    return [MISSING, MISSING] if errors is None else [format_position(errors[0]), format_orientation(errors[1])]


def _number(value: object, where: str, key: str) -> float:
    """``value`` as a finite non-negative float, else ValueError naming ``where`` and ``key``."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ValueError(f"{where}: {key!r} must be a number, got {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise ValueError(f"{where}: {key!r} is not finite ({v})")
    if v < 0:
        raise ValueError(f"{where}: {key!r} is negative ({v}); errors are >= 0")
    return v


def _errors(entry: object, where: str) -> tuple[float, float]:
    if not isinstance(entry, Mapping):
        raise ValueError(f"{where}: expected a dict with {POSITION_KEY!r} and {ORIENTATION_KEY!r}, got {entry!r}")
    for key in (POSITION_KEY, ORIENTATION_KEY):
        if key not in entry:
            raise ValueError(f"{where}: missing key {key!r}")
    return _number(entry[POSITION_KEY], where, POSITION_KEY), _number(entry[ORIENTATION_KEY], where, ORIENTATION_KEY)


# ----------------------------------------------------------------------------------- tables


def paper_table(rows: list[dict], title: str | None = None) -> str:
    """The paper's results table (Tables II-IV) of ``rows`` as Markdown.

    Each row needs ``architecture``, ``input``, ``median_position_m`` and ``median_orientation_deg``;
    ``condition`` is optional (default ``"all"``); other keys are ignored. With a single condition the
    table has the columns Architecture | Input | Median position error | Median orientation error, one line
    per row in the given order. With several conditions there is one line per (architecture, input), in
    order of first appearance, and two columns per condition (``<Condition>: position``,
    ``<Condition>: orientation``) ordered as :func:`order_conditions`; a combination with no row is ``—``.
    Two rows with the same (architecture, input, condition) raise ValueError.
    """
    if isinstance(rows, Mapping) or not isinstance(rows, Iterable):
        raise ValueError(f"rows must be a list of dicts, got {type(rows).__name__}")
    rows = list(rows)
    if not rows:
        raise ValueError("paper_table needs at least one row")

    parsed = []  # (architecture, input, condition, position, orientation)
    for i, row in enumerate(rows):
        if not isinstance(row, Mapping):
            raise ValueError(f"row {i}: expected a dict, got {type(row).__name__}")
        name = f"row {i}"
        if "architecture" in row and "input" in row:
            name += f" ({row['architecture']}, {row['input']})"
        for key in ("architecture", "input"):
            if key not in row or row[key] is None:
                raise ValueError(f"{name}: missing key {key!r}")
        cond = row.get("condition", "all")
        if cond is None or str(cond).strip() == "":
            raise ValueError(f"{name}: empty 'condition'")
        pos, ori = _errors(row, name)
        parsed.append((str(row["architecture"]), str(row["input"]), str(cond), pos, ori))

    conditions = order_conditions(p[2] for p in parsed)
    cells: dict[tuple[str, str, str], tuple[float, float]] = {}
    for i, (arch, inp, cond, pos, ori) in enumerate(parsed):
        if (arch, inp, cond) in cells:
            raise ValueError(f"row {i} ({arch}, {inp}): a second row for condition {cond!r}")
        cells[arch, inp, cond] = (pos, ori)

    if len(conditions) == 1:
        header = ["Architecture", "Input", "Median position error", "Median orientation error"]
        body = [[a, n, *_cells((p, o))] for a, n, _, p, o in parsed]
        return markdown_table(header, body, ["l", "l", "r", "r"], title)

    header = ["Architecture", "Input"]
    for c in conditions:
        header += [f"{condition_label(c)}: position", f"{condition_label(c)}: orientation"]
    models = dict.fromkeys((arch, inp) for arch, inp, *_ in parsed)  # in order of first appearance
    body = [[arch, inp, *chain.from_iterable(_cells(cells.get((arch, inp, c))) for c in conditions)]
            for arch, inp in models]
    return markdown_table(header, body, ["l", "l"] + ["r"] * (2 * len(conditions)), title)


def _improvement(base: float, model: float) -> str:
    if base == 0:
        return MISSING  # undefined: the baseline is already perfect
    return format_percent(100.0 * (base - model) / base)


def improvement_table(
    baseline: dict[str, dict],
    model: dict[str, dict],
    baseline_name: str,
    model_name: str,
    title: str | None = None,
) -> str:
    """Table IV's improvement of ``model`` over ``baseline`` per condition, as Markdown.

    ``baseline`` and ``model`` map a condition to ``{"median_position_m", "median_orientation_deg"}``.
    Columns: Condition, then for position and for orientation the baseline's and the model's median and the
    improvement ``100 * (baseline - model) / baseline`` (``+27.8%``: the model's error is 27.8 % smaller;
    negative: worse), computed from the unrounded values. Conditions are ordered as :func:`order_conditions`;
    one present on only one side, or a zero baseline, gives ``—`` where a value is missing or undefined.
    """
    for side, d in (("baseline", baseline), ("model", model)):
        if not isinstance(d, Mapping):
            raise ValueError(f"{side} must map condition -> errors, got {type(d).__name__}")
    if not baseline and not model:
        raise ValueError("improvement_table needs at least one condition")
    base = {c: _errors(v, f"baseline {baseline_name!r}, condition {c!r}") for c, v in baseline.items()}
    mod = {c: _errors(v, f"model {model_name!r}, condition {c!r}") for c, v in model.items()}

    header = ["Condition"]
    for what in ("position", "orientation"):
        header += [f"{baseline_name} {what}", f"{model_name} {what}", f"{what.capitalize()} improvement"]
    body = []
    for c in order_conditions([*baseline, *model]):
        b, m = base.get(c), mod.get(c)
        line = [condition_label(c)]
        for k, (b_cell, m_cell) in enumerate(zip(_cells(b), _cells(m))):  # position, then orientation
            line += [b_cell, m_cell, MISSING if b is None or m is None else _improvement(b[k], m[k])]
        body.append(line)
    return markdown_table(header, body, ["l"] + ["r"] * 6, title)


def write_table(text: str, out: str | Path) -> Path:
    """Write a table (or any text) to ``out`` atomically (UTF-8); returns ``out``."""
    return write_text(out, text)


def improvement_percent(baseline: Mapping, model: Mapping, where: str = "improvement") -> dict[str, float | None]:
    """Table IV's improvement of ``model`` over ``baseline`` in percent, as numbers.

    ``baseline`` and ``model`` are ``{"median_position_m", "median_orientation_deg"}`` dicts (one condition);
    returns ``{"position": p, "orientation": o}`` with ``100 * (baseline - model) / baseline`` (the value
    :func:`improvement_table` shows, unrounded), ``None`` where the baseline is 0 (undefined).
    """
    base = _errors(baseline, f"{where}: baseline")
    mod = _errors(model, f"{where}: model")
    return {what: (None if b == 0 else 100.0 * (b - m) / b) for what, b, m in zip(("position", "orientation"), base, mod)}


def scene_label(scene: str) -> str:
    """A dataset's name in a table's first column: ``chess`` -> ``Chess`` (the rest unchanged)."""
    s = str(scene)
    return s[:1].upper() + s[1:]


def scene_table(
    cells: Mapping[str, Mapping[str, Mapping]],
    columns: list[str],
    title: str | None = None,
    average: bool = True,
) -> str:
    """Table III's layout as Markdown: one line per dataset (scene), one column per method.

    ``cells`` maps a scene to ``{column: {"median_position_m", "median_orientation_deg"}}``; ``columns`` gives
    the methods in column order (e.g. ``"PoseNet (RGB)"``). A cell reads ``0.52 m, 12.54°``; a missing one
    ``—``. With ``average`` a last line ``Average`` holds the mean over the scenes of each column's medians
    (as the paper's Table III), ``—`` for a column that lacks a scene. Scenes keep the order of ``cells``.
    """
    if not isinstance(cells, Mapping) or not cells:
        raise ValueError("scene_table needs a non-empty dict scene -> {column: errors}")
    if not columns:
        raise ValueError("scene_table needs at least one column")
    parsed: dict[str, dict[str, tuple[float, float]]] = {}
    for scene, row in cells.items():
        if not isinstance(row, Mapping):
            raise ValueError(f"scene {scene!r}: expected a dict column -> errors, got {type(row).__name__}")
        unknown = [c for c in row if c not in columns]
        if unknown:
            raise ValueError(f"scene {scene!r}: column(s) {unknown} are not among the columns {columns}")
        parsed[str(scene)] = {c: _errors(v, f"scene {scene!r}, column {c!r}") for c, v in row.items()}

    def cell(v: tuple[float, float] | None) -> str:
        return MISSING if v is None else ", ".join(_cells(v))

    body = [[scene_label(s), *(cell(row.get(c)) for c in columns)] for s, row in parsed.items()]
    if average:
        line = ["Average"]
        for c in columns:
            vals = [row[c] for row in parsed.values() if c in row]
            mean = None if len(vals) != len(parsed) else tuple(sum(v[k] for v in vals) / len(vals) for k in (0, 1))
            line.append(cell(mean))
        body.append(line)
    return markdown_table(["Dataset", *columns], body, ["l"] + ["r"] * len(columns), title)
