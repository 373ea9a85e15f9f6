"""Poses for folders of frames (``python -m reloc.predict``, the app :mod:`reloc.predict`, over ``conf/predict.yaml``).

Relocalizes every frame of a folder (or of the configured dataset's split) with a trained checkpoint
and writes the trajectory; no ground truth is needed::

    python -m reloc.predict input=/data/7scenes/chess/seq-03                  # the run's final checkpoint
    python -m reloc.predict input=/data/tum/rgbd_dataset_freiburg1_xyz out_dir=/tmp/xyz
    python -m reloc.predict ckpt_path=/runs/x/finetune_all/final.ckpt input=/robot/today
    python -m reloc.predict input=/data/seq bayesian.samples=30              # with per-frame uncertainty
    python -m reloc.predict experiment=smoke split=test                      # input=null: a split of data=...

The checkpoint is found as ``python -m reloc.evaluate`` finds it (:func:`reloc.experiment.checkpoints.find_checkpoint`):
``ckpt_path=``, or the final checkpoint of the training run that the same overrides describe
(``+stage=`` picks the stage). The model is rebuilt from the checkpoint and every frame is preprocessed
exactly as evaluation does (:class:`reloc.inference.relocalizer.Relocalizer`).

Inputs (``input=``; ``input_format=auto`` tells them apart):

- a **7-Scenes sequence folder**: ``frame-XXXXXX.color.png`` (or ``.color.jpg``) and
  ``frame-XXXXXX.depth.png`` (16-bit, ``depth_scale`` units per metre, default 1000; 0 and 65535
  invalid); ``.pose.txt`` files may be there or not (they are not read). Intrinsics: ``intrinsics=``,
  else the folder's ``camera-intrinsics.txt``, else its parent's (a scene-level one), else the 7-Scenes
  depth camera (f = 585, c = (320, 240) at 640x480) scaled to the image size, as
  :class:`reloc.data.readers.SevenScenes` does. A **scene folder** of ``seq-XX`` folders predicts every
  sequence.
- a **TUM RGB-D sequence folder**: ``rgb.txt`` and ``depth.txt`` (``groundtruth.txt`` is not needed);
  colour frames are paired one-to-one with the nearest depth image within ``max_dt`` seconds, as
  :class:`reloc.data.readers.TUMRGBD` does (colour frames without a depth match are dropped with a
  warning when the model uses depth); depth scale 5000; intrinsics ``intrinsics=`` (a 3x3 matrix or
  ``freiburg1/2/3``), else the freiburg camera named in the folder name.
- ``input=null``: the ``split`` (``test``, ``val``, ``train``) of the configured dataset (``data=...``),
  through its reader.

An RGB-only model (``model=posenet_rgb``) reads colour only; depth files may be missing.

Outputs (``out_dir``; default ``<checkpoint folder>/predict-<input folder or split>[-bayes<N>][-<checkpoint
name unless final>]``), each written atomically:

- ``trajectory.tum.txt``: ``timestamp tx ty tz qx qy qz qw`` per frame (camera-to-world; TUM's quaternion
  order), the timestamps from ``rgb.txt`` for TUM and the frame number for 7-Scenes; ``#`` comment lines
  (a header, and ``# sequence <name>`` before each sequence when there are several).
- ``poses/frame-XXXXXX.pose.txt``: the 4x4 camera-to-world matrix of each frame in the 7-Scenes format
  (``poses/<sequence>/...`` when there are several sequences); TUM frames are numbered 0, 1, ... in
  time order. The folder is replaced as a whole, so it never mixes two runs.
- ``predictions.csv``: ``path, sequence, timestamp, pred_x, pred_y, pred_z, pred_qw, pred_qx, pred_qy,
  pred_qz`` (unit quaternion, ``qw >= 0``), with ``bayesian.samples > 1`` also ``position_std_m,
  orientation_std_deg``, and for models with a depth input ``depth_valid_fraction, depth_fallback``
  (1 where less than ``min_valid_depth`` of the frame had a valid depth and the dual-stream network's
  colour stream gave the pose, :class:`reloc.inference.relocalizer.Relocalizer`); ``load_predictions(path,
  PREDICT_COLUMNS)`` (:mod:`reloc.scoring.predictions`) reads it.
- ``predict.json``: provenance (checkpoint, stage, head, inputs, short side, crop, samples, device,
  backend, input, frame count, files) and ``frames_per_second`` (reading, decoding and relocalizing,
  also printed).

Frames are decoded and resized in a DataLoader (``batch_size``: default the data config's
``eval_batch_size``; ``num_workers``: default 1, so the next batch is read and decoded while the network
runs on this one) and go through the network in batches, by the ``backend`` (:mod:`reloc.inference.backends`;
``auto``: ONNX Runtime on a CPU).
"""

from __future__ import annotations

import logging
import os
import shutil
import time
import uuid
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import torch
from hydra.utils import instantiate
from omegaconf import DictConfig, ListConfig, OmegaConf
from torch.utils.data import DataLoader, Dataset

from reloc.common.atomic import check_writable, write_json, write_text
from reloc.experiment.config_check import check_added_keys, check_config
from reloc.data.io import DataError, intrinsics_problem, load_color, load_depth
from reloc.data.readers import (
    SizeCheck,
    detect_kind,
    list_seven_scenes_frames,
    list_tum_frames,
    seven_scenes_intrinsics,
    seven_scenes_sequences,
    tum_intrinsics,
)
from reloc.scoring.predictions import OPTIONAL_PREDICTION_COLUMNS, POSE_FIELDS, write_predictions_csv
from reloc.experiment.stages.sampling import run_batches
from reloc.models import pick_device
from reloc.common.geometry import pose_to_matrix
from reloc.inference.relocalizer import Relocalizer, resize_inputs

log = logging.getLogger("reloc.predict")

__all__ = [
    "FORMATS",
    "FrameFiles",
    "InputFrame",
    "dataset_frames",
    "list_frames",
    "predict",
    "predict_frames",
    "write_predictions",
]

FORMATS = ("auto", "7scenes", "tum")
_DEPTH_HINT = "; this model uses depth (an RGB-only checkpoint, e.g. model=posenet_rgb, reads colour only)"


@dataclass(frozen=True)
class InputFrame:
    """One frame to relocalize: its files, intrinsics and how it is named in the outputs."""

    color_path: Path
    depth_path: Path | None  # None: the model reads colour only
    K: np.ndarray  # (3, 3) float64, the depth camera's, at the stored resolution
    depth_scale: float  # stored depth units per metre
    sequence: str
    timestamp: str  # TUM: the rgb.txt timestamp; 7-Scenes: the frame number
    number: int  # poses/frame-XXXXXX.pose.txt


# --------------------------------------------------------------------------------- listing


def _user_K(intrinsics: Any) -> np.ndarray | str | None:
    """``intrinsics=``: ``None``, a TUM preset name, or a 3x3 matrix (checked)."""
    if intrinsics is None:
        return None
    if isinstance(intrinsics, (DictConfig, ListConfig)):
        intrinsics = OmegaConf.to_container(intrinsics)
    if isinstance(intrinsics, str):
        return intrinsics
    try:
        K = np.asarray(intrinsics, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ValueError(f"intrinsics={intrinsics!r}: expected a 3x3 matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] ({e})") from e
    problem = intrinsics_problem(K)
    if problem is not None:
        raise ValueError(f"intrinsics={intrinsics!r}: not a pinhole intrinsics matrix: {problem}")
    return K


def _seven_scenes_folder(root: Path, need_depth: bool, K_user, depth_scale: float,
                         sizes: SizeCheck) -> list[InputFrame]:
    """A sequence folder, or every ``seq-XX`` folder of a scene folder, through the 7-Scenes reader's functions."""
    if isinstance(K_user, str):
        raise ValueError(f"intrinsics={K_user!r}: a named preset is for TUM folders; give a 3x3 matrix for {root}")
    sequences = [(d, root) for _, d in sorted(seven_scenes_sequences(root).items())] or [(root, root.parent)]
    frames = []
    for folder, scene in sequences:  # a sequence folder may take its scene's (its parent's) camera-intrinsics.txt
        listed = list_seven_scenes_frames(folder, depth=need_depth, poses=False, depth_hint=_DEPTH_HINT)
        for _, c, d, _ in listed:
            sizes.files(c, d)
        K = K_user if K_user is not None else seven_scenes_intrinsics(folder, sizes.size, scene)
        frames += [InputFrame(c, d, K, depth_scale, folder.name, str(n), n) for n, c, d, _ in listed]
    return frames


def _tum_folder(root: Path, need_depth: bool, K_user, depth_scale: float, max_dt: float,
                sizes: SizeCheck) -> list[InputFrame]:
    """A TUM RGB-D sequence folder through the TUM reader's functions (no ``groundtruth.txt``)."""
    listed, _ = list_tum_frames(root, max_dt, depth=need_depth, groundtruth=False)
    for f in listed:
        sizes.files(f.color, f.depth)
    K = tum_intrinsics("auto" if K_user is None else K_user, root, sizes.size)
    return [InputFrame(f.color, f.depth, K, depth_scale, root.name, f"{f.timestamp:.6f}", n) for n, f in enumerate(listed)]


def list_frames(
    folder: str | Path,
    fmt: str = "auto",
    need_depth: bool = True,
    intrinsics: Any = None,
    depth_scale: float | None = None,
    max_dt: float = 0.02,
) -> tuple[list[InputFrame], str]:
    """The frames of a 7-Scenes sequence (or scene) folder or a TUM sequence folder, and the format found.

    No ground truth is read. See the module docstring for the layouts and the intrinsics rules.
    """
    if fmt not in FORMATS:
        raise ValueError(f"input_format={fmt!r}: expected one of {', '.join(FORMATS)}")
    root = Path(folder).expanduser()
    if not root.exists():
        raise DataError(f"input={root}: no such folder")
    if not root.is_dir():
        raise DataError(f"input={root}: not a folder (expected a 7-Scenes or TUM RGB-D sequence folder)")
    K_user = _user_K(intrinsics)
    if fmt == "auto":
        fmt = detect_kind(root)
        if fmt is None:
            what = "has no frame-XXXXXX.color.png files, seq-XX folders or rgb.txt" if any(root.iterdir()) else "is empty"
            raise DataError(f"input={root} {what}; expected a 7-Scenes sequence (or scene) folder or a TUM RGB-D "
                            "sequence folder")
    scale = float(depth_scale) if depth_scale is not None else 5000.0 if fmt == "tum" else 1000.0
    if not scale > 0:
        raise ValueError(f"depth_scale={depth_scale}: expected a positive number of units per metre")
    sizes = SizeCheck("the input")  # its frames are batched
    if fmt == "tum":
        return _tum_folder(root, need_depth, K_user, scale, max_dt, sizes), fmt
    return _seven_scenes_folder(root, need_depth, K_user, scale, sizes), fmt


def dataset_frames(cfg: DictConfig, split: str, need_depth: bool, who: str) -> tuple[list[InputFrame], str]:
    """The frames of ``split`` of the configured dataset (through its reader, not the cache)."""
    dm = instantiate(cfg.data, _recursive_=False, cache=False)
    ds = dm.dataset(split)
    if need_depth:
        ds.require_depth(who)
    frames = []
    counters: dict[str, int] = {}
    for f in ds.frames:
        n = counters.get(f.sequence, 0)
        counters[f.sequence] = n + 1
        number = int(f.extra.get("frame", n))
        stamp = f"{f.extra['timestamp']:.6f}" if "timestamp" in f.extra else str(number)
        frames.append(InputFrame(Path(f.color_path), Path(f.depth_path) if need_depth and f.depth_path else None,
                                 np.asarray(f.K, np.float64), float(f.depth_scale), f.sequence, stamp, number))
    return frames, dm.reader_kind


# --------------------------------------------------------------------------------- running


class FrameFiles(Dataset):
    """Decodes frames and resizes them like the data module's cache (in DataLoader workers)."""

    def __init__(self, frames: Sequence[InputFrame], short_side: int | None):
        self.frames = list(frames)
        self.short_side = short_side

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, i: int) -> dict:
        f = self.frames[i]
        color = torch.from_numpy(load_color(f.color_path))
        depth = torch.from_numpy(load_depth(f.depth_path, f.depth_scale)) if f.depth_path is not None else None
        if depth is not None and tuple(depth.shape[-2:]) != tuple(color.shape[-2:]):
            raise DataError(f"depth file {f.depth_path} is {depth.shape[-1]}x{depth.shape[-2]} (WxH), but its colour "
                            f"image {f.color_path} is {color.shape[-1]}x{color.shape[-2]}")
        K = torch.from_numpy(np.asarray(f.K, np.float32))
        out = resize_inputs(color, depth, K, self.short_side)
        out["index"] = i
        return out


def predict_frames(reloc: Relocalizer, frames: Sequence[InputFrame], batch_size: int = 32,
                   num_workers: int = 0) -> dict[str, np.ndarray]:
    """Poses (and the uncertainty when sampling) of every frame, in order, as float64 arrays."""
    if not frames:
        raise DataError("no frames to predict")
    loader = DataLoader(FrameFiles(frames, reloc.short_side), batch_size=max(1, int(batch_size)), shuffle=False,
                        num_workers=int(num_workers), persistent_workers=False)

    def step(batch: dict) -> tuple[dict[str, np.ndarray], list[int]]:
        if not reloc.needs_depth:
            batch.pop("depth")
        return reloc.step(batch), batch["index"].tolist()

    parts: dict[str, list[np.ndarray]] = {}
    for out, index in run_batches(step, loader, reloc.device):
        if reloc.refiner is not None:  # against the map, with each frame's depth at its full resolution
            out.update(refine_batch(reloc, out["pose"], [frames[i] for i in index]))
        for k, v in out.items():
            parts.setdefault(k, []).append(v)
    return {k: np.concatenate(v) for k, v in parts.items()}


def refine_batch(reloc: Relocalizer, pose: np.ndarray, frames: Sequence[InputFrame]) -> dict[str, np.ndarray]:
    """The network's poses of ``frames`` refined by the Relocalizer's refiner (:meth:`Relocalizer.refine`), as the
    columns of ``predictions.csv``: ``pose`` (refined where accepted), ``network_*``, ``refined`` and
    ``refine_<fitness>``, ``refine_start``, ``refine_status``."""
    from reloc.refine.refiner import FITNESS_FIELDS

    r = reloc.refine(np.asarray(pose, np.float64), [torch.from_numpy(load_color(f.color_path)) for f in frames],
                     [None if f.depth_path is None else torch.from_numpy(load_depth(f.depth_path, f.depth_scale))
                      for f in frames], [torch.from_numpy(np.asarray(f.K, np.float64)) for f in frames])
    return {"pose": r["pose"], "refined": r["refined"],
            **{f"network_{k}": r["network_pose"][:, i] for i, k in enumerate(POSE_FIELDS)},
            **{f"refine_{k}": r["fitness"][k] for k in FITNESS_FIELDS},
            "refine_start": np.array(r["refine_start"], dtype=object),
            "refine_status": np.array(r["refine_status"], dtype=object)}


# --------------------------------------------------------------------------------- writing


def _fmt(v: float) -> str:
    return repr(float(v))  # the shortest text that reads back as the same float64


def pose_file_name(frame: InputFrame, several: bool) -> str:
    """Where a frame's 4x4 pose goes, relative to ``poses/``."""
    name = f"frame-{frame.number:06d}.pose.txt"
    return f"{frame.sequence}/{name}" if several else name


def _write_pose_folder(out_dir: Path, frames: Sequence[InputFrame], matrices: np.ndarray, several: bool) -> None:
    """``poses/`` built under a temporary name, then swapped in (no mix of two runs' files)."""
    final = out_dir / "poses"
    tmp = out_dir / f".poses.{uuid.uuid4().hex[:8]}.tmp"
    old = out_dir / f".poses.{uuid.uuid4().hex[:8]}.old"
    try:
        for f, T in zip(frames, matrices):
            path = tmp / pose_file_name(f, several)
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text("".join("\t".join(_fmt(v) for v in row) + "\n" for row in T))
        if final.exists():
            os.replace(final, old)
        os.replace(tmp, final)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
        shutil.rmtree(old, ignore_errors=True)


def write_predictions(out_dir: Path, frames: Sequence[InputFrame], result: dict[str, np.ndarray],
                      meta: dict | None = None) -> dict:
    """Write ``poses/``, ``predictions.csv``, ``trajectory.tum.txt`` and last ``predict.json``; returns the latter."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    pose = np.asarray(result["pose"], dtype=np.float64)
    if len(pose) != len(frames):
        raise ValueError(f"{len(pose)} poses for {len(frames)} frames")
    sequences = list(dict.fromkeys(f.sequence for f in frames))
    several = len(sequences) > 1
    matrices = pose_to_matrix(torch.from_numpy(pose)).numpy()
    _write_pose_folder(out_dir, frames, matrices, several)

    table = {"path": [str(f.color_path) for f in frames], "sequence": [f.sequence for f in frames],
             "timestamp": [f.timestamp for f in frames], **{f"pred_{k}": pose[:, i] for i, k in enumerate(POSE_FIELDS)}}
    table.update({k: result[k] for k in (*OPTIONAL_PREDICTION_COLUMNS, "depth_valid_fraction") if k in result})
    if "depth_fallback" in result:
        table["depth_fallback"] = np.asarray(result["depth_fallback"]).astype(bool).astype(int)
    if "refined" in result:  # refinement against the scene map: the network's pose beside the refined one
        table["refined"] = np.asarray(result["refined"]).astype(bool).astype(int)
        table.update({k: result[k] for k in result if k.startswith(("network_", "refine_"))})
    write_predictions_csv(out_dir / "predictions.csv", table)

    lines = [f"# camera-to-world poses predicted by reloc.predict ({(meta or {}).get('checkpoint', '')})",
             "# timestamp tx ty tz qx qy qz qw"]
    current = None
    for i, f in enumerate(frames):
        if several and f.sequence != current:
            lines.append(f"# sequence {f.sequence}")
            current = f.sequence
        x, y, z, qw, qx, qy, qz = pose[i]
        lines.append(" ".join([f.timestamp, *(_fmt(v) for v in (x, y, z, qx, qy, qz, qw))]))
    write_text(out_dir / "trajectory.tum.txt", "\n".join(lines) + "\n")

    payload = dict(meta or {})
    payload.update({"frames": len(frames), "sequences": sequences,
                    "files": {"trajectory": "trajectory.tum.txt", "predictions": "predictions.csv",
                              "poses": "poses/" + ("<sequence>/" if several else "") + "frame-XXXXXX.pose.txt"}})
    write_json(out_dir / "predict.json", payload)
    return payload


# ------------------------------------------------------------------------------------ CLI


def predict(cfg: DictConfig, overrides: list[str] | None = None) -> dict:
    """Relocalize the configured input; writes ``out_dir`` and returns the ``predict.json`` payload."""
    check_added_keys(overrides)
    check_config(cfg, "reloc.predict")
    from reloc.experiment.checkpoints import default_out_dir, find_checkpoint

    t0 = time.perf_counter()
    samples = cfg.bayesian.samples  # the options are typed: reloc.common.options.PredictOptions
    if samples < 0:
        raise ValueError(f"bayesian.samples={samples}: expected 0 (deterministic) or a number of samples")
    ckpt, _ = find_checkpoint(cfg, overrides)
    device = pick_device(cfg.trainer.get("accelerator", "auto"))
    reloc = Relocalizer.from_checkpoint(ckpt, device=device, samples=samples, dropout=cfg.bayesian.dropout,
                                        short_side=cfg.short_side, head=cfg.head, max_rows=cfg.bayesian.max_rows,
                                        backend=cfg.backend, min_valid_depth=cfg.min_valid_depth,
                                        refine="none" if cfg.get("refine") is None or not cfg.refine.get("_target_")
                                        else "auto")
    if cfg.input:
        frames, fmt = list_frames(cfg.input, cfg.input_format, need_depth=reloc.needs_depth,
                                  intrinsics=cfg.intrinsics, depth_scale=cfg.depth_scale, max_dt=cfg.max_dt)
        where = str(Path(cfg.input).expanduser().resolve())
        name = Path(where).name
    else:
        split = cfg.split
        if split not in ("test", "val", "train"):
            raise ValueError(f"split={split!r}: expected test, val or train")
        frames, fmt = dataset_frames(cfg, split, reloc.needs_depth,
                                     f"the {reloc.stage!r} checkpoint {ckpt} (depth encoding {reloc.encoding!r})")
        name, where = split, f"split {split!r} of data={cfg.data.source}"
    out_dir = Path(cfg.out_dir).expanduser() if cfg.out_dir else default_out_dir(ckpt, name, samples, prefix="predict")
    out_dir = check_writable(out_dir.resolve(), "set out_dir=... to a writable folder")
    L.seed_everything(cfg.seed, verbose=False)  # the random crops of Bayesian sampling
    log.info("predicting %d frames of %s (%s) with %s on %s", len(frames), where, fmt, reloc, device)
    tp = time.perf_counter()
    result = predict_frames(reloc, frames, batch_size=cfg.batch_size or cfg.data.get("eval_batch_size") or 32,
                            num_workers=cfg.data.num_workers if cfg.num_workers is None else cfg.num_workers)
    fps = len(frames) / max(time.perf_counter() - tp, 1e-9)
    meta = reloc.describe()
    meta.update({"input": where, "input_format": fmt, "seconds": round(time.perf_counter() - t0, 3),
                 "frames_per_second": round(fps, 2)})
    payload = write_predictions(out_dir, frames, result, meta)
    if "depth_fallback" in result and result["depth_fallback"].any():
        n = int(result["depth_fallback"].sum())
        log.warning("%d of %d frames had a valid depth in less than min_valid_depth=%g of their pixels: their poses "
                    "come from the colour stream (depth_fallback=1 in predictions.csv)", n, len(frames),
                    reloc.min_valid_depth)
    print(f"\nPredicted {len(frames)} frames of {where} with {ckpt} ({reloc.head} head, {reloc.backend_name} backend) "
          f"at {fps:.1f} frames/s (reading, decoding and relocalizing) -> {out_dir}\n", flush=True)
    return payload
