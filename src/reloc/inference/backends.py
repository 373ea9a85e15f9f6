"""Inference backends: the network of a stage module, from its inputs to the normalised pose of one head.

:class:`reloc.inference.relocalizer.Relocalizer` preprocesses frames in PyTorch (resize, Kornia depth encoding, centre
crop, normalisation) and hands the network inputs (``module.net_inputs``) to one of these:

============== =================================================================================================
``eager``      the stage module's own network in PyTorch (``torch.inference_mode``): the arithmetic of
               ``python -m reloc.evaluate``, bit for bit. Bayesian sampling (dropout) needs it.
``torchscript`` the network traced (:func:`torch.jit.trace`), frozen (:func:`torch.jit.freeze`: batch norm folded
               into the convolutions, weights as constants) and optimised for inference; built in about a
               second when the relocalizer starts.
``onnx``       the network exported to ONNX (:func:`reloc.inference.networks.export_onnx`, the ``torch.export``-based exporter
               first) and run by ONNX Runtime with as many threads as torch uses. The export (about 10 s) is
               cached under ``$RELOC_CACHE/onnx/``, keyed by the checkpoint file (path, size, modification time),
               the head and the torch version, so later starts only load it.
``auto``       ``onnx`` for deterministic prediction on the CPU when ``onnxruntime`` is installed, else ``eager``.
============== =================================================================================================

Every backend returns the ``(B, 7)`` pose ``x y z qw qx qy qz`` as float64 with a unit quaternion and
``qw >= 0`` (:func:`reloc.common.geometry.normalize_pose`). ``torchscript`` and ``onnx`` agree with ``eager``
within float32 rounding (``tests/test_relocalizer.py`` checks 1e-4 m and 1e-3 of a quaternion component).
"""

from __future__ import annotations

import hashlib
import logging
import os
import tempfile
import warnings
from pathlib import Path

import torch

from reloc.common.geometry import normalize_pose
from reloc.common.paths import cache_root
from reloc.inference.networks import export_onnx, input_spec, pose_network, quiet

log = logging.getLogger(__name__)

__all__ = ["BACKENDS", "EagerBackend", "OnnxBackend", "TorchScriptBackend", "build_backend", "resolve_backend"]

BACKENDS = ("eager", "torchscript", "onnx")


def _onnxruntime():
    try:
        import onnxruntime as ort
    except ImportError:
        return None
    return ort


def resolve_backend(backend: str, samples: int, device: torch.device) -> str:
    """``backend`` checked (one of :data:`BACKENDS` or ``auto``), with ``auto`` resolved (module docstring)."""
    if backend not in (*BACKENDS, "auto"):
        raise ValueError(f"backend={backend!r}: expected one of auto, {', '.join(BACKENDS)}")
    if backend == "auto":
        return "onnx" if samples <= 1 and device.type == "cpu" and _onnxruntime() is not None else "eager"
    if backend != "eager" and samples > 1:
        raise ValueError(f"backend={backend!r}: Bayesian sampling (samples={samples}) runs dropout, which only the "
                         "eager backend has; use backend=eager (or auto)")
    if backend == "onnx" and _onnxruntime() is None:
        raise ValueError("backend='onnx' needs onnxruntime (pip install onnxruntime); or use backend=torchscript|eager")
    return backend


class EagerBackend:
    """The module's network in PyTorch, as ``reloc.scoring.scorer`` runs it."""

    name = "eager"

    def __init__(self, module, head: str):
        self.module, self.head = module, head

    def __call__(self, *inputs: torch.Tensor) -> torch.Tensor:
        with torch.inference_mode():
            out = self.module.model(*inputs)
            return normalize_pose(self.module.head_poses(out)[self.head].detach().double())


class TorchScriptBackend:
    """The network traced, frozen and optimised for inference (see the module docstring)."""

    name = "torchscript"

    def __init__(self, module, head: str, example: tuple[torch.Tensor, ...]):
        net = pose_network(module, head)
        with torch.no_grad(), quiet():
            traced = torch.jit.trace(net, example, check_trace=False)
            self.net = torch.jit.optimize_for_inference(torch.jit.freeze(traced.eval()))

    def __call__(self, *inputs: torch.Tensor) -> torch.Tensor:
        with torch.inference_mode(), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return normalize_pose(self.net(*inputs).double())


class OnnxBackend:
    """The network in ONNX Runtime (see the module docstring); ``path``: the cached model file, or ``None``
    (a module without a checkpoint file: exported to a temporary file, loaded, removed)."""

    name = "onnx"

    def __init__(self, module, head: str, example: tuple[torch.Tensor, ...], device: torch.device,
                 checkpoint: str | Path | None = None):
        ort = _onnxruntime()
        self.names = [s["name"] for s in input_spec(module)]
        self.path = _onnx_cache_path(checkpoint, head, example)
        with tempfile.TemporaryDirectory(prefix="reloc-onnx-") as tmp:
            if self.path is None or not self.path.is_file():
                target = self.path or Path(tmp) / "model.onnx"  # no checkpoint file: not cached
                target.parent.mkdir(parents=True, exist_ok=True)
                was = next(module.parameters()).device
                module.cpu()
                try:
                    export_onnx(pose_network(module, head), tuple(t.cpu() for t in example), target, self.names, opset=18)
                finally:
                    module.to(was)
                log.info("exported the network to %s for ONNX Runtime", target)
            self.session = self._session(ort, self.path or target, device)

    @staticmethod
    def _session(ort, path: Path, device: torch.device):
        opts = ort.SessionOptions()
        opts.log_severity_level = 3
        opts.intra_op_num_threads = max(1, torch.get_num_threads())
        # ONNX Runtime's idle threads busy-wait by default, which takes the cores from the PyTorch
        # preprocessing of the next frame: they sleep instead
        opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
        providers = ["CPUExecutionProvider"]
        if device.type == "cuda":
            if "CUDAExecutionProvider" not in ort.get_available_providers():
                raise ValueError("backend='onnx' on a CUDA device needs onnxruntime-gpu (CUDAExecutionProvider); "
                                 "use backend=eager or torchscript on the GPU")
            providers = ["CUDAExecutionProvider"]
        return ort.InferenceSession(str(path), opts, providers=providers)

    def __call__(self, *inputs: torch.Tensor) -> torch.Tensor:
        feed = {n: t.detach().cpu().contiguous().numpy() for n, t in zip(self.names, inputs)}
        (pose,) = self.session.run(["pose"], feed)
        return normalize_pose(torch.from_numpy(pose).double())


def _onnx_cache_path(checkpoint: str | Path | None, head: str, example: tuple[torch.Tensor, ...]) -> Path | None:
    """Where the ONNX export of ``checkpoint``'s ``head`` is cached (``None``: no checkpoint file, not cached)."""
    if checkpoint is None or not Path(checkpoint).is_file():
        return None
    p = Path(checkpoint).resolve()
    st = os.stat(p)
    shapes = ";".join(str(tuple(t.shape[1:])) for t in example)
    key = f"{p}|{st.st_size}|{st.st_mtime_ns}|{head}|{shapes}|torch {torch.__version__}"
    return cache_root() / "onnx" / f"{hashlib.sha1(key.encode()).hexdigest()[:16]}.onnx"


def build_backend(kind: str, module, head: str, device: torch.device, example: tuple[torch.Tensor, ...],
                  checkpoint: str | Path | None = None):
    """The backend ``kind`` (already resolved by :func:`resolve_backend`) for ``module``'s ``head``; ``example``:
    network inputs of the right shapes (any values), for tracing and export."""
    if kind == "eager":
        return EagerBackend(module, head)
    if kind == "torchscript":
        return TorchScriptBackend(module, head, tuple(t.to(device) for t in example))
    if kind == "onnx":
        return OnnxBackend(module, head, example, device, checkpoint)
    raise ValueError(f"backend={kind!r}: expected one of {', '.join(BACKENDS)}")
