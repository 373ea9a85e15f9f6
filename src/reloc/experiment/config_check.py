"""What a config's types cannot say, checked before anything trains: ranges, choices, a crop that fits the frames, added keys.

Hydra composes the config, refuses unknown keys of the YAML files (struct mode: ``model.fushion=final`` fails) and
the wrong type of a typed key (``conf/train.yaml``'s own keys and the apps' options, :mod:`reloc.common.options`:
``stages.separate.max_steps=1.5`` stops at composition). This module adds the **ranges** of the values, the
**types** of the values of the groups instantiated by ``_target_`` (``optimizer.lr=abc``) and of untyped keys
(``crop='48'``, a quoted number from YAML or ``${oc.env:...}``, is refused instead of being split into
characters), the **choices** (encodings, backbones, fusion points, ``resume``) and the relations between values
(a crop larger than the frames' short side). :func:`check_config` collects every problem and raises one
:class:`ConfigError` listing them, each as ``<full key>=<value>: expected <what>``.

**Keys added with ``+``** (``+lr=0.1``): Hydra adds them without complaint, and nothing would read them.
:func:`check_added_keys` refuses a ``+key=value`` override whose key is none the configs define
(:func:`known_keys`: the keys of ``conf/``'s primary configs and of every option of every group),
except under the free-form mappings (``data.reader_kwargs``, ``augment``, ``depth_augment``, ``occlude``,
``objective.metrics``, ``hydra``, ``logger``, ``callbacks``, ``stage``, ``table``, ``runs``): there a new key is what the user
means to give. ``++key=value`` (Hydra's "add or override") is checked alike.

The apps call both before their work (``reloc.train``, ``reloc.evaluate``, ``reloc.predict``,
``reloc.export``); an expected error exits with status 1 and the message, no traceback
(``HYDRA_FULL_ERROR=1`` shows it).
"""

from __future__ import annotations

import functools
import math
from importlib import import_module
from collections.abc import Callable, Iterable, Mapping
from typing import Any

from omegaconf import DictConfig, ListConfig, OmegaConf

from reloc.common.config import to_plain
from reloc.common.options import EvaluateOptions, ExportOptions, PredictOptions
from reloc.common.paths import CONF_DIR
from reloc.data.synth.config import SynthConfig

__all__ = ["ConfigError", "check_added_keys", "check_config", "known_keys"]


class ConfigError(ValueError):
    """One or more config values of the wrong type, out of range or unknown (each named by its full key)."""


# ----------------------------------------------------------------------------------------- checkers
# Each returns None when the value is fine, else what was expected (the message's end).


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def number(lo: float | None = None, hi: float | None = None, strict: bool = False, null: bool = False,
           whole: bool = False) -> Callable[[Any], str | None]:
    """A finite number (``whole``: an integer) ``>= lo`` (``strict``: ``> lo``) and ``<= hi``, or null where ``null``."""
    def check(v: Any) -> str | None:
        if v is None and null:
            return None
        what = ("an integer" if whole else "a number") + (f" {'>' if strict else '>='} {lo:g}" if lo is not None else "") \
            + (f" <= {hi:g}" if hi is not None else "") + (" or null" if null else "")
        fine = _is_int(v) if whole else isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
        if not fine or (lo is not None and (v <= lo if strict else v < lo)) or (hi is not None and v > hi):
            return what
        return None

    return check


integer = functools.partial(number, whole=True)


def boolean(v: Any) -> str | None:
    return None if isinstance(v, bool) else "true or false"


def choice(*options: Any) -> Callable[[Any], str | None]:
    def check(v: Any) -> str | None:
        return None if v in options else "one of " + ", ".join("null" if o is None else str(o) for o in options)

    return check


def crop_size(v: Any) -> str | None:
    what = "a positive integer or [height, width] of positive integers"
    if _is_int(v):
        return None if v >= 1 else what
    if isinstance(v, (list, tuple, ListConfig)) and len(v) == 2 and all(_is_int(x) and x >= 1 for x in v):
        return None
    return what


def listed(names: Callable[[], Iterable[Any]]) -> Callable[[Any], str | None]:
    """One of ``names()``, read when a value is checked (the registries are imported then, not with this module)."""
    return lambda v: choice(*names())(v)


def pretrained(v: Any) -> str | None:
    return None if v is None or (isinstance(v, str) and v) else "null, imagenet or the path of a state dict"


#: (key, checker): ``*`` matches any one key (a stage of ``stages``); absent keys are not checked
SCHEMA: tuple[tuple[str, Callable[[Any], str | None]], ...] = (
    ("seed", integer(0)),
    ("crop", crop_size),
    ("resume", choice("auto", "force", "never")),
    ("channels_last", choice("auto", True, False)),
    ("data.source", choice("rendered", "7scenes", "tum", "posenet")),
    ("data.short_side", integer(1, null=True)),
    ("data.batch_size", integer(1)),
    ("data.eval_batch_size", integer(1, null=True)),
    ("data.num_workers", integer(0)),
    ("data.cache", boolean),
    ("data.pin_memory", choice("auto", True, False)),
    ("data.seed", integer(0)),
    ("encoding.method", listed(lambda: import_module("reloc.data.encodings").METHODS)),
    ("encoding.max_depth", number(0, strict=True)),
    ("encoding.normal_sigma", number(0)),
    ("encoding.precompute", boolean),
    ("model.name", choice("dual_stream", "posenet")),
    ("model.backbone", listed(lambda: sorted(import_module("reloc.models.backbones").BACKBONES))),
    ("model.pretrained", pretrained),
    ("model.dropout", number(0, 1)),
    ("model.fusion", choice("final", "regression1", "regression2")),
    ("model.fusion_dim", integer(1)),
    ("model.fusion_init", choice("color", "mean", "random")),
    ("model.same_init", boolean),
    ("model.input", choice("rgb", "depth", "rgbd")),
    ("loss.*.beta", number(0)),
    ("loss.*.pos_weight", number(0)),
    ("optimizer.lr", number(0, strict=True)),
    ("optimizer.weight_decay", number(0)),
    ("optimizer.momentum", number(0, 1)),
    ("stages.*.max_steps", integer(1)),
    ("stages.*.val_every", integer(1)),
    ("stages.*.lr_scale", number(0, strict=True)),
    ("stages.finetune_fc.feature_crops", integer(1)),
    ("stages.finetune_fc.feature_batch_size", integer(1)),
    ("trainer.precision", choice("32-true", "32", 32, "16-mixed", "bf16-mixed", "16-true", "bf16-true", "64-true")),
    ("trainer.log_every_n_steps", integer(1)),
    ("bayesian.samples", integer(0, null=True)),
    ("bayesian.max_rows", integer(1, null=True)),
    ("batch_size", integer(1, null=True)),
    ("num_workers", integer(0, null=True)),
    ("short_side", integer(1, null=True)),
    ("min_valid_depth", number(0, 1)),
    ("backend", choice("auto", "eager", "torchscript", "onnx")),
)


def _values(data: Mapping, pattern: str) -> Iterable[tuple[str, Any]]:
    """``(full key, value)`` of every entry of ``data`` that ``pattern`` (dotted, ``*`` = any one key) names."""
    parts = pattern.split(".")

    def walk(node: Any, i: int, path: list[str]):
        if i == len(parts):
            yield ".".join(path), node
            return
        if not isinstance(node, Mapping):
            return
        keys = [k for k in node if isinstance(node[k], Mapping) or i == len(parts) - 1] if parts[i] == "*" else \
            ([parts[i]] if parts[i] in node else [])
        for k in keys:
            yield from walk(node[k], i + 1, [*path, str(k)])

    yield from walk(data, 0, [])


def check_config(cfg: DictConfig | Mapping, who: str = "config") -> None:
    """Raise :class:`ConfigError` listing every value of ``cfg`` that :data:`SCHEMA` refuses, and a crop larger
    than the frames' short side (``crop`` against ``data.short_side``)."""
    try:
        data = to_plain(cfg)
    except Exception as e:  # an interpolation that does not resolve
        raise ConfigError(f"{who}: the configuration does not resolve ({type(e).__name__}: {e})") from e
    problems = []
    for pattern, check in SCHEMA:
        for key, value in _values(data, pattern):
            expected = check(value)
            if expected is not None:
                problems.append(f"{key}={value!r}{' (a string)' if isinstance(value, str) else ''}: expected {expected}")
    crop, short = data.get("crop"), (data.get("data") or {}).get("short_side")
    if crop_size(crop) is None and _is_int(short) and short >= 1:
        h, w = (crop, crop) if _is_int(crop) else tuple(crop)
        if min(h, w) > short:
            problems.append(f"crop={list(crop) if not _is_int(crop) else crop}: larger than the frames' short side "
                            f"data.short_side={short}; expected a crop of at most {short} pixels on its shorter side")
    if len(problems) == 1:
        raise ConfigError(f"{who}: {problems[0]}")
    if problems:
        raise ConfigError(f"{who}: {len(problems)} invalid values:\n  " + "\n  ".join(problems))


# ----------------------------------------------------------------------------------------- added keys

#: mappings whose keys are the user's to choose (a new key there is not a typo)
FREE_FORM = ("data.reader_kwargs", "augment", "depth_augment", "occlude", "objective.metrics", "hydra", "logger", "callbacks",
             "stage", "table", "runs")


def _flat_keys(node: Any, prefix: str = "") -> set[str]:
    out = set()
    if isinstance(node, Mapping):
        for k, v in node.items():
            if k == "defaults":
                continue
            key = f"{prefix}{k}"
            out.add(key)
            out |= _flat_keys(v, key + ".")
    return out


@functools.lru_cache(maxsize=1)
def known_keys() -> frozenset[str]:
    """Every dotted key that a file of ``conf/`` defines: the primary configs' keys, the apps' typed options
    (:mod:`reloc.common.options`), the rendered benchmark's schema, and for each group the
    keys of every one of its options under the group's package (``conf/model/*.yaml`` under ``model.``, ...)."""
    keys: set[str] = set()
    for node, prefix in ((EvaluateOptions, ""), (PredictOptions, ""), (ExportOptions, ""), (SynthConfig, "synth."),
                         (SynthConfig, "data.synth.")):
        keys |= _flat_keys(OmegaConf.to_container(OmegaConf.structured(node)), prefix)
    for f in CONF_DIR.glob("*.yaml"):
        keys |= _flat_keys(OmegaConf.to_container(OmegaConf.load(f), resolve=False))
    for group in (p for p in CONF_DIR.iterdir() if p.is_dir()):
        for f in group.rglob("*.yaml"):
            text = f.read_text(encoding="utf-8")
            data = OmegaConf.to_container(OmegaConf.load(f), resolve=False) or {}
            keys.add(group.name)  # the group itself (+experiment=smoke, +stage=separate)
            keys |= _flat_keys(data) if "@package _global_" in text else _flat_keys(data, group.name + ".")
    return frozenset(keys)


def check_added_keys(overrides: Iterable[str] | None) -> None:
    """Refuse ``+key=value`` / ``++key=value`` overrides of a key no config defines (see the module docstring)."""
    if not overrides:
        return
    known = known_keys()
    unknown = []
    for o in overrides:
        if not o.startswith("+") or "=" not in o:
            continue
        key = o.lstrip("+").split("=", 1)[0].split("@", 1)[0]
        if key in known or any(key == f or key.startswith(f + ".") for f in FREE_FORM):
            continue
        unknown.append(o)
    if unknown:
        raise ConfigError(
            f"unknown key{'s' if len(unknown) > 1 else ''} {', '.join(repr(u) for u in unknown)}: no config of conf/ "
            "defines it, so nothing would read it. Check the spelling (python -m reloc.train --cfg job prints every "
            "key); set an existing key without '+'"
        )
