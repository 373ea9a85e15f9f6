"""The text tables a training job prints: the test medians per condition and head, and the seconds of each phase."""

from __future__ import annotations

from reloc.experiment.callbacks import describe_worse
from reloc.experiment.registry import STAGE_INFO, STAGE_TABLE


#: the phases of a stage's metrics.json ``phases`` (:meth:`reloc.experiment.runner.Runner.stage_phases`) in the order of
#: :func:`phase_table`, as it names them; the first four are the data's, shown once for the job
PHASE_LABELS = {
    "render_benchmark": "rendering the benchmark",
    "find_benchmark": "finding the rendered benchmark (cached)",
    "frame_cache": "reading and caching the frames",
    "depth_encoding": "encoding the depth (once per frame)",
    "stream_features": "frozen stream features",
    "training": "training",
    "validation": "validation",
    "refine_setup": "scene map and refinement thresholds (validation pass)",
    "test": "test evaluation",
    "other": "set-up and files",
}
DATA_PHASES = ("render_benchmark", "find_benchmark", "frame_cache", "depth_encoding")


def phase_order(phase: str) -> int:
    return list(PHASE_LABELS).index(phase) if phase in PHASE_LABELS else len(PHASE_LABELS)


def phase_rows(results: dict[str, dict]) -> list[tuple[str, float]]:
    """``(what, seconds)`` of every phase the stages of ``results`` (:meth:`reloc.experiment.runner.Runner.run`'s, or their metrics.json
    files by stage name, ``baseline`` for the baseline's) timed in this job: the data phases summed over the
    stages first, then each stage's in the order it ran; stages reused from an earlier job are left out."""
    data: dict[str, float] = {}
    rows: list[tuple[str, float]] = []
    for key, r in results.items():
        phases = r.get("phases")
        if not phases or r.get("reused"):
            continue
        if key == "baseline":
            label = f"baseline {r.get('baseline', '')}".rstrip()
        else:
            label = f"{STAGE_INFO[key].label} ({key})" if key in STAGE_INFO else key
        for phase, seconds in sorted(phases.items(), key=lambda kv: phase_order(kv[0])):
            if phase in DATA_PHASES:
                data[phase] = data.get(phase, 0.0) + float(seconds)
            else:
                rows.append((f"{label}: {PHASE_LABELS.get(phase, phase)}", float(seconds)))
    return [(PHASE_LABELS[p], data[p]) for p in DATA_PHASES if p in data] + rows


def phase_table(results: dict[str, dict]) -> str:
    """One line per phase of :func:`phase_rows`: its seconds and share of their total, then the total."""
    rows = phase_rows(results)
    if not rows:
        return "(no phases timed)"
    total = sum(s for _, s in rows)
    width = max(40, *(len(w) for w, _ in rows))
    head = f"{'phase':<{width}} {'seconds':>9} {'share':>6}"
    lines = [head, "-" * len(head)]
    lines += [f"{what:<{width}} {s:>9.1f} {100 * s / total if total else 0:>5.0f}%" for what, s in rows]
    lines.append(f"{'total':<{width}} {total:>9.1f} {100 if total else 0:>5.0f}%")
    return "\n".join(lines)


#: the heads' names in :func:`results_table` (followed by the stage's label)
_TABLE_HEADS = {"color": "colour stream", "depth": "depth stream", "fused": "dual-stream"}


def results_table(results: dict[str, dict]) -> str:
    """The per-condition test medians of the trained heads as a text table."""
    rows = []
    for info in STAGE_TABLE:  # each stage's headline heads, e.g. "dual-stream (stage 2)"; the PoseNet by its label
        test = results.get(info.name, {}).get("test")
        if test is not None:
            for h in info.headline_heads:
                label = f"{_TABLE_HEADS[h]} ({info.label})" if h in _TABLE_HEADS else info.label
                rows.append((label, test[h]))
                if f"{h}/refined" in test:  # the pose refined against the scene map (reloc.refine)
                    rows.append(("  refined", test[f"{h}/refined"]))
    if "baseline" in results and "test" in results["baseline"]:
        name = {"posenet_rgb": "PoseNet RGB"}.get(results["baseline"].get("baseline"), results["baseline"].get("baseline"))
        rows.append((f"{name}, same budget", results["baseline"]["test"]["pose"]))
        if "pose/refined" in results["baseline"]["test"]:
            rows.append(("  refined", results["baseline"]["test"]["pose/refined"]))
    if not rows:
        return "(no test results)"
    conds = ["all"] + [c for c in rows[0][1] if c != "all"]
    head = f"{'median error (m / deg)':<26}" + "".join(f"{c:>18}" for c in conds) + f"{'5cm/5°':>9}{'flagged':>9}"
    lines = [head, "-" * len(head)]
    for label, m in rows:
        cells = "".join(f"{m[c]['median_position_m']:>9.3f} {m[c]['median_orientation_deg']:>6.2f}°" if c in m else f"{'-':>18}" for c in conds)
        recall = m["all"].get("recall_5cm_5deg")
        flagged = m["all"].get("refined_fraction")
        lines.append(f"{label:<26}{cells}{'-' if recall is None else f'{recall:.0%}':>9}"
                     f"{'' if flagged is None else f'{flagged:.0%}':>9}")
    n = {c: rows[0][1][c]["n"] for c in conds}
    lines.append("frames: " + ", ".join(f"{c} {n[c]}" for c in conds))
    for info in STAGE_TABLE:
        kept = results.get(info.name, {}).get("kept_start")
        if kept and kept["kept"]:
            lines.append(f"{info.label}: ended worse on validation than it started ({describe_worse(kept['worse_in'])}), "
                         f"so it keeps the {STAGE_INFO[kept['previous']].label} weights it started from")
    return "\n".join(lines)
