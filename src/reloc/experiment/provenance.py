"""Which config entries determine a stage's weights, and how two stages' configs differ.

``reloc.reproduce`` reuses a finished stage only when its recorded ``config.yaml`` matches
(:func:`weight_config` + :func:`config_differences`), and ``reloc.train`` resumes an interrupted stage
only when the config its ``last.ckpt`` recorded matches the command's.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Mapping
from typing import Any

from omegaconf import DictConfig

from reloc.common.config import flatten, to_plain
from reloc.experiment.stages.base import model_inputs
from reloc.experiment.registry import stage_chain

log = logging.getLogger(__name__)

__all__ = ["IGNORED_KEYS", "REPRODUCE_KEYS", "config_differences", "weight_config"]

#: top-level keys of conf/reproduce.yaml that are not training keys (left out of every run's overrides)
REPRODUCE_KEYS = ("table", "runs", "sevenscenes_root", "retrain", "hydra")
#: keys (and everything under them) that do not change a stage's weights: not compared for reuse
IGNORED_KEYS = (
    "name",
    "paths",
    "hydra",
    "logger",
    "callbacks",
    "evaluate_at_end",
    "objective",  # what a sweep job returns
    "sweep",  # multirun bookkeeping
    "trainer.enable_progress_bar",
    "trainer.enable_model_summary",
    "trainer.log_every_n_steps",
    "data.num_workers",
    "data.pin_memory",
    "data.cache_dir",
    "data.render_dir",
    "data.eval_batch_size",
    "encoding.precompute",  # where the encoding is computed: the network inputs agree within 7.6e-6
    "resume",  # how an interrupted stage is continued (reloc.train), not what it trains
    "channels_last",  # memory layout and compilation: the same arithmetic up to float rounding
    "compile",
    *REPRODUCE_KEYS,
)


def weight_config(cfg: DictConfig | Mapping, stage: str) -> dict[str, Any]:
    """The flattened (``a.b.c`` keys) resolved config entries that determine the weights of ``stage``.

    Left out: :data:`IGNORED_KEYS`, ``stages.<s>`` of stages outside ``stage``'s chain (stage two's weights
    depend on stages one and two), ``stage`` without ``+stage`` and ``stage.name`` (``stage.init_from`` stays when it
    is not ``auto``: it names other weights), and ``encoding`` of a model that reads no depth (its ``method`` replaced by the
    encoding the model actually uses, e.g. ``single`` for ``posenet_rgbd_single``).
    """
    if isinstance(cfg, DictConfig):
        data = to_plain(cfg)
    else:
        data = json.loads(json.dumps(cfg, default=str))
    flat = flatten(data, ".")
    keep_stages = stage_chain(stage)

    def ignored(key: str) -> bool:
        if any(key == p or key.startswith(p + ".") for p in IGNORED_KEYS):
            return True
        parts = key.split(".")
        if parts[0] == "stages" and len(parts) > 1 and parts[1] not in keep_stages:
            return True
        return key in ("stage", "stage.name") or (key == "stage.init_from" and flat[key] in (None, "auto"))

    out = {k: v for k, v in flat.items() if not ignored(k)}
    model = data.get("model") or {}
    enc = data.get("encoding") or {}
    try:
        used = model_inputs(model, enc).get("encoding") if model and enc else None
    except (KeyError, ValueError):
        used = enc.get("method")
    if used is None:
        out = {k: v for k, v in out.items() if not k.startswith("encoding.")}
    else:
        out["encoding.method"] = used
    return out


def config_differences(trained: Mapping[str, Any], now: Mapping[str, Any],
                       defaults: Mapping[str, Any] | None = None) -> list[str]:
    """``key: trained with A, now B`` for every key of two :func:`weight_config` results that differs.

    With ``defaults`` (the weight config of the same config-group choices without value overrides), a key the
    trained config does not have is no difference when its value now is that default: an option added to
    ``conf/`` after the stage was trained, whose default keeps the behaviour the stage was trained with. A
    key set by an override (``+model.feat_dim=128``) still differs.
    """
    out = []
    for k in sorted(set(trained) | set(now)):
        a, b = trained.get(k, "<absent>"), now.get(k, "<absent>")
        if a == b:
            continue
        if k not in trained and defaults is not None and k in defaults and defaults[k] == b:
            log.debug("%s: not in the recorded config (a newer option); its default %r applies", k, b)
            continue
        out.append(f"{k}: trained with {a!r}, now {b!r}")
    return out
