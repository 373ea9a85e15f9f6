"""The one text table of test results (:func:`summary_table`): ``reloc.train``'s (:func:`results_table`) and
``reloc.evaluate``'s (:func:`evaluation_table`)."""

from __future__ import annotations

from collections.abc import Sequence

from reloc.experiment.callbacks import describe_worse
from reloc.experiment.registry import STAGE_INFO, STAGE_TABLE
from reloc.models.regressors import HEAD_LABELS, head_label

__all__ = ["summary_table", "results_table", "evaluation_table"]


def summary_table(rows: Sequence[tuple[str, dict]], notes: Sequence[str] = ()) -> str:
    """``rows``: ``(label, {"all" | condition: summary})`` (:mod:`reloc.scoring.metrics`) as a text table: the median
    position / orientation error per condition (``all`` first), the share within 5 cm / 5°, for a refined head the
    share whose refinement was accepted (``flagged``); then the frame counts of the first row and ``notes``."""
    if not rows:
        return "(no test results)"
    width = max(26, *(len(label) for label, _ in rows))
    conds = ["all"] + [c for c in rows[0][1] if c != "all"]
    head = f"{'median error (m / deg)':<{width}}" + "".join(f"{c:>18}" for c in conds) + f"{'5cm/5°':>9}{'flagged':>9}"
    lines = [head, "-" * len(head)]
    for label, m in rows:
        cells = "".join(f"{m[c]['median_position_m']:>9.3f} {m[c]['median_orientation_deg']:>6.2f}°" if c in m
                        else f"{'-':>18}" for c in conds)
        recall = m["all"].get("recall_5cm_5deg")
        flagged = m["all"].get("refined_fraction")
        lines.append(f"{label:<{width}}{cells}{'-' if recall is None else f'{recall:.0%}':>9}"
                     f"{'' if flagged is None else f'{flagged:.0%}':>9}")
    n = {c: rows[0][1][c]["n"] for c in conds}
    lines.append("frames: " + ", ".join(f"{c} {n[c]}" for c in conds))
    return "\n".join([*lines, *notes])


def results_table(results: dict[str, dict]) -> str:
    """The per-condition test medians of the heads a training job trained (its ``{stage: result}``): each stage's
    headline heads named by the stage (``dual-stream (stage 2)``; the PoseNet by its label), the baseline."""
    rows = []
    for info in STAGE_TABLE:
        test = results.get(info.name, {}).get("test")
        if test is not None:
            for h in info.headline_heads:
                label = f"{HEAD_LABELS[h].removesuffix(' (fused)')} ({info.label})" if h != "pose" else info.label
                rows.append((label, test[h]))
                if f"{h}/refined" in test:  # the pose refined against the scene map (reloc.refine)
                    rows.append(("  refined", test[f"{h}/refined"]))
    if "baseline" in results and "test" in results["baseline"]:
        name = {"posenet_rgb": "PoseNet RGB"}.get(results["baseline"].get("baseline"), results["baseline"].get("baseline"))
        rows.append((f"{name}, same budget", results["baseline"]["test"]["pose"]))
        if "pose/refined" in results["baseline"]["test"]:
            rows.append(("  refined", results["baseline"]["test"]["pose/refined"]))
    notes = []
    for info in STAGE_TABLE:
        kept = results.get(info.name, {}).get("kept_start")
        if kept and kept["kept"]:
            notes.append(f"{info.label}: ended worse on validation than it started ({describe_worse(kept['worse_in'])}), "
                         f"so it keeps the {STAGE_INFO[kept['previous']].label} weights it started from")
    return summary_table(rows, notes)


def evaluation_table(metrics: dict) -> str:
    """An evaluation's ``metrics.json`` payload as the table: one row per head (:func:`head_label`), and with
    sampling the Spearman correlation of each head's uncertainty with its error."""
    notes = []
    for h, u in (metrics.get("uncertainty") or {}).items():
        if u:
            p, o = u["position"]["spearman"], u["orientation"]["spearman"]
            notes.append(f"{head_label(h)}: Spearman(uncertainty, error) position "
                         f"{'n/a' if p is None else f'{p:.2f}'}, orientation {'n/a' if o is None else f'{o:.2f}'}")
    return summary_table([(head_label(h), m) for h, m in metrics["heads"].items()], notes)
