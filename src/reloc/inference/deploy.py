"""Export of a trained network (``python -m reloc.export``, the app :mod:`reloc.export`, over ``conf/export.yaml``).

::

    python -m reloc.export                                        # the run's final checkpoint -> <its folder>/export/
    python -m reloc.export ckpt_path=/runs/x/finetune_all/final.ckpt out_dir=/tmp/model
    python -m reloc.export experiment=paper formats=[onnx] onnx.opset=18
    python -m reloc.export frame_size=[480,640]                   # also the whole pipeline for 640x480 frames

    from reloc.inference.deploy import export_checkpoint
    info = export_checkpoint("outputs/default/finetune_all/final.ckpt", "/tmp/model")   # export.json's payload

The checkpoint is found as ``python -m reloc.evaluate`` finds it (``ckpt_path=`` or the final checkpoint
of the training run that the same overrides describe; ``+stage=`` picks the stage).

**What is exported** is the network, the part after preprocessing: its inputs are exactly what
``module.net_inputs(preprocessed_batch)`` returns, and its output is the ``(B, 7)`` pose
``x y z qw qx qy qz`` (camera-to-world, metres; quaternion normalised, ``qw >= 0``) of the primary
head (as :class:`reloc.inference.relocalizer.Relocalizer` chooses it; ``head=`` picks another). Inputs, float32,
``B`` any batch size (dynamic in both formats):

- dual-stream: ``color`` ``(B, 3, crop, crop)`` and ``depth`` ``(B, C, crop, crop)``
- PoseNet ``rgb``: ``color``; ``depth``: ``depth``; ``rgbd``: ``rgbd`` ``(B, 3 + C, crop, crop)``
  (colour and depth channels concatenated, colour first)

where ``color`` is the centre crop of the RGB frame scaled to ``[0, 1]`` and normalised with the
``mean``/``std`` recorded in ``export.json``, and ``depth`` is the encoded depth
(:func:`reloc.data.encodings.encode_depth`, ``C`` channels in ``[0, 1]``, computed on the **whole** resized
frame with its intrinsics, then cropped) centred as ``(d - 0.5) / 0.25``. **The Kornia depth encoding,
the resize and the crop stay in Python** (:class:`reloc.data.transforms.BatchPreprocessor` after
:func:`reloc.data.cache.resize_frame`); ``export.json`` lists these steps.

With ``frame_size=[H, W]`` (the camera's frame size) the **whole pipeline after the resize** is exported
too, for batch 1 at that one frame size (the crop window is fixed when traced): ``pipeline.ts`` /
``pipeline.onnx`` take ``color`` uint8 ``(1, 3, h, w)``, ``depth`` float32 metres ``(1, 1, h, w)`` (0 =
invalid) and ``K`` float32 ``(1, 3, 3)`` of frames already resized to ``(h, w)`` = the short side
``short_side`` (``reloc.data.cache.resize_frame``: PIL bilinear colour, nearest depth, ``K`` on the
half-pixel grid), and run the depth encoding, the centre crop, the normalisation and the network. The
input checks of the Python pipeline (depth in metres, non-negative) are not part of the traced graph.

Files (``out_dir``; default ``<checkpoint folder>/export[-<checkpoint name unless final>]``), each written
atomically: ``model.ts`` (``torch.jit.trace``; ``torch.jit.load`` it; torch 2.14 marks TorchScript deprecated
but still saves, loads and runs it), ``model.onnx`` (opset
``onnx.opset`` >= 17; the ``torch.export``-based exporter, or the TorchScript-based one if that fails or
``onnx.exporter=legacy``), ``export.json`` (inputs and their shapes, output, crop, short side, encoding,
normalisation, the preprocessing to do, head, checkpoint, exporters, and with ``check`` the largest
difference from the PyTorch model on random inputs of another batch size than the traced one).
"""

from __future__ import annotations

import logging
import time
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import DictConfig

from reloc.common.atomic import check_writable, write_json
from reloc.experiment.config_check import check_added_keys, check_config
from reloc.experiment.layout import FINAL_STEM
from reloc.inference.networks import (
    DEPTH_CENTRE,
    DEPTH_SCALE,
    ExportError,
    PipelineNetwork,
    choose_head,
    example_inputs,
    export_onnx,
    export_torchscript,
    input_spec,
    pose_network,
)
from reloc.data.transforms import resized_shape

log = logging.getLogger("reloc.export")

__all__ = ["FORMATS", "ExportError", "export_checkpoint", "export_from_config", "export_module", "preprocessing_steps"]

FORMATS = ("torchscript", "onnx")


def _onnx_session(path: Path):
    try:
        import onnxruntime as ort
    except ImportError as e:
        raise ExportError("checking model.onnx needs onnxruntime (a dependency of reloc: pip install onnxruntime), or set check=false") from e
    opts = ort.SessionOptions()
    opts.log_severity_level = 3
    return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])


def _compare(reference: torch.Tensor, files: dict[str, Path], inputs: Sequence[torch.Tensor], names: Sequence[str],
             atol: float, what: str) -> dict[str, float]:
    """Largest absolute difference of each exported file's poses from ``reference``; raises beyond ``atol``."""
    ref = reference.detach().double().numpy()
    diffs: dict[str, float] = {}
    for fmt, path in files.items():
        if fmt == "torchscript":
            with torch.no_grad(), warnings.catch_warnings():
                warnings.simplefilter("ignore", FutureWarning)  # torch 2.14 deprecates TorchScript
                got = torch.jit.load(str(path), map_location="cpu")(*inputs).double().numpy()
        else:
            sess = _onnx_session(path)
            feed = dict(zip(names, inputs))  # an input the graph does not use may have been left out of it
            got = np.asarray(sess.run(["pose"], {i.name: feed[i.name].numpy() for i in sess.get_inputs()})[0],
                             dtype=np.float64)
        if got.shape != ref.shape:
            raise ExportError(f"{path}: returns poses of shape {got.shape} for inputs of batch {ref.shape[0]}, expected {ref.shape}")
        diffs[fmt] = float(np.abs(got - ref).max())
        if not diffs[fmt] <= atol:
            raise ExportError(f"{path}: poses differ from the PyTorch {what} by up to {diffs[fmt]:.3g} (> atol={atol:g})")
    return diffs


def preprocessing_steps(module, short_side: int | None) -> list[str]:
    """What a user of the exported network must do to a raw frame first (export.json's ``preprocessing``)."""
    enc = module.inputs.get("encoding")
    ch, cw = module.preprocess.crop_size
    side = f"{short_side} px" if short_side else "the data.short_side the model was trained with (not recorded)"
    steps = [f"resize the frame so that its short side is {side} (the long side rounded): colour with PIL's bilinear "
             "filter, depth by nearest neighbour on pixel centres, K scaled on the half-pixel grid (fx' = sx*fx, "
             "cx' = sx*(cx + 0.5) - 0.5): reloc.data.cache.resize_frame"]
    if enc:
        steps.append(
            f"encode the whole resized depth (float metres, 0 / NaN / Inf = invalid) with its K as {enc!r} "
            f"(max_depth {module.preprocess.max_depth} m, normal_sigma {module.preprocess.normal_sigma} px): "
            "reloc.data.encodings.encode_depth")
    steps += [
        f"take the centre {ch}x{cw} crop (top-left corner at ((W - {cw}) / 2, (H - {ch}) / 2) rounded, Kornia's CenterCrop) "
        "of the colour" + (" and of the encoded depth" if enc else ""),
        "colour: /255, then (x - mean) / std per channel",
    ]
    if enc:
        steps.append(f"encoded depth: (d - {DEPTH_CENTRE}) / {DEPTH_SCALE}")
    steps.append("or use reloc.inference.relocalizer.Relocalizer.prepare + module.preprocess(batch, train=False) + "
                 "module.net_inputs, which do exactly this")
    return steps


def export_module(
    module,
    out_dir: str | Path,
    *,
    short_side: int | None = None,
    head: str | None = None,
    formats: Sequence[str] = FORMATS,
    batch_size: int = 2,
    opset: int = 18,
    exporter: str = "auto",
    check: bool = True,
    atol: float = 1e-4,
    frame_size: Sequence[int] | None = None,
    checkpoint: str | Path | None = None,
) -> dict:
    """Export ``module``'s network (a stage LightningModule) into ``out_dir``; returns ``export.json``'s payload.

    ``batch_size`` is the batch the models are traced with; ``check`` compares each file with the PyTorch
    model on random inputs of batch ``batch_size + 1`` (a batch size not traced). ``frame_size``
    ``(H, W)`` also exports the whole pipeline after the resize for batch 1 (see the module docstring).
    """
    formats = tuple(formats)
    bad = [f for f in formats if f not in FORMATS]
    if bad or not formats:
        raise ValueError(f"formats={list(formats)}: expected one or more of {', '.join(FORMATS)}")
    if int(batch_size) < 1:
        raise ValueError(f"batch_size={batch_size}: expected >= 1")
    if short_side is None:
        short_side = module.hparams.get("short_side")
    if frame_size is not None and short_side is None:
        raise ValueError("frame_size= exports the pipeline after the resize to short_side, which this checkpoint "
                         "does not record: pass short_side=")
    out_dir = check_writable(Path(out_dir).expanduser(), "set out_dir=... to a writable folder")
    t0 = time.perf_counter()
    head = choose_head(module, head)
    module = module.cpu().eval()
    net = pose_network(module, head)
    spec = input_spec(module)
    names = [s["name"] for s in spec]
    example = example_inputs(module, int(batch_size), seed=0)
    files: dict[str, Path] = {}
    info: dict[str, Any] = {}
    if "torchscript" in formats:
        export_torchscript(net, example, out_dir / "model.ts")
        files["torchscript"] = out_dir / "model.ts"
    if "onnx" in formats:
        used = export_onnx(net, example, out_dir / "model.onnx", names, opset, exporter)
        files["onnx"] = out_dir / "model.onnx"
        info["onnx"] = {"opset": int(opset), "exporter": used, "dynamic_axes": {n: {"0": "batch"} for n in [*names, "pose"]}}
    checks: dict[str, Any] = {}
    if check:
        probe = tuple(torch.randn(int(batch_size) + 1, *t.shape[1:], generator=torch.Generator().manual_seed(1))
                      for t in example)
        with torch.no_grad():
            ref = net(*probe)
        checks["network"] = {"batch": int(batch_size) + 1, "atol": atol,
                             "max_abs_diff": _compare(ref, files, probe, names, atol, "network")}

    enc = module.inputs.get("encoding")
    payload: dict[str, Any] = {
        "checkpoint": str(checkpoint) if checkpoint is not None else None,
        "stage": module.stage_name,
        "model": module.hparams["model"].get("name"),
        "backbone": module.hparams["model"].get("backbone"),
        "head": head,
        "files": {k: p.name for k, p in files.items()},
        "inputs": spec,
        "outputs": [{"name": "pose", "shape": ["batch", 7], "dtype": "float32",
                     "what": "x y z qw qx qy qz: camera-to-world, metres, unit quaternion with qw >= 0"}],
        "crop": list(module.preprocess.crop_size),
        "short_side": short_side,
        "encoding": {"method": enc, "max_depth": module.preprocess.max_depth,
                     "normal_sigma": module.preprocess.normal_sigma} if enc else None,
        "normalisation": {"color": {"mean": module.preprocess.mean.flatten().tolist(),
                                    "std": module.preprocess.std.flatten().tolist(), "scale": 1 / 255},
                          "depth": {"mean": DEPTH_CENTRE, "std": DEPTH_SCALE} if enc else None},
        "preprocessing": preprocessing_steps(module, short_side),
        "preprocessing_in_python": "resize (PIL), depth encoding (Kornia) and crop are not part of model.ts / model.onnx",
        "trace_batch": int(batch_size),
        **info,
        "torch": torch.__version__,
        "check": checks or None,  # (the pipeline's checks are added to it below)
        "seconds": None,
    }
    if frame_size is not None:
        payload["pipeline"] = _export_pipeline(module, head, out_dir, frame_size, int(short_side), formats, opset,
                                               exporter, check, atol, checks)
    payload["seconds"] = round(time.perf_counter() - t0, 3)
    write_json(out_dir / "export.json", payload)
    return payload


def _export_pipeline(module, head: str, out_dir: Path, frame_size: Sequence[int], short_side: int,
                     formats: Sequence[str], opset: int, exporter: str, check: bool, atol: float,
                     checks: dict) -> dict:
    """``pipeline.ts`` / ``pipeline.onnx``: encoding + crop + network for batch 1 at one frame size."""
    if len(frame_size) != 2 or min(int(s) for s in frame_size) < 3:
        raise ValueError(f"frame_size={list(frame_size)}: expected [H, W] of the camera's frames")
    H, W = (int(s) for s in frame_size)
    h, w = resized_shape(H, W, short_side)
    ch, cw = module.preprocess.crop_size
    if ch > h or cw > w:
        raise ValueError(f"frame_size={[H, W]} resized to {h}x{w} does not fit the {ch}x{cw} crop")
    pipe = PipelineNetwork(module, head).eval()

    def raw(seed: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        g = torch.Generator().manual_seed(seed)
        depth = torch.rand(1, 1, h, w, generator=g) * 4 + 0.3
        depth[torch.rand(1, 1, h, w, generator=g) < 0.05] = 0.0  # some invalid pixels
        K = torch.tensor([[0.9 * w, 0.0, (w - 1) / 2], [0.0, 0.9 * w, (h - 1) / 2], [0.0, 0.0, 1.0]]).unsqueeze(0)
        return torch.randint(0, 256, (1, 3, h, w), dtype=torch.uint8, generator=g), depth, K

    names = ["color", "depth", "K"]
    files: dict[str, Path] = {}
    out: dict[str, Any] = {"frame_size": [H, W], "resized": [h, w], "batch": 1, "files": {}}
    if "torchscript" in formats:
        export_torchscript(pipe, raw(0), out_dir / "pipeline.ts")
        files["torchscript"] = out_dir / "pipeline.ts"
    if "onnx" in formats:
        # Kornia's crop reads tensor values in Python, which torch.export cannot follow: the TorchScript-based first
        out["onnx_exporter"] = export_onnx(pipe, raw(0), out_dir / "pipeline.onnx", names, opset, exporter,
                                           dynamic_batch=False, auto_order=("legacy", "dynamo"))
        files["onnx"] = out_dir / "pipeline.onnx"
    out["files"] = {k: p.name for k, p in files.items()}
    out["inputs"] = [
        {"name": "color", "shape": [1, 3, h, w], "dtype": "uint8", "what": "RGB frame resized to the short side"},
        {"name": "depth", "shape": [1, 1, h, w], "dtype": "float32",
         "what": "depth in metres (0 = invalid) resized by nearest neighbour" + ("" if pipe.uses_depth else "; ignored")},
        {"name": "K", "shape": [1, 3, 3], "dtype": "float32", "what": "intrinsics of the resized frame"},
    ]
    if check:
        probe = raw(1)
        with torch.no_grad():
            ref = pipe(*probe)
        checks["pipeline"] = {"batch": 1, "atol": atol,
                              "max_abs_diff": _compare(ref, files, probe, names, atol, "pipeline")}
    return out


def export_checkpoint(path: str | Path, out_dir: str | Path | None = None, short_side: int | None = None,
                      **kwargs) -> dict:
    """Load a reloc checkpoint (:func:`reloc.experiment.checkpoints.load_module`) and :func:`export_module` it.

    ``out_dir`` defaults to ``<checkpoint folder>/export[-<name unless final>]``; ``short_side`` to the
    checkpoint's.
    """
    from reloc.experiment.checkpoints import load_module

    path = Path(path).expanduser().resolve()
    out_dir = default_export_dir(path) if out_dir is None else out_dir
    return export_module(load_module(path), out_dir, short_side=short_side, checkpoint=path, **kwargs)


def default_export_dir(ckpt: Path) -> Path:
    """``<checkpoint folder>/export`` for a ``final.ckpt``, ``export-<name>`` for another checkpoint."""
    return ckpt.parent / ("export" if ckpt.stem == FINAL_STEM else f"export-{ckpt.stem}")


def export_from_config(cfg: DictConfig, overrides: list[str] | None) -> str:
    """``python -m reloc.export``: export the configured checkpoint (``conf/export.yaml``); returns the line printed."""
    from reloc.experiment.checkpoints import find_checkpoint

    check_added_keys(overrides)
    check_config(cfg, "reloc.export")
    ckpt, _ = find_checkpoint(cfg, overrides)
    # the options are typed (reloc.common.options.ExportOptions)
    payload = export_checkpoint(
        ckpt, cfg.out_dir, short_side=cfg.short_side, head=cfg.head, formats=list(cfg.formats or FORMATS),
        batch_size=cfg.batch_size, opset=cfg.onnx.opset, exporter=cfg.onnx.exporter, check=cfg.check, atol=cfg.atol,
        frame_size=None if cfg.frame_size is None else list(cfg.frame_size),
    )
    out = Path(cfg.out_dir).expanduser() if cfg.out_dir else default_export_dir(ckpt)
    diffs = (payload.get("check") or {}).get("network", {}).get("max_abs_diff", {})
    inputs = ", ".join(f"{s['name']} {tuple(s['shape'])}" for s in payload["inputs"])
    files = ", ".join([*payload["files"].values(), *(payload.get("pipeline") or {}).get("files", {}).values(), "export.json"])
    return (f"Exported {ckpt} ({payload['head']} head; inputs {inputs}) -> {out}: {files}"
            + (f"; largest difference from PyTorch {max(diffs.values()):.2g}" if diffs else ""))
