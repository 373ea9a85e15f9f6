"""Resume of an interrupted stage: whether its ``last.ckpt`` may continue under this config, and its ``metrics.csv`` up to it.

The weights, optimiser, schedule, random state and data order (:class:`reloc.data.datamodule.ResumableLoader`) come
back through Lightning's own restore of ``last.ckpt`` (``trainer.fit(ckpt_path=...)``).
"""

from __future__ import annotations

import csv
import io
import logging
from pathlib import Path

import torch
from omegaconf import DictConfig

from reloc.common.atomic import write_text
from reloc.experiment.checkpoints import CheckpointError
from reloc.experiment.layout import FINAL, LAST, METRICS_JSON
from reloc.experiment.provenance import config_differences, weight_config

log = logging.getLogger("reloc.train")


def resume_point(cfg: DictConfig, name: str, stage_dir: Path) -> tuple[Path | None, dict | None]:
    """``(last.ckpt, what it resumes)`` when ``stage_dir`` holds an interrupted run of stage ``name`` to continue,
    else ``(None, None)``.

    ``resume`` (``conf/train.yaml``): ``auto`` continues it when the config its checkpoint recorded has the same
    weight-determining values as this run's (:func:`reloc.experiment.provenance.weight_config`, the comparison
    ``reloc.reproduce`` uses) and stops naming the keys otherwise; ``force`` continues with the new values (listed in
    ``metrics.json``'s ``resumed.changed``); ``never`` starts the stage again.
    """
    last = stage_dir / LAST
    if not last.is_file() or (stage_dir / FINAL).is_file():
        return None, None
    mode = str(cfg.resume)
    if mode == "never":
        log.warning("stage %s: resume=never: training it again from its start (discarding %s)", name, last)
        return None, None
    try:
        ck = torch.load(last, map_location="cpu", weights_only=False, mmap=True)
    except Exception as e:  # truncated by a kill during a copy, or another file
        raise CheckpointError(
            f"{last}: the interrupted run's checkpoint cannot be read ({type(e).__name__}: {e}); delete it, or "
            f"add resume=never, to train stage {name} from its start"
        ) from e
    meta = ck.get("reloc") or {}
    recorded = meta.get("config")
    if recorded is None:
        changed = ["(the checkpoint records no config)"]
    else:
        changed = config_differences(weight_config(recorded, name), weight_config(cfg, name))
    if changed and mode != "force":
        shown = "; ".join(changed[:12]) + (f"; and {len(changed) - 12} more" if len(changed) > 12 else "")
        raise ValueError(
            f"stage {name}: {last} is an interrupted run of another configuration ({shown}). Run the same command "
            "as before to resume it, add resume=force to continue it with these values (recorded in "
            f"{METRICS_JSON}), or resume=never to train the stage again"
        )
    step = int(ck.get("global_step", 0))
    if changed:
        log.warning("stage %s: resume=force: continuing %s (step %d) with a changed config: %s", name, last, step,
                    "; ".join(changed))
    else:
        log.info("stage %s: resuming the interrupted run from %s (step %d, its config matches)", name, last, step)
    return last, {"step": step, "changed": changed, "train_time_s": float(meta.get("train_time_s", 0.0))}


def keep_history(csv_path: Path, step: int) -> None:
    """A resumed stage's ``metrics.csv`` up to the checkpoint's ``step`` (what was logged after it, before the
    kill, is logged again by the resumed run), so the file ends as the uninterrupted run's would."""
    if not csv_path.is_file():
        return
    with csv_path.open(newline="") as f:
        reader = csv.DictReader(f)
        fields = reader.fieldnames or []
        rows = [r for r in reader if not r.get("step") or float(r["step"]) < step]  # logged at global step - 1
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=fields)  # the line ends of Lightning's CSV writer, which appends to it
    w.writeheader()
    w.writerows(rows)
    write_text(csv_path, buf.getvalue())
