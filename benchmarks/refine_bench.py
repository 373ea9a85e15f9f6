"""Refinement benchmark: the registration library choice (small_gicp against Open3D) and the Relocalizer's rate with
refinement, on the real frames of a TUM RGB-D recording.

The recording is split by time as ``data=tum_blocks`` splits it (every 4th block of 20 frames held out, 2-frame
gaps); the map is built from its training frames with the default ``refine.map`` settings. Every held-out frame is
started from its ground truth moved by 0.25 m and turned by 12 degrees in a random direction (the network's typical
error on the rendered benchmark), then:

- **small_gicp**: the project's refiner (``conf/refine/gicp.yaml``: GICP coarse levels on the map's points, VGICP
  fine levels; the visual starts from ORB/PnP are counted apart), one start; and the same with the earlier default's
  coarse levels (VGICP on 0.5 / 0.25 m voxel maps);
- **Open3D**: ``registration_generalized_icp`` with the same correspondence distances (0.5 / 0.25 / 0.1 / 0.04 m)
  and voxel sizes, on the same map and the same starts (only when ``open3d`` imports);

each reporting the share within 5 cm / 5 degrees, the median errors and the time per frame on one thread. Then
:func:`reloc.refine.frames.refine_frames` (the loop of every evaluation) over the held-out frames in one process
against ``refine.workers: auto`` (one forked process per core), checking that the poses are bit-identical; then the
rate of ``Relocalizer.predict`` on a 640x480 frame: the network alone (an EfficientNet-Lite0 dual-stream network at
the default size, ONNX Runtime on the CPU) against the network plus :meth:`Refiner.refine` from the four starts a
trained network gives (its three heads and the visual start; here the perturbed ground truth three times), in the
same run.

    python benchmarks/refine_bench.py --root ../shared/data/rgbd_dataset_freiburg1_rpy [--out docs/benchmarks.md]
    python benchmarks/refine_bench.py --quick        # the analytic room of the tests (no data needed)
"""

from __future__ import annotations

import argparse
import datetime
import math
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
SECTION = "## Refinement: registration library and rate"


def perturbed(pose: np.ndarray, metres: float, degrees: float, rng: np.random.Generator) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    from reloc.common.geometry import matrix_to_pose, pose_to_matrix

    T = pose_to_matrix(torch.from_numpy(np.asarray(pose, np.float64))).numpy()
    axis, step = rng.normal(size=3), rng.normal(size=3)
    T[:3, :3] = T[:3, :3] @ Rotation.from_rotvec(axis / np.linalg.norm(axis) * math.radians(degrees)).as_matrix()
    T[:3, 3] += metres * step / np.linalg.norm(step)
    return matrix_to_pose(torch.from_numpy(T)).numpy()


def errors(pose, gt) -> tuple[float, float]:
    from reloc.common.geometry import pose_errors

    pe, oe = pose_errors(torch.from_numpy(np.asarray(pose, np.float64))[None], torch.from_numpy(np.asarray(gt))[None])
    return float(pe), float(oe)


def summary(errs: list[tuple[float, float]], times: list[float]) -> dict:
    e = np.array(errs)
    return {"n": len(e), "recall": float(np.mean((e[:, 0] <= 0.05) & (e[:, 1] <= 5.0))),
            "median_m": float(np.median(e[:, 0])), "median_deg": float(np.median(e[:, 1])),
            "ms": 1000 * float(np.mean(times))}


def open3d_gicp(scene, depth, K, start, refiner):
    """Open3D's generalized ICP through the same levels from ``start``; returns the pose or ``None`` (no open3d)."""
    try:
        import open3d as o3d
    except ImportError:
        return None
    from reloc.common.geometry import matrix_to_pose, pose_to_matrix
    from reloc.refine.scene_map import backproject

    if not hasattr(scene, "_o3d"):
        target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(scene.points.astype(np.float64)))
        target.estimate_covariances(o3d.geometry.KDTreeSearchParamKNN(refiner.neighbors))
        scene._o3d = target
    stride = max(1, int(round(refiner.stride * depth.shape[1] / 640.0)))
    xyz, _ = backproject(depth, K, stride, refiner.map_settings.max_depth)
    T = pose_to_matrix(torch.from_numpy(np.asarray(start, np.float64))).numpy()
    levels = [(refiner.coarse_voxel, d) for d in refiner.coarse] + [(refiner.fine_voxel, d) for d in refiner.fine]
    clouds = {}
    for voxel, dist in levels:
        if voxel not in clouds:
            src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz)).voxel_down_sample(voxel)
            src.estimate_covariances(o3d.geometry.KDTreeSearchParamKNN(refiner.neighbors))
            clouds[voxel] = src
        T = o3d.pipelines.registration.registration_generalized_icp(
            clouds[voxel], scene._o3d, dist, T,
            o3d.pipelines.registration.TransformationEstimationForGeneralizedICP(),
            o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=refiner.iterations)).transformation
    return matrix_to_pose(torch.from_numpy(np.asarray(T))).numpy()


def frames_of(args):
    """``(training frames, held-out frames, source)``: the TUM recording's time-block split, or the analytic room."""
    if args.quick:
        sys.path.insert(0, str(ROOT / "tests"))
        import tempfile

        from refine_scenes import matrix, rotation, training_views, write_frame

        folder = Path(tempfile.mkdtemp(prefix="reloc-refine-bench-"))
        train = [write_frame(folder / "train", i, T) for i, T in enumerate(training_views())]
        test = [write_frame(folder / "test", i, matrix(np.array([1.9, 1.4, 1.3]), rotation(yaw, -10)))
                for i, yaw in enumerate(range(60, 360, 90))]
        return train, test, "tum"
    from reloc.data.readers import TUM_TIME_BLOCKS, build_dataset

    blocks = dict(TUM_TIME_BLOCKS)
    train = build_dataset("tum", args.root, "train", time_blocks=blocks).frames
    test = build_dataset("tum", args.root, "test", time_blocks=blocks).frames
    return train, test[:: args.every], "tum"


def run(args) -> str:
    from hydra import compose, initialize_config_dir

    from reloc.common.paths import CONF_DIR
    from reloc.refine.frames import build_refiner, frame_inputs, measure_free_space_floor
    from reloc.common.geometry import matrix_to_pose, pose_to_matrix
    from reloc.refine.refiner import AcceptRule
    from reloc.refine.scene_map import build_map

    torch.set_num_threads(2)
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose(config_name="train")
    refiner = build_refiner(cfg.refine)
    train, test, source = frames_of(args)
    t0 = time.perf_counter()
    scene = build_map(train, {**refiner.map_settings.as_dict(), **({"frame_step": 1} if args.quick else {})},
                      source=source)
    build_s = time.perf_counter() - t0
    refiners = {}
    earlier = {"coarse_method": "vgicp", "coarse": [0.5, 0.25]}  # the refiner's coarse levels before 2026-12-21 evening
    for name, levels in (("small_gicp", {}), ("small_gicp, VGICP coarse levels", earlier)):
        refiners[name] = build_refiner({**cfg.refine, "map": scene.meta["settings"], **levels})
        refiners[name].accept = AcceptRule(inlier_fraction=0.0, margin=-1.0)  # registration only: all accepted
        refiners[name].use_map(scene)
    refiner = refiners["small_gicp"]
    measure_free_space_floor(refiner, train)
    refiners["small_gicp, VGICP coarse levels"].free_space_floor = refiner.free_space_floor
    rng = np.random.default_rng(0)
    starts = [perturbed(f.pose, 0.25, 12.0, rng) for f in test]
    rows = {}
    for name in (*refiners, "Open3D"):
        errs, times = [], []
        for f, s in zip(test, starts):
            depth, K, color = frame_inputs(f, False)
            t = time.perf_counter()
            if name in refiners:
                r = refiners[name].refine(depth, K, {"start": s})
                pose = r.registered if r.registered is not None else s
            else:
                pose = open3d_gicp(scene, depth, K, s, refiner)
                if pose is None:
                    break
            times.append(time.perf_counter() - t)
            errs.append(errors(pose, f.pose))
        if errs:
            rows[name] = summary(errs, times)
    # where the coarse levels themselves leave a frame: started at its ground truth, the share still within 5 cm / 5°
    # after the coarse levels alone (a level that moves a right pose is biased, not merely slow)
    kept = {}
    for name, ref in refiners.items():
        hits = []
        for f in test:
            depth, K, _ = frame_inputs(f, False)
            (coarse, _), _ = ref.source(depth, K)
            if coarse is not None:
                T0 = pose_to_matrix(torch.as_tensor(np.asarray(f.pose, np.float64))).numpy()
                T = ref._coarse(coarse, T0).T_target_source
                hits.append(errors(matrix_to_pose(torch.from_numpy(np.ascontiguousarray(T))).numpy(), f.pose))
        kept[name] = float(np.mean([(pe <= 0.05) & (oe <= 5.0) for pe, oe in hits])) if hits else math.nan
    # a dataset's frames registered by refine_frames (an evaluation's loop) in one process, then in one per core
    from reloc.refine import frames as frames_mod

    procs, same = {}, True
    for workers in (1, refiner.workers):
        frames_mod._DONE.clear()  # nothing reused from an earlier call
        refiner.workers = workers
        t = time.perf_counter()
        out = frames_mod.refine_frames(refiner, test, {"start": np.stack(starts)})
        procs[workers] = time.perf_counter() - t
        if workers == 1:
            first = out
        else:
            same = all(a.pose.tobytes() == b.pose.tobytes() for a, b in zip(first, out))
    # the Relocalizer's rate on a 640x480 frame: the network alone, then with refinement from four starts
    from reloc.inference.relocalizer import Relocalizer

    sys.path.insert(0, str(ROOT / "benchmarks"))
    from latency import build_module

    module = build_module((96, 128), "efficientnet_lite0" if not args.quick else "tiny")
    reloc = Relocalizer(module, short_side=112, device="cpu", backend="auto")
    f = test[0]
    depth, K, color = frame_inputs(f, True)
    rgb = np.ascontiguousarray(np.asarray(color).transpose(1, 2, 0)) if color is not None else \
        np.zeros((*depth.shape, 3), np.uint8)
    for _ in range(3):
        reloc.predict(rgb, depth, K)
    n = args.runs
    t = time.perf_counter()
    for _ in range(n):
        reloc.predict(rgb, depth, K)
    net_s = (time.perf_counter() - t) / n
    refiner_visual = build_refiner({**cfg.refine, "map": scene.meta["settings"]}).use_map(scene)
    refiner_visual.accept, refiner_visual.free_space_floor = refiner.accept, refiner.free_space_floor
    frames = [(frame_inputs(f, True), s) for f, s in list(zip(test, starts))[:n]]  # n real frames, read first
    t = time.perf_counter()
    for (d, Kf, c), s in frames:
        rgb_f = np.ascontiguousarray(np.asarray(c).transpose(1, 2, 0)) if c is not None else rgb
        reloc.predict(rgb_f, d, Kf)
        refiner_visual.refine(d, Kf, {"fused": s, "color": s, "depth": s}, color=c)
    both_s = (time.perf_counter() - t) / len(frames)
    lines = [SECTION, "",
             f"`python benchmarks/refine_bench.py {'--quick' if args.quick else '--root ' + str(args.root)}` on "
             f"{platform.processor() or platform.machine()} ({torch.get_num_threads()} threads), "
             f"{datetime.date.today()}: {len(test)} held-out frames ({depth.shape[1]}x{depth.shape[0]}), map of "
             f"{len(train)} training frames ({len(scene)} points, {scene.meta['keypoints']} keypoints) built in "
             f"{build_s:.1f} s; starts 0.25 m / 12 degrees off the ground truth.", "",
             "| library | within 5 cm / 5° | median | ms per frame (1 thread) | started at the ground truth: "
             "within 5 cm / 5° after the coarse levels |", "|---|---|---|---|---|"]
    for name, r in rows.items():
        stay = f"{kept[name]:.1%}" if name in kept else "–"
        lines.append(f"| {name} | {r['recall']:.1%} | {100 * r['median_m']:.2f} cm / {r['median_deg']:.2f}° | "
                     f"{r['ms']:.1f} | {stay} |")
    lines += ["", f"| refine_frames over the {len(test)} held-out frames (one start each) | s | speed-up |",
              "|---|---|---|"]
    for workers, sec in procs.items():
        lines.append(f"| {workers} process{'es' if workers > 1 else ''} | {sec:.1f} | "
                     f"{procs[1] / sec:.2f}x{'' if workers == 1 else ', poses bit-identical' if same else ', POSES DIFFER'} |")
    lines += ["", "| Relocalizer.predict on one frame | ms | Hz |", "|---|---|---|",
              f"| network alone ({reloc.backend_name}) | {1000 * net_s:.1f} | {1 / net_s:.1f} |",
              f"| network + refinement, mean over {len(frames)} held-out frames (three heads' starts, visual start; global "
              f"starts where no head explains the frame) | "
              f"{1000 * both_s:.1f} | {1 / both_s:.1f} |", ""]
    return "\n".join(lines)


def main(argv=None) -> str:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", type=Path, default=ROOT.parent / "shared/data/rgbd_dataset_freiburg1_rpy",
                    help="a TUM RGB-D recording (default: ../shared/data/rgbd_dataset_freiburg1_rpy)")
    ap.add_argument("--every", type=int, default=1, help="every n-th held-out frame")
    ap.add_argument("--runs", type=int, default=20, help="timed Relocalizer calls")
    ap.add_argument("--quick", action="store_true", help="the analytic room of the tests, tiny network")
    ap.add_argument("--out", type=Path, default=None, help="write the section into this Markdown file")
    args = ap.parse_args(argv)
    if args.quick:
        args.runs = 2
    elif not args.root.is_dir():
        ap.error(f"--root {args.root}: no such folder (a TUM RGB-D recording)")
    text = run(args)
    print(text)
    if args.out:
        from reloc.common.atomic import write_text

        old = args.out.read_text() if args.out.is_file() else ""
        if SECTION in old:
            a = old.index(SECTION)
            b = old.find("\n## ", a + len(SECTION))
            old = old[:a] + old[b + 1:] if b >= 0 else old[:a]
        write_text(args.out, old.rstrip() + "\n\n" + text)
    return text


if __name__ == "__main__":
    main()
