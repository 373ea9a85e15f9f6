"""The seconds of each phase of a training job: the table it prints at the end and the benchmark writes."""

from __future__ import annotations

from reloc.experiment.registry import STAGE_INFO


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


