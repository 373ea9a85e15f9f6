"""The networks of a trained stage module as plain ``nn.Module``\ s from their inputs to one head's pose, and
their TorchScript / ONNX export: what :mod:`reloc.inference.backends` runs and :mod:`reloc.inference.deploy`
writes to disk. Also the head vocabulary of a module (:func:`module_heads`, :func:`choose_head`).
"""

from __future__ import annotations

import contextlib
import io
import logging
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from torch import nn

from reloc.common.atomic import atomic_path
from reloc.common.geometry import normalize_pose
from reloc.data.encodings import CHANNELS
from reloc.experiment.stages.base import depth_input
from reloc.experiment.registry import primary_of

log = logging.getLogger("reloc.export")

def placeholder_K(h: int, w: int) -> torch.Tensor:
    """A nominal ``(3, 3)`` float32 K for models that do not use intrinsics (f = w, centred)."""
    return torch.tensor([[w, 0.0, (w - 1) / 2], [0.0, w, (h - 1) / 2], [0.0, 0.0, 1.0]], dtype=torch.float32)


def module_heads(module) -> tuple[str, ...]:
    """The heads a stage module reports (``color``/``depth``[/``fused``] for dual-stream stages, ``pose``)."""
    return tuple(getattr(module, "report_heads", ("pose",)))


def choose_head(module, head: str | None = None) -> str:
    """``head`` checked against :func:`module_heads`; ``None``: the primary head of ``reloc.evaluate``."""
    heads = module_heads(module)
    if head is None:
        return primary_of(heads)
    if head not in heads:
        raise ValueError(f"head={head!r}: this {module.stage_name!r} checkpoint reports {', '.join(heads)}")
    return head


EXPORTERS = ("auto", "dynamo", "legacy")
MIN_OPSET = 17


def _depth_centring() -> tuple[float, float]:
    """``(c, s)`` with ``depth_input(d) = (d - c) / s`` (:func:`reloc.experiment.stages.base.depth_input`), read off it."""
    lo, hi = depth_input(torch.tensor([0.0, 1.0], dtype=torch.float64)).tolist()
    s = 1.0 / (hi - lo)
    return -lo * s, s


DEPTH_CENTRE, DEPTH_SCALE = _depth_centring()


class ExportError(RuntimeError):
    """An export failed, or the exported model does not reproduce the PyTorch model."""


def _head_pose(out: dict, head: str) -> torch.Tensor:
    """The raw ``(B, 7)`` pose of ``head`` in a network's output dict (as the stages' ``head_poses``)."""
    if head in ("fused", "pose"):
        return out["pose"]
    return out[head]["pose"]


class PoseNetwork(nn.Module):
    """A stage module's network from its inputs to the normalised ``(B, 7)`` pose of one head."""

    def __init__(self, model: nn.Module, head: str):
        super().__init__()
        self.model = model
        self.head = head

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        return normalize_pose(_head_pose(self.model(*inputs), self.head))


class _DualNetwork(PoseNetwork):
    def forward(self, color: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:  # named inputs for torch.export
        return normalize_pose(_head_pose(self.model(color, depth), self.head))


class _SingleNetwork(PoseNetwork):
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return normalize_pose(_head_pose(self.model(x), self.head))


class PipelineNetwork(nn.Module):
    """Depth encoding + centre crop + normalisation + network of a resized raw frame (``color`` uint8,
    ``depth`` metres, ``K``) to the normalised pose, for tracing at one frame size."""

    def __init__(self, module, head: str):
        super().__init__()
        self.preprocess = module.preprocess
        self.model = module.model
        self._net_inputs = module.net_inputs  # a bound method (not a submodule): only its tensor ops are traced
        self.head = head
        self.uses_depth = module.inputs.get("encoding") is not None

    def forward(self, color: torch.Tensor, depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
        batch = {"color": color, "K": K}
        if self.uses_depth:
            batch["depth"] = depth
        b = self.preprocess(batch, train=False)
        return normalize_pose(_head_pose(self.model(*self._net_inputs(b)), self.head))


def input_spec(module) -> list[dict]:
    """Name, channels and meaning of each network input (the order of ``module.net_inputs``)."""
    model = module.hparams["model"]
    enc = module.inputs.get("encoding")
    ch, cw = module.preprocess.crop_size
    color = {"name": "color", "channels": 3,
             "what": "centre crop of the resized RGB frame, /255, then (x - mean) / std per channel"}
    depth = {"name": "depth", "channels": CHANNELS[enc] if enc else 0,
             "what": f"{enc!r} encoding of the whole resized depth frame (metres, 0 = invalid) with its K, in [0, 1], "
                     f"centre-cropped like the colour, then (d - {DEPTH_CENTRE}) / {DEPTH_SCALE}"}
    if model["name"] == "dual_stream":
        spec = [color, depth]
    else:  # a PoseNet on rgb, depth or rgbd
        spec = {"rgb": [color], "depth": [depth]}.get(model.get("input", "rgb")) or [
            {"name": "rgbd", "channels": 3 + CHANNELS[enc],
             "what": "the colour input (3 channels) and the depth input (encoded, centred) concatenated"}]
    for s in spec:
        s["shape"] = ["batch", s["channels"], ch, cw]
        s["dtype"] = "float32"
    return spec


def pose_network(module, head: str) -> PoseNetwork:
    """The :class:`PoseNetwork` of ``module``'s ``head`` (with named inputs), in eval mode."""
    cls = _DualNetwork if module.hparams["model"]["name"] == "dual_stream" else _SingleNetwork
    return cls(module.model, head).eval()


def example_inputs(module, batch: int, seed: int) -> tuple[torch.Tensor, ...]:
    """Network inputs from ``module``'s own preprocessing of a random crop-sized raw frame batch."""
    g = torch.Generator().manual_seed(seed)
    ch, cw = module.preprocess.crop_size
    raw = {"color": torch.randint(0, 256, (batch, 3, ch, cw), dtype=torch.uint8, generator=g),
           "depth": torch.rand(batch, 1, ch, cw, generator=g) * 4 + 0.3,
           "K": placeholder_K(ch, cw).repeat(batch, 1, 1)}
    if not module.inputs.get("encoding"):
        raw.pop("depth")
    with torch.no_grad():
        b = module.preprocess(raw, train=False)
        return tuple(t.contiguous() for t in module.net_inputs(b))


@contextlib.contextmanager
def quiet() -> Any:
    """Tracer / exporter warnings and the new ONNX exporter's progress lines off the console."""
    with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
        warnings.simplefilter("ignore")
        yield


def export_torchscript(net: nn.Module, example: Sequence[torch.Tensor], path: Path) -> None:
    """``torch.jit.trace`` of ``net`` on ``example``, saved to ``path`` atomically."""
    with torch.no_grad(), quiet():
        traced = torch.jit.trace(net, tuple(example), check_trace=False)
    with atomic_path(path) as tmp, warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)  # torch 2.14 deprecates TorchScript (it still loads and runs)
        torch.jit.save(traced, str(tmp))


def export_onnx(net: nn.Module, example: Sequence[torch.Tensor], path: Path, names: Sequence[str], opset: int,
                exporter: str = "auto", dynamic_batch: bool = True, auto_order: Sequence[str] = ("dynamo", "legacy")) -> str:
    """ONNX export of ``net`` (inputs ``names``, output ``pose``; batch axis dynamic unless ``dynamic_batch=False``).

    ``exporter="auto"`` tries the exporters in ``auto_order`` until one works. Returns the exporter used.
    """
    if exporter not in EXPORTERS:
        raise ValueError(f"onnx.exporter={exporter!r}: expected one of {', '.join(EXPORTERS)}")
    if int(opset) < MIN_OPSET:
        raise ValueError(f"onnx.opset={opset}: expected an ONNX opset >= {MIN_OPSET}")
    example = tuple(example)
    errors = []
    kinds = tuple(auto_order) if exporter == "auto" else (exporter,)
    for kind in kinds:
        try:
            with atomic_path(path) as tmp, torch.no_grad(), quiet():
                if kind == "dynamo":
                    batch = torch.export.Dim("batch", min=1)
                    torch.onnx.export(net, example, str(tmp), input_names=list(names), output_names=["pose"],
                                      opset_version=int(opset), dynamo=True, external_data=False,
                                      dynamic_shapes=tuple({0: batch} for _ in example) if dynamic_batch else None)
                else:
                    axes = {n: {0: "batch"} for n in [*names, "pose"]} if dynamic_batch else None
                    torch.onnx.export(net, example, str(tmp), input_names=list(names), output_names=["pose"],
                                      opset_version=int(opset), dynamo=False, dynamic_axes=axes)
            return kind
        except Exception as e:  # the exporter's own errors are of many types
            errors.append(f"{kind}: {type(e).__name__}: {str(e).strip().splitlines()[0] if str(e).strip() else ''}")
            if kind != kinds[-1]:
                log.warning("ONNX export of %s with the %s exporter failed (%s); trying the next one", path.name, kind,
                            errors[-1])
    raise ExportError(f"ONNX export to {path} failed: " + "; ".join(errors))
