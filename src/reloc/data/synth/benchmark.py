"""Generate a rendered RGB-D relocalization benchmark in the Microsoft 7-Scenes layout.

Layout of one scene folder (what :class:`reloc.data.readers.SevenScenes` reads)::

    <scene>/TrainSplit.txt, ValSplit.txt, TestSplit.txt   lines "sequenceN" → seq-NN
    <scene>/camera-intrinsics.txt                         3x3 K (colour and depth are registered)
    <scene>/benchmark.json                                config, renderer, sequences, version
    <scene>/seq-NN/condition.txt                          normal | night | fast | dynamic
    <scene>/seq-NN/frame-XXXXXX.color.png                 8-bit RGB
    <scene>/seq-NN/frame-XXXXXX.depth.png                 16-bit millimetres, 0 = invalid
    <scene>/seq-NN/frame-XXXXXX.pose.txt                  4x4 camera-to-world, OpenCV axes

Training and validation sequences are ``normal``; each test condition gets its own sequences.
Everything is written into a temporary folder next to the destination and moved into place
with ``os.replace`` once complete, so an interrupted run never leaves a partial benchmark.
"""

from __future__ import annotations

import json
import logging
import math
import os
import shutil
import time
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from itertools import groupby
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from reloc.data.synth.config import GENERATOR_VERSION, SynthConfig
from reloc.data.synth.mesh import mesh_scene
from reloc.data.synth.people import Crowd
from reloc.data.synth.render import Renderer
from reloc.data.synth.scene import Scene, build_room
from reloc.data.synth.sensor import combine_subframes, simulate_color, simulate_depth
from reloc.data.synth.trajectory import PoseCurve, PoseListTrajectory, load_trajectory, random_room_trajectory
from reloc.common.paths import cache_root

__all__ = [
    "SequencePlan",
    "FrameData",
    "default_root",
    "build_scene",
    "plan_sequences",
    "render_frame",
    "generate",
    "ensure_benchmark",
    "read_summary",
    "format_summary",
]

log = logging.getLogger("reloc.data.synth")

#: zlib settings of the PNGs: sensor noise leaves little for LZ77 matching, so Huffman-only coding at
#: level 1 gives the smallest files (about 17% below zlib's default strategy) in the least time
_PNG = {"compress_level": 1, "compress_type": 2}  # 2 = Z_HUFFMAN_ONLY


def default_root() -> Path:
    """Where :func:`ensure_benchmark` keeps rendered benchmarks: ``cache_root()/rendered``."""
    return cache_root() / "rendered"


# -- seeds -----------------------------------------------------------------------------------------
_SCENE, _TRAJ, _PEOPLE, _FRAME = 0, 1, 2, 3


def _rng(cfg: SynthConfig, *key: int) -> np.random.Generator:
    return np.random.default_rng([int(cfg.seed) & 0xFFFFFFFF, *key])


# -- planning -------------------------------------------------------------------------------------
@dataclass
class SequencePlan:
    """One sequence to render: a camera curve sampled at ``times`` under a condition.

    ``step`` is the curve time between consecutive frames (1/fps for a normal capture, more for
    ``fast``); the exposure of frame ``k`` spans ``times[k] ± exposure·step/2`` on the curve.
    """

    number: int
    split: str
    condition: str
    curve: PoseCurve
    times: np.ndarray
    step: float
    crowd: Crowd | None = None
    source: dict = field(default_factory=dict)

    @property
    def name(self) -> str:
        return f"seq-{self.number:02d}"


def build_scene(cfg: SynthConfig) -> tuple[Scene, np.ndarray | None]:
    """The scene of ``cfg``, and for mesh scenes the trajectory file's poses."""
    if cfg.scene == "room":
        return build_room(cfg, _rng(cfg, _SCENE)), None
    poses = load_trajectory(cfg.trajectory)
    up = -poses[:, :3, 1].mean(0)  # hand-held cameras are held upright on average: up ≈ -y_cam
    if np.linalg.norm(up) < 0.3:
        raise ValueError(f"trajectory file {cfg.trajectory}: cannot infer the world's up direction (cameras not upright on average)")
    up /= np.linalg.norm(up)
    axis = np.argmax(np.abs(up))
    if abs(up[axis]) > 0.95:  # snap to the world axis it is closest to (e.g. z-up scans)
        up = np.eye(3)[axis] * np.sign(up[axis])
    return mesh_scene(cfg.mesh, up=up, gamma=cfg.mesh_gamma, name=cfg.name), poses


def _conditions_in_order(cfg: SynthConfig) -> list[str]:
    return [c for c in cfg.conditions for _ in range(cfg.test_sequences)]


def plan_sequences(cfg: SynthConfig, scene: Scene, poses: np.ndarray | None = None, renderer: Renderer | None = None) -> list[SequencePlan]:
    """Train, val and test sequences of ``cfg`` (numbered in that order from 1).

    ``poses`` are a mesh scene's trajectory file; a ``renderer`` showing ``scene`` lets the
    people of ``dynamic`` sequences be placed in free space in front of the camera.
    """
    plans = _plan_room(cfg, scene) if poses is None else _plan_mesh(cfg, poses)
    probe = (lambda T: renderer.render(T).depth) if renderer is not None else None
    for p in plans:
        if p.condition == "dynamic" and cfg.dynamic.people > 0:
            p.crowd = Crowd.plan(_rng(cfg, _PEOPLE, p.number), scene, p.curve, p.times, cfg.dynamic, cfg.fps, probe, np.asarray(cfg.K))
    return plans


def _plan_room(cfg: SynthConfig, scene: Scene) -> list[SequencePlan]:
    specs = [("train", "normal", cfg.frames_per_sequence)] * cfg.train_sequences
    specs += [("val", "normal", cfg.val_frames)] * cfg.val_sequences
    specs += [("test", c, cfg.test_frames) for c in _conditions_in_order(cfg)]
    plans = []
    if scene.camera_region is None:
        raise ValueError(f"scene {scene.name!r} has no camera region to plan room trajectories in")
    for number, (split, condition, frames) in enumerate(specs, 1):
        scale = cfg.fast.speed if condition == "fast" else 1.0
        step = scale / cfg.fps
        times = np.arange(frames) * step
        pad = step * max(cfg.fast.exposure, 0.0) + 1e-6
        curve = random_room_trajectory(_rng(cfg, _TRAJ, number), scene.camera_region, -pad, times[-1] + pad, cfg.motion, scene.up)
        plans.append(SequencePlan(number, split, condition, curve, times, step, source={"trajectory": "spline", "speed_factor": scale}))
    return plans


def _plan_mesh(cfg: SynthConfig, poses: np.ndarray) -> list[SequencePlan]:
    b = cfg.blocks
    n_blocks = len(poses) // b.size
    if n_blocks < b.holdout_every:
        raise ValueError(
            f"trajectory file {cfg.trajectory}: {len(poses)} poses make {n_blocks} blocks of synth.blocks.size={b.size}; "
            f"at least synth.blocks.holdout_every={b.holdout_every} blocks are needed (lower blocks.size)"
        )
    held = [k for k in range(n_blocks) if k % b.holdout_every == b.holdout_every - 1]
    train_runs = [list(run) for is_held, run in groupby(range(n_blocks), key=lambda k: k in held) if not is_held]
    tests = _conditions_in_order(cfg)
    if len(held) < cfg.val_sequences + (1 if tests else 0):
        raise ValueError(
            f"trajectory file {cfg.trajectory}: {len(held)} held-out blocks cannot hold {cfg.val_sequences} validation "
            f"sequence(s) and the test sequences; lower synth.blocks.size or synth.blocks.holdout_every"
        )
    val_blocks, test_blocks = held[: cfg.val_sequences], held[cfg.val_sequences :]
    curve = PoseListTrajectory(poses, cfg.fps)
    dt = 1.0 / cfg.fps
    plans: list[SequencePlan] = []

    def add(split: str, condition: str, blocks: list[int]) -> None:
        first, last = blocks[0] * b.size, (blocks[-1] + 1) * b.size - 1
        if split == "train":  # keep training frames ``gap`` poses away from held-out blocks
            first += b.gap if blocks[0] - 1 in held else 0
            last -= b.gap if blocks[-1] + 1 in held else 0
            if last < first:
                raise ValueError(f"synth.blocks.gap={b.gap} leaves no training poses in blocks {blocks} of {b.size} poses")
        stride = b.stride * (cfg.fast.speed if condition == "fast" else 1)
        idx = first + np.arange(int(math.floor((last - first) / stride)) + 1) * stride
        plans.append(
            SequencePlan(len(plans) + 1, split, condition, curve, idx * dt, stride * dt,
                         source={"trajectory": str(cfg.trajectory), "poses": [int(first), int(last)], "stride": float(stride)})
        )

    for run in train_runs:
        add("train", "normal", run)
    for k in val_blocks:
        add("val", "normal", [k])
    for i, condition in enumerate(tests):
        add("test", condition, [test_blocks[i % len(test_blocks)]])
    return plans


# -- rendering a frame ---------------------------------------------------------------------------
@dataclass
class FrameData:
    """What the renderer produced for one frame, before the sensor models (picklable arrays)."""

    pose: np.ndarray  # (4, 4) camera-to-world of the frame (centre of the exposure)
    radiance: np.ndarray  # (H, W, 3) linear, averaged over the exposure
    depth: np.ndarray  # (H, W) exact z (mean over the exposure)
    cos_incidence: np.ndarray  # (H, W)
    motion_invalid: np.ndarray | None = None  # depth pixels lost to motion


def render_frame(renderer: Renderer, cfg: SynthConfig, plan: SequencePlan, k: int, condition: str | None = None, people: bool = True) -> FrameData:
    """Render frame ``k`` of ``plan`` (``condition`` overrides the plan's, e.g. a sharp ``normal`` twin)."""
    condition = condition or plan.condition
    t = float(plan.times[k])
    pose = plan.curve.poses(np.array([t]))[0]
    crowd = plan.crowd if people else None
    real_t = float(plan.times[0]) + k / cfg.fps  # the people's clock (the curve's, unless sped up)
    if condition != "fast" or cfg.fast.subframes <= 1 or cfg.fast.exposure <= 0:
        out = renderer.render(pose, crowd.geometry(real_t) if crowd else None)
        return FrameData(pose, out.radiance, out.depth, out.cos_incidence)
    n = cfg.fast.subframes
    offsets = (np.arange(n) + 0.5) / n - 0.5  # centres of n equal slices of the exposure
    sub_poses = plan.curve.poses(t + offsets * cfg.fast.exposure * plan.step)
    outs = [renderer.render(T, crowd.geometry(real_t + offsets[j] * cfg.fast.exposure / cfg.fps) if crowd else None)
            for j, T in enumerate(sub_poses)]
    radiance = sum((o.radiance for o in outs[1:]), outs[0].radiance.astype(np.float64))
    z, invalid = combine_subframes([o.depth for o in outs], cfg.fast.depth_disagreement)
    return FrameData(pose, (radiance / n).astype(np.float32), z, np.min([o.cos_incidence for o in outs], axis=0), invalid)


def _post(cfg: SynthConfig, condition: str, frame: FrameData, rng: np.random.Generator, seq_dir: Path, k: int) -> float:
    """The sensor models of ``condition`` applied to a rendered frame, written as frame ``k`` (on a worker thread)."""
    light, gain = (cfg.night.light, cfg.night.gain) if condition == "night" else (1.0, 1.0)
    color = simulate_color(frame.radiance, cfg.sensor, rng, light=light, gain=gain)
    noise_scale = cfg.fast.depth_noise_scale if condition == "fast" else 1.0
    depth = simulate_depth(frame.depth, frame.cos_incidence, cfg.sensor, rng, noise_scale=noise_scale, invalid=frame.motion_invalid)
    return _write_frame(seq_dir, k, color, depth, frame.pose)


def _matrix_text(M, spec: str) -> str:
    """A matrix as 7-Scenes writes poses and intrinsics: each number formatted with ``spec``, tab separated."""
    return "".join("\t".join(format(v, spec) for v in row) + "\t\n" for row in np.asarray(M, np.float64))


def _write_frame(folder: Path, k: int, color: np.ndarray, depth: np.ndarray, pose: np.ndarray) -> float:
    stem = folder / f"frame-{k:06d}"
    Image.fromarray(color, "RGB").save(f"{stem}.color.png", **_PNG)
    Image.fromarray(depth).save(f"{stem}.depth.png", **_PNG)
    with open(f"{stem}.pose.txt", "w", encoding="ascii", newline="\n") as fh:
        fh.write(_matrix_text(pose, "15.7e"))
    return float((depth > 0).mean())


# -- the benchmark -------------------------------------------------------------------------------
def _split_file(numbers: list[int], what: str) -> str:
    lines = [f"# {what}, rendered by reloc.data.synth"] + [f"sequence{n}" for n in numbers]
    return "\n".join(lines) + "\n"


def _clean_stale(out: Path, folder: str) -> None:
    """Remove temp folders of this benchmark left by processes that no longer run."""
    for p in out.glob(f".{folder}.partial-*"):
        try:
            pid = int(p.name.rsplit("-", 1)[1])
        except ValueError:
            continue
        try:
            os.kill(pid, 0)
            alive = pid != os.getpid()
        except ProcessLookupError:
            alive = False
        except PermissionError:
            alive = True
        if not alive:
            shutil.rmtree(p, ignore_errors=True)


def generate(cfg: Any, out: str | os.PathLike) -> Path:
    """Render the benchmark of ``cfg`` into ``out/<name>-<hash>`` and return that scene folder.

    ``cfg`` is a :class:`SynthConfig`, a dict or a ``DictConfig`` with its keys. An existing
    folder of the same name is replaced. The output is deterministic for a config.
    """
    cfg = SynthConfig.coerce(cfg)
    out = Path(out).expanduser()
    out.mkdir(parents=True, exist_ok=True)
    folder = cfg.folder_name()
    dest = out / folder
    _clean_stale(out, folder)
    tmp = out / f".{folder}.partial-{os.getpid()}"  # a leftover of this pid was just cleaned up as stale
    tmp.mkdir()
    start = time.perf_counter()
    try:
        meta = _render_benchmark(cfg, tmp)
        meta["scene_folder"] = folder
        (tmp / "benchmark.json").write_text(json.dumps(meta, indent=2, sort_keys=False) + "\n", encoding="utf-8")
        old = out / f".{folder}.old-{os.getpid()}"
        if dest.exists():
            os.replace(dest, old)
        os.replace(tmp, dest)
        shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    frames = sum(s["frames"] for s in meta["sequences"])
    log.info("rendered benchmark %s: %d sequences, %d frames in %.1f s", dest, len(meta["sequences"]), frames, time.perf_counter() - start)
    return dest


def _render_benchmark(cfg: SynthConfig, folder: Path) -> dict:
    t0 = time.perf_counter()
    scene, poses = build_scene(cfg)
    K = np.asarray(cfg.K)
    seq_meta = []
    with Renderer(cfg.width, cfg.height, K, far=max(100.0, 4 * cfg.sensor.max_depth)) as renderer, ThreadPoolExecutor(max_workers=2) as pool:
        renderer.set_scene(scene)
        plans = plan_sequences(cfg, scene, poses, renderer)
        log.info(
            "rendering %s (%s, %dx%d): %s", cfg.name, cfg.scene, cfg.width, cfg.height,
            ", ".join(f"{p.name} {p.split}/{p.condition} {len(p.times)} frames" for p in plans),
        )
        log.debug("scene built and planned in %.2f s (%s)", time.perf_counter() - t0, scene.info)
        for plan in plans:
            ts = time.perf_counter()
            seq_dir = folder / plan.name
            seq_dir.mkdir()
            (seq_dir / "condition.txt").write_text(plan.condition + "\n", encoding="ascii")
            pending: deque[Future] = deque()
            valid: list[float] = []
            for k in range(len(plan.times)):
                frame = render_frame(renderer, cfg, plan, k)
                rng = _rng(cfg, _FRAME, plan.number, k)
                pending.append(pool.submit(_post, cfg, plan.condition, frame, rng, seq_dir, k))
                while len(pending) > 6:
                    valid.append(pending.popleft().result())
            valid += [f.result() for f in pending]
            seq_meta.append({
                "name": plan.name,
                "split": plan.split,
                "condition": plan.condition,
                "frames": len(plan.times),
                "depth_valid_fraction": round(float(np.mean(valid)), 4),
                "source": plan.source,
            })
            log.info("  %s %-5s %-7s %4d frames, depth valid %.1f%%, %.1f s", plan.name, plan.split, plan.condition,
                     len(plan.times), 100 * np.mean(valid), time.perf_counter() - ts)
        renderer_info = dict(renderer.info)
    by_split = {s: [p.number for p in plans if p.split == s] for s in ("train", "val", "test")}
    (folder / "TrainSplit.txt").write_text(_split_file(by_split["train"], "training sequences (normal)"), encoding="ascii")
    if by_split["val"]:  # the reader falls back to the test split when there is no ValSplit.txt
        (folder / "ValSplit.txt").write_text(_split_file(by_split["val"], "validation sequences (normal)"), encoding="ascii")
    (folder / "TestSplit.txt").write_text(_split_file(by_split["test"], "test sequences, one condition each (see seq-XX/condition.txt)"), encoding="ascii")
    (folder / "camera-intrinsics.txt").write_text(_matrix_text(cfg.K, " .8e"), encoding="ascii")
    return {
        "generator": "reloc.data.synth",
        "version": GENERATOR_VERSION,
        "config_hash": cfg.config_hash(),
        "config": cfg.to_dict(),
        "renderer": renderer_info,
        "scene": dict(scene.info),
        "camera": {"width": cfg.width, "height": cfg.height, "K": cfg.K, "registered": True, "axes": "opencv"},
        "depth": {"units": "millimetres", "scale": 1000.0, "invalid": 0, "range_m": [cfg.sensor.min_depth, cfg.sensor.max_depth]},
        "splits": {s: [f"seq-{n:02d}" for n in v] for s, v in by_split.items()},
        "sequences": seq_meta,
    }

def benchmark_folder(cfg: Any, root: Path | None = None) -> Path:
    """Where :func:`ensure_benchmark` keeps the benchmark of ``cfg`` (rendered or not yet)."""
    cfg = SynthConfig.coerce(cfg)
    return (Path(root).expanduser() if root is not None else default_root()) / cfg.folder_name()


def ensure_benchmark(cfg: Any, root: Path | None = None) -> Path:
    """The scene folder of ``cfg`` under ``root`` (default :func:`default_root`), rendering it if absent.

    The folder is ``<name>-<hash of the config>`` (:func:`benchmark_folder`), so a changed config renders a new
    benchmark and an unchanged one is reused.
    """
    cfg = SynthConfig.coerce(cfg)
    root = Path(root).expanduser() if root is not None else default_root()
    dest = benchmark_folder(cfg, root)
    if (dest / "benchmark.json").is_file():
        log.debug("rendered benchmark %s exists, reusing it", dest)
        return dest
    log.info("rendered benchmark %s is missing: generating it", dest)
    try:
        return generate(cfg, root)
    except OSError:
        if (dest / "benchmark.json").is_file():  # another process finished it first
            return dest
        raise


def read_summary(scene_folder: str | os.PathLike) -> dict:
    """The ``benchmark.json`` of a rendered scene folder."""
    return json.loads((Path(scene_folder) / "benchmark.json").read_text(encoding="utf-8"))


def format_summary(scene_folder: str | os.PathLike, seconds: float | None = None) -> str:
    """A human-readable summary: folder, sequences per split with condition and frames, depth validity."""
    meta = read_summary(scene_folder)
    lines = [f"rendered benchmark: {scene_folder}", f"  scene: {meta['scene'].get('kind')} {meta['config']['name']}, "
             f"{meta['camera']['width']}x{meta['camera']['height']}, renderer {meta['renderer'].get('GL_RENDERER')}"]
    for split in ("train", "val", "test"):
        seqs = [s for s in meta["sequences"] if s["split"] == split]
        if seqs:
            lines += [f"  {split}:"] + [f"    {s['name']}  {s['condition']:<8} {s['frames']:5d} frames  "
                                        f"depth valid {100 * s['depth_valid_fraction']:5.1f}%" for s in seqs]
    total = sum(s["frames"] for s in meta["sequences"])
    lines.append(f"  total: {total} frames" + (f" in {seconds:.1f} s" if seconds is not None else ""))
    return "\n".join(lines)
