"""reloc.data.synth: the rendered benchmark (layout, determinism, geometry, conditions, errors)."""

from __future__ import annotations

import importlib
import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from omegaconf import OmegaConf
from PIL import Image

from reloc.data.synth import EGL_HELP, SynthConfig, ensure_benchmark, generate
gen_mod = importlib.import_module("reloc.data.synth.benchmark")
from reloc.data.synth.config import CONDITIONS
from reloc.data.synth.benchmark import build_scene, plan_sequences, render_frame
from reloc.data.synth.mesh import load_ply_mesh
from reloc.data.synth.render import Renderer, create_egl_context
from reloc.data.synth.scene import build_room, plane_scene
from reloc.data.synth.sensor import depth_sigma, ray_directions, simulate_color, simulate_depth
from reloc.data.synth.trajectory import PoseListTrajectory, load_trajectory
from reloc.common.paths import CONF_DIR

REPLICA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "replica-office0"
if not REPLICA.is_dir():
    REPLICA = Path("/work/shared/data/replica-office0")

K_TINY = np.array([[58.5, 0, 32.0], [0, 58.5, 24.0], [0, 0, 1.0]])
TINY = {
    "width": 64,
    "height": 48,
    "fx": 58.5,
    "fy": 58.5,
    "cx": 32.0,
    "cy": 24.0,
    "train_sequences": 1,
    "frames_per_sequence": 3,
    "val_frames": 2,
    "test_frames": 2,
    "room": {"texels_per_metre": 32, "furniture": 4},
    "fast": {"subframes": 3},
}


def _egl_ok() -> bool:
    try:
        create_egl_context().release()
        return True
    except RuntimeError:
        return False


EGL = _egl_ok()
render = [pytest.mark.render, pytest.mark.skipif(not EGL, reason=f"no EGL context: {EGL_HELP}")]


def needs_egl(f):
    for m in render:
        f = m(f)
    return f


def _tree(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def tiny_bench(tmp_path_factory) -> Path:
    return generate(TINY, tmp_path_factory.mktemp("bench"))


# --------------------------------------------------------------------------------- layout
@needs_egl
def test_layout_and_file_formats(tiny_bench: Path):
    root = tiny_bench
    cfg = SynthConfig.coerce(TINY)
    assert root.name == cfg.folder_name() and root.name.startswith("room-")
    meta = json.loads((root / "benchmark.json").read_text())
    assert meta["version"] and meta["renderer"]["backend"] == "moderngl-egl"
    assert meta["config"] == cfg.to_dict()
    seqs = {s["name"]: s for s in meta["sequences"]}
    assert [s["split"] for s in meta["sequences"]] == ["train", "val"] + ["test"] * len(CONDITIONS)

    def split(name):
        lines = [ln for ln in (root / name).read_text().splitlines() if ln and not ln.startswith("#")]
        return [f"seq-{int(ln.removeprefix('sequence')):02d}" for ln in lines]

    assert split("TrainSplit.txt") == ["seq-01"] and split("ValSplit.txt") == ["seq-02"]
    assert split("TestSplit.txt") == ["seq-03", "seq-04", "seq-05", "seq-06"]
    conditions = [(root / s / "condition.txt").read_text().strip() for s in split("TestSplit.txt")]
    assert conditions == list(CONDITIONS)
    assert (root / "seq-01" / "condition.txt").read_text().strip() == "normal"
    K = np.loadtxt(root / "camera-intrinsics.txt")
    np.testing.assert_allclose(K, K_TINY)
    for name, s in seqs.items():
        frames = sorted((root / name).glob("frame-*.color.png"))
        assert len(frames) == s["frames"] == (3 if s["split"] == "train" else 2)
        for f in frames:
            color = Image.open(f)
            assert color.mode == "RGB" and color.size == (64, 48)
            assert np.asarray(color).dtype == np.uint8
            depth = Image.open(str(f).replace(".color.png", ".depth.png"))
            d = np.asarray(depth)
            assert depth.mode == "I;16" and d.dtype == np.uint16 and d.shape == (48, 64)
            assert 0.2 < (d > 0).mean() <= 1.0 and d.max() <= 6000 + 100
            T = np.loadtxt(str(f).replace(".color.png", ".pose.txt"))
            assert T.shape == (4, 4)
            np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6)
            np.testing.assert_allclose(T[3], [0, 0, 0, 1])
    assert not list(root.parent.glob(".*partial*"))


@needs_egl
def test_seven_scenes_reader_loads_it(tiny_bench: Path):
    readers = pytest.importorskip("reloc.data.readers")
    if not hasattr(readers, "SevenScenes"):
        pytest.skip("reloc.data.readers.SevenScenes not available")
    test = readers.SevenScenes(tiny_bench, split="test")
    assert sorted(test.conditions) == sorted(CONDITIONS)
    sample = readers.SevenScenes(tiny_bench, split="val")[0]
    assert sample["color"].shape == (3, 48, 64) and sample["depth"].shape == (1, 48, 64)
    assert sample["condition"] == "normal" and sample["sequence"] == "seq-02"


@needs_egl
def test_generation_is_deterministic(tiny_bench: Path, tmp_path):
    again = generate(TINY, tmp_path)
    assert again.name == tiny_bench.name
    a, b = _tree(tiny_bench), _tree(again)
    assert a.keys() == b.keys()
    different = [k for k in a if a[k] != b[k]]
    assert not different, f"files differ between two generations: {different[:5]}"


@needs_egl
def test_ensure_benchmark_reuses_and_rehashes(tmp_path, monkeypatch):
    cfg = {**TINY, "conditions": ["normal"], "val_sequences": 0}
    first = ensure_benchmark(cfg, tmp_path)
    assert (first / "benchmark.json").is_file() and not (first / "ValSplit.txt").exists()

    def fail(*a, **k):
        raise AssertionError("ensure_benchmark must reuse an existing benchmark")

    monkeypatch.setattr(gen_mod, "generate", fail)
    assert ensure_benchmark(OmegaConf.create(cfg), tmp_path) == first
    other = SynthConfig.coerce({**cfg, "seed": 1})
    assert other.folder_name() != first.name
    assert SynthConfig.coerce({**cfg, "sensor": {"max_depth": 5.0}}).folder_name() != first.name


def test_ensure_benchmark_default_root_is_the_cache():
    from reloc.data.synth import default_root
    from reloc.common.paths import cache_root

    assert default_root() == cache_root() / "rendered"


@needs_egl
def test_interrupted_generation_leaves_nothing(tmp_path, monkeypatch):
    calls = {"n": 0}
    real = gen_mod._write_frame

    def flaky(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 4:
            raise OSError("disk full (simulated)")
        return real(*args, **kwargs)

    monkeypatch.setattr(gen_mod, "_write_frame", flaky)
    with pytest.raises(OSError, match="simulated"):
        generate({**TINY, "conditions": ["normal"]}, tmp_path)
    assert list(tmp_path.iterdir()) == []


# ------------------------------------------------------------------------------- geometry
@needs_egl
def test_projection_matches_pinhole_K_exactly():
    """A tilted plane: rendered z must equal d / (n · K⁻¹(u, v, 1)) at every pixel centre."""
    K = np.array([[61.0, 0, 30.3], [0, 57.0, 25.7], [0, 0, 1]])
    n = np.array([0.25, -0.35, -1.0])
    n /= np.linalg.norm(n)
    with Renderer(64, 48, K) as r:
        r.set_scene(plane_scene(2.0, n))
        out = r.render(np.eye(4))
    v, u = np.mgrid[0:48, 0:64].astype(np.float64)
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T
    z_true = -2.0 / (rays @ n)
    np.testing.assert_allclose(out.depth, z_true, rtol=1e-5)
    cos_true = np.abs(rays @ n) / np.linalg.norm(rays, axis=-1)
    np.testing.assert_allclose(out.cos_incidence, cos_true, atol=1e-4)
    assert np.allclose(out.radiance, out.radiance[0, 0])  # unlit plane


@needs_egl
def test_image_orientation_x_right_y_down():
    """A small square at camera-frame (x, y, z) must appear around pixel K·(x, y, z) (v grows downwards)."""
    from reloc.data.synth.scene import GeometryBuilder, Lighting, Material, Scene

    b = GeometryBuilder()
    c = np.array([0.4, -0.3, 2.0])
    h = 0.05
    mat = Material("white", np.full((2, 2, 3), 255, np.uint8), lit=False)
    b.add_quad(mat, [c + [-h, h, 0], c + [h, h, 0], c + [h, -h, 0], c + [-h, -h, 0]])
    scene = Scene("square", b.build(), Lighting(), up=np.array([0, -1.0, 0]), floor_height=-5)
    with Renderer(64, 48, K_TINY) as r:
        r.set_scene(scene)
        out = r.render(np.eye(4))
    vs, us = np.nonzero(out.depth > 0)
    u_exp, v_exp = (K_TINY @ (c / c[2]))[:2]
    assert abs(us.mean() - u_exp) < 0.5 and abs(vs.mean() - v_exp) < 0.5
    assert v_exp < 24  # y < 0 is up: above the principal point


@needs_egl
def test_room_depth_unprojects_onto_room_surfaces():
    cfg = SynthConfig.coerce(TINY)
    scene, _ = build_scene(cfg)
    plans = plan_sequences(cfg, scene)
    rays = ray_directions(K_TINY, 48, 64) / ray_directions(K_TINY, 48, 64)[..., 2:]
    s_exact = SynthConfig.coerce({**TINY, "sensor": {"depth_noise": False, "dropout": 0.0}}).sensor
    with Renderer(64, 48, K_TINY) as r:
        r.set_scene(scene)
        for k in range(3):
            frame = render_frame(r, cfg, plans[0], k)
            assert (frame.depth > 0).all()  # a closed room
            pts = (rays * frame.depth[..., None]).reshape(-1, 3) @ frame.pose[:3, :3].T + frame.pose[:3, 3]
            assert scene.surface_distance(pts).max() < 1e-4
            # through the sensor model without noise: millimetre quantisation only
            mm = simulate_depth(frame.depth, frame.cos_incidence, s_exact, np.random.default_rng(0))
            ok = mm > 0
            pts = (rays[ok] * (mm[ok, None] / 1000.0)) @ frame.pose[:3, :3].T + frame.pose[:3, 3]
            assert scene.surface_distance(pts).max() < 1e-3
            # with noise: within a few sigma of the surfaces
            noisy = simulate_depth(frame.depth, frame.cos_incidence, cfg.sensor, np.random.default_rng(0))
            ok = noisy > 0
            pts = (rays[ok] * (noisy[ok, None] / 1000.0)) @ frame.pose[:3, :3].T + frame.pose[:3, 3]
            assert np.median(scene.surface_distance(pts)) < 0.01


def test_room_is_seed_deterministic_and_furnished():
    cfg = SynthConfig.coerce(TINY)
    a, b = build_room(cfg, np.random.default_rng(3)), build_room(cfg, np.random.default_rng(3))
    assert len(a.geometries) == len(b.geometries)
    for ga, gb in zip(a.geometries, b.geometries):
        assert np.array_equal(ga.positions, gb.positions) and np.array_equal(ga.material.image, gb.material.image)
    c = build_room(cfg, np.random.default_rng(4))
    assert not np.array_equal(a.room_size, c.room_size)
    assert a.info["furniture"] >= 1 and len(a.boxes) > 10
    lo, hi = a.camera_region
    assert (lo[:2] >= cfg.motion.wall_margin - 1e-9).all() and (hi[:2] <= a.room_size[:2] - cfg.motion.wall_margin + 1e-9).all()


def test_train_and_test_paths_differ_but_cover_the_same_region():
    cfg = SynthConfig.coerce({**TINY, "frames_per_sequence": 200, "train_sequences": 2, "test_frames": 100})
    scene = build_room(cfg, np.random.default_rng(0))
    plans = plan_sequences(cfg, scene)
    train = np.concatenate([p.curve.poses(p.times) for p in plans if p.split == "train"])
    lo, hi = scene.camera_region
    for p in plans:
        T = p.curve.poses(p.times)
        assert ((T[:, :3, 3] >= lo - 0.02) & (T[:, :3, 3] <= hi + 0.02)).all()
        if p.split != "test" or p.condition == "fast":
            continue
        assert not any(np.allclose(T[:3], train[i : i + 3]) for i in range(0, len(train) - 3, 50))
        near = np.linalg.norm(T[:, None, :3, 3] - train[None, :, :3, 3], axis=-1) < 0.5
        similar = np.einsum("ni,mi->nm", T[:, :3, 2], train[:, :3, 2]) > math.cos(math.radians(25))
        assert (near & similar).any(1).mean() > 0.6, p.condition


# ----------------------------------------------------------------------------- conditions
@pytest.fixture(scope="module")
def room_setup():
    if not EGL:
        pytest.skip(f"no EGL context: {EGL_HELP}")
    cfg = SynthConfig.coerce({**TINY, "width": 96, "height": 72, "fx": 87.75, "fy": 87.75, "cx": 48.0, "cy": 36.0,
                              "test_frames": 12, "fast": {"subframes": 6}})
    scene, _ = build_scene(cfg)
    r = Renderer(cfg.width, cfg.height, cfg.K)
    r.set_scene(scene)
    plans = {p.condition: p for p in plan_sequences(cfg, scene, renderer=r) if p.split == "test"}
    yield cfg, r, plans
    r.close()


@needs_egl
def test_night_is_much_darker(room_setup):
    cfg, r, plans = room_setup
    frame = render_frame(r, cfg, plans["night"], 5)
    normal = simulate_color(frame.radiance, cfg.sensor, np.random.default_rng(0))
    night = simulate_color(frame.radiance, cfg.sensor, np.random.default_rng(0), cfg.night.light, cfg.night.gain)
    assert night.mean() < 0.4 * normal.mean()
    # and noisier relative to its signal: compare to a noise-free night render
    clean = simulate_color(frame.radiance, SynthConfig.coerce({"sensor": {"color_noise": False}}).sensor,
                           np.random.default_rng(0), cfg.night.light, cfg.night.gain)
    assert np.abs(night.astype(float) - clean).mean() > 1.0


@needs_egl
def test_fast_is_motion_blurred_with_degraded_depth(room_setup):
    cfg, r, plans = room_setup

    def grad_energy(img):
        g = img.mean(-1)
        return (np.diff(g, axis=0) ** 2).mean() + (np.diff(g, axis=1) ** 2).mean()

    blurred, sharp, lost = [], [], []
    for k in (3, 6, 9):
        fast = render_frame(r, cfg, plans["fast"], k)
        still = render_frame(r, cfg, plans["fast"], k, condition="normal")
        np.testing.assert_allclose(fast.pose, still.pose)
        blurred.append(grad_energy(fast.radiance))
        sharp.append(grad_energy(still.radiance))
        rng = np.random.default_rng(0)
        d_fast = simulate_depth(fast.depth, fast.cos_incidence, cfg.sensor, rng, invalid=fast.motion_invalid)
        d_still = simulate_depth(still.depth, still.cos_incidence, cfg.sensor, rng)
        lost.append((d_fast == 0).mean() - (d_still == 0).mean())
    assert np.mean(blurred) < 0.8 * np.mean(sharp)
    assert np.mean(lost) > 0.01


@needs_egl
def test_dynamic_people_change_colour_and_depth(room_setup):
    cfg, r, plans = room_setup
    plan = plans["dynamic"]
    assert plan.crowd is not None and len(plan.crowd.people) == cfg.dynamic.people
    changed = 0
    for k in range(0, 12, 2):
        with_people = render_frame(r, cfg, plan, k)
        empty = render_frame(r, cfg, plan, k, people=False)
        np.testing.assert_allclose(with_people.pose, empty.pose)
        depth_changed = (np.abs(with_people.depth - empty.depth) > 0.05).mean()
        color_changed = (np.abs(with_people.radiance - empty.radiance).max(-1) > 0.02).mean()
        changed += depth_changed > 0.01 and color_changed > 0.01
    assert changed >= 3
    # people move: their geometry differs between two times
    g0, g1 = plan.crowd.geometry(0.0), plan.crowd.geometry(0.3)
    assert g0.positions.shape == g1.positions.shape and not np.allclose(g0.positions, g1.positions)


# --------------------------------------------------------------------------------- sensor
def test_depth_noise_grows_with_distance():
    s = SynthConfig().sensor
    s.dropout = 0.0
    stds = {}
    for z in (1.0, 2.5, 4.0):
        depth = np.full((200, 200), z, np.float32)
        mm = simulate_depth(depth, np.ones_like(depth), s, np.random.default_rng(1))
        assert (mm > 0)[2:-2, 2:-2].all()
        err = mm[2:-2, 2:-2] / 1000.0 - z
        stds[z] = err.std()
        expected = float(depth_sigma(np.float64(z), 0.0, s))
        assert abs(stds[z] - expected) < 0.15 * expected + 0.0004, (z, stds[z], expected)
    assert stds[1.0] < stds[2.5] < stds[4.0]
    assert stds[4.0] > 3 * stds[1.0]
    # and with the incidence angle
    assert depth_sigma(2.0, 0.0, s) < depth_sigma(2.0, math.radians(60), s) < depth_sigma(2.0, math.radians(80), s)
    assert depth_sigma(2.0, math.radians(80), s) > 1.5 * depth_sigma(2.0, 0.0, s)


def test_invalid_depth_is_zero():
    s = SynthConfig().sensor
    s.dropout = 0.0
    z = np.full((40, 60), 2.0, np.float32)
    cos = np.ones_like(z)
    z[:, :10] = 7.0  # beyond max range
    z[:10, 10:] = 0.3  # closer than min range
    z[30:, 40:] = 3.0  # a step: discontinuity band around it
    z[20:25, 20:25] = 0.0  # nothing hit
    cos[12:18, 45:55] = math.cos(math.radians(85))  # grazing
    d = simulate_depth(z, cos, s, np.random.default_rng(0))
    assert d.dtype == np.uint16
    assert (d[:, :9] == 0).all() and (d[:9, 10:] == 0).all()
    assert (d[19:26, 19:26] == 0).all()
    assert (d[12:18, 45:55] == 0).all()
    assert (d[29:31, 41:59] == 0).all() and (d[31:39, 39:41] == 0).all()  # both sides of the step
    assert (d[14:16, 15:40] > 0).all() and (d[34:38, 45:55] > 0).all()
    np.testing.assert_allclose(d[34:38, 45:55] / 1000.0, 3.0, atol=0.05)


def test_colour_sensor_output():
    s = SynthConfig().sensor
    rad = np.random.default_rng(0).uniform(0, 1, (20, 30, 3)).astype(np.float32)
    img = simulate_color(rad, s, np.random.default_rng(0))
    assert img.dtype == np.uint8 and img.shape == (20, 30, 3)
    assert np.array_equal(img, simulate_color(rad, s, np.random.default_rng(0)))
    assert simulate_color(np.zeros_like(rad), s, np.random.default_rng(0)).mean() < 10


# ------------------------------------------------------------------------------ mesh path
def _write_ply(path: Path, colours: bool = True, faces: bool = True) -> None:
    from plyfile import PlyData, PlyElement

    # an inward-facing box room 4 x 4 x 3 m centred at the origin, z up
    corners = np.array([[x, y, z] for z in (-1.5, 1.5) for y in (-2, 2) for x in (-2, 2)], np.float32)
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    fields = [("x", "f4"), ("y", "f4"), ("z", "f4")] + ([("red", "u1"), ("green", "u1"), ("blue", "u1")] if colours else [])
    v = np.zeros(len(corners), dtype=fields)
    v["x"], v["y"], v["z"] = corners.T
    if colours:
        rgb = np.random.default_rng(0).integers(0, 255, (len(corners), 3))
        v["red"], v["green"], v["blue"] = rgb.T
    elements = [PlyElement.describe(v, "vertex")]
    if faces:
        f = np.zeros(len(quads), dtype=[("vertex_indices", "i4", (4,))])
        f["vertex_indices"] = quads
        elements.append(PlyElement.describe(f, "face"))
    PlyData(elements, text=False).write(str(path))


def _write_traj(path: Path, n: int = 48) -> None:
    rows = []
    for i in range(n):
        a = 2 * np.pi * i / n
        f = np.array([np.cos(a), np.sin(a), -0.1])
        f /= np.linalg.norm(f)
        right = np.cross(f, [0, 0, 1.0])
        right /= np.linalg.norm(right)
        T = np.eye(4)
        T[:3, :3] = np.stack([right, np.cross(f, right), f], 1)
        T[:3, 3] = [0.3 * np.cos(a), 0.3 * np.sin(a), 0.0]
        rows.append(" ".join(f"{v:.12e}" for v in T.reshape(-1)))
    path.write_text("\n".join(rows) + "\n")


@needs_egl
def test_mesh_scene_benchmark(tmp_path):
    ply, traj = tmp_path / "box.ply", tmp_path / "traj.txt"
    _write_ply(ply)
    _write_traj(traj)
    cfg = {**TINY, "scene": "mesh", "name": "box", "mesh": str(ply), "trajectory": str(traj),
           "blocks": {"size": 6, "holdout_every": 4, "gap": 1, "stride": 1}, "fast": {"speed": 2.0, "subframes": 2}}
    root = generate(cfg, tmp_path / "out")
    meta = json.loads((root / "benchmark.json").read_text())
    train = [s for s in meta["sequences"] if s["split"] == "train"]
    held = [s for s in meta["sequences"] if s["split"] != "train"]
    assert [s["condition"] for s in held] == ["normal", *CONDITIONS]
    used_train = {i for s in train for i in range(s["source"]["poses"][0], s["source"]["poses"][1] + 1)}
    used_held = {i for s in held for i in range(s["source"]["poses"][0], s["source"]["poses"][1] + 1)}
    assert used_train and used_held and not used_train & used_held  # disjoint chunks of the file
    assert min(abs(i - j) for i in used_train for j in used_held) == 2  # and a gap of one pose between them
    poses = load_trajectory(traj)
    first = held[0]["source"]["poses"][0]
    T = np.loadtxt(root / held[0]["name"] / "frame-000000.pose.txt")
    np.testing.assert_allclose(T, poses[first], atol=1e-6)
    fast = next(s for s in held if s["condition"] == "fast")
    assert fast["frames"] == 3  # a block of 6 poses at twice the speed
    d = np.asarray(Image.open(root / train[0]["name"] / "frame-000000.depth.png"))
    assert (d > 0).mean() > 0.8 and 1500 < np.median(d[d > 0]) < 2600


# ------------------------------------------------------------------------------ replica
@needs_egl
@pytest.mark.skipif(not (REPLICA / "office0_mesh.ply").is_file(), reason="real data (../shared/data) not available")
def test_replica_depth_matches_reference_render():
    import json as _json

    from reloc.data.synth.mesh import mesh_scene

    cam = _json.loads((REPLICA / "cam_params.json").read_text())["camera"]
    K = np.array([[cam["fx"], 0, cam["cx"]], [0, cam["fy"], cam["cy"]], [0, 0, 1]])
    poses = load_trajectory(REPLICA / "traj.txt")
    assert poses.shape == (2000, 4, 4)
    ref = np.asarray(Image.open(REPLICA / "depth000000.png")).astype(np.float64) / cam["scale"]
    with Renderer(cam["w"], cam["h"], K) as r:
        r.set_scene(mesh_scene(REPLICA / "office0_mesh.ply", up=np.array([0, 0, 1.0])))
        out = r.render(poses[0])
    both = (ref > 0) & (out.depth > 0)
    assert both.mean() > 0.95
    err = np.abs(out.depth - ref)[both]
    assert np.median(err) < 0.01, f"median depth error {np.median(err) * 1000:.2f} mm"


# -------------------------------------------------------------------------------- errors
def test_egl_failure_message(monkeypatch):
    import moderngl

    def broken(*a, **k):
        raise Exception("eglGetDisplay failed")

    monkeypatch.setattr(moderngl, "create_context", broken)
    with pytest.raises(RuntimeError) as e:
        Renderer(64, 48, K_TINY)
    msg = str(e.value)
    assert all(pkg in msg for pkg in ("libegl1", "libegl-mesa0", "libgl1-mesa-dri")) and "eglGetDisplay failed" in msg


def test_trajectory_file_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing.txt"):
        load_trajectory(tmp_path / "missing.txt")
    good = " ".join(map(str, np.eye(4).reshape(-1)))
    bad = tmp_path / "short.txt"
    bad.write_text(f"{good}\n# comment\n{' '.join(['1'] * 15)}\n")
    with pytest.raises(ValueError, match=r"short.txt, line 3: expected 16 numbers.*got 15"):
        load_trajectory(bad)
    skew = np.eye(4)
    skew[0, 1] = 0.5
    nonrigid = tmp_path / "skew.txt"
    nonrigid.write_text(f"{good}\n{' '.join(map(str, skew.reshape(-1)))}\n")
    with pytest.raises(ValueError, match=r"skew.txt, line 2: not a rigid"):
        load_trajectory(nonrigid)
    words = tmp_path / "words.txt"
    words.write_text(" ".join(["x"] * 16) + "\n")
    with pytest.raises(ValueError, match=r"words.txt, line 1: expected 16 numbers"):
        load_trajectory(words)


def test_ply_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.ply"):
        load_ply_mesh(tmp_path / "nope.ply")
    _write_ply(tmp_path / "grey.ply", colours=False)
    with pytest.raises(ValueError, match=r"grey.ply: no vertex colours"):
        load_ply_mesh(tmp_path / "grey.ply")
    _write_ply(tmp_path / "cloud.ply", faces=False)
    with pytest.raises(ValueError, match=r"cloud.ply: no faces"):
        load_ply_mesh(tmp_path / "cloud.ply")
    (tmp_path / "junk.ply").write_text("not a ply\n")
    with pytest.raises(ValueError, match=r"junk.ply: not a readable PLY"):
        load_ply_mesh(tmp_path / "junk.ply")
    _write_ply(tmp_path / "ok.ply")
    pos, col, faces = load_ply_mesh(tmp_path / "ok.ply")
    assert pos.shape == (8, 3) and col.max() <= 1 and faces.shape == (12, 3)  # quads → triangles


def test_config_errors():
    with pytest.raises(ValueError, match=r"synth\.widht: Key 'widht' not in 'SynthConfig'"):
        SynthConfig.coerce({"widht": 3})
    with pytest.raises(ValueError, match=r"synth\.sensor\.max_range: Key 'max_range' not in 'SensorConfig'"):
        SynthConfig.coerce({"sensor": {"max_range": 3}})
    for key, value in (("width", 3.5), ("width", True), ("fps", "fast"), ("conditions", "normal")):
        with pytest.raises(ValueError, match=rf"synth\.{key}"):
            SynthConfig.coerce({key: value})
    with pytest.raises(ValueError, match=r"synth.mesh is required"):
        SynthConfig.coerce({"scene": "mesh"})
    with pytest.raises(ValueError, match="condition"):
        SynthConfig.coerce({"conditions": ["normal", "foggy"]})
    with pytest.raises(ValueError, match="min_depth"):
        SynthConfig.coerce({"sensor": {"min_depth": 7.0}})
    with pytest.raises(FileNotFoundError, match="does not exist"):
        SynthConfig.coerce({"scene": "mesh", "mesh": "/nonexistent.ply", "trajectory": "/nonexistent.txt"}).folder_name()


def test_pose_list_interpolation():
    a = np.eye(4)
    b = np.eye(4)
    b[:3, :3] = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]])  # 90° about z
    b[:3, 3] = [1, 2, 3]
    curve = PoseListTrajectory(np.stack([a, b]), fps=10)
    T = curve.poses(np.array([0.0, 0.05, 0.1]))
    np.testing.assert_allclose(T[0], a, atol=1e-12)
    np.testing.assert_allclose(T[2], b, atol=1e-12)
    np.testing.assert_allclose(T[1][:3, 3], [0.5, 1, 1.5])
    c = math.cos(math.pi / 4)
    np.testing.assert_allclose(T[1][:3, :3], [[c, -c, 0], [c, c, 0], [0, 0, 1]], atol=1e-6)


# ------------------------------------------------------------------------------- config
def test_default_yaml_mirrors_the_dataclass():
    path = CONF_DIR / "synth" / "default.yaml"
    yaml = OmegaConf.load(path)
    assert list(yaml.pop("defaults")) == ["schema", "_self_"]  # extends the schema hydra_plugins.reloc_configs registers
    assert SynthConfig.coerce(yaml) == SynthConfig()
    for line in path.read_text().splitlines():
        if line.strip() and not line.lstrip().startswith("#") and ":" in line and not line.rstrip().endswith(":"):
            assert "#" in line, f"default.yaml key without a comment: {line!r}"


def test_hydra_configs_compose():
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose("render")
        assert SynthConfig.coerce(cfg.synth) == SynthConfig() and cfg.out is None
        rep = compose("render", overrides=["synth=replica"])
        assert rep.synth.mesh is None and rep.synth.trajectory is None
        with pytest.raises(ValueError, match="synth.mesh is required"):
            SynthConfig.coerce(rep.synth)
        rep = compose("render", overrides=["synth=replica", "synth.mesh=/m.ply", "synth.trajectory=/t.txt"])
        c = SynthConfig.coerce(rep.synth)
        assert c.scene == "mesh" and c.mesh == "/m.ply" and c.width == 320 and c.mesh_gamma != 1.0
        # typed at composition: a wrong key or type stops there, naming it, in every app that composes the benchmark
        for app, key in (("render", "synth"), ("train", "data.synth")):
            assert OmegaConf.get_type(OmegaConf.select(compose(app), key)) is SynthConfig
            for bad, named in ((f"{key}.widht=3", f"{key}.widht"), (f"{key}.fps=fast", f"{key}.fps=fast"),
                               (f"{key}.room.furniture=2.5", f"{key}.room.furniture=2.5")):
                with pytest.raises(Exception, match=re.escape(named)):
                    compose(app, overrides=[bad])


@needs_egl
def test_cli(tmp_path):
    out = tmp_path / "bench"
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    args = [f"synth.{k}={v}" for k, v in TINY.items() if not isinstance(v, dict)]
    args += ["synth.room.texels_per_metre=32", "synth.fast.subframes=2", "synth.conditions=[normal,night]", f"out={out}"]
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1] / "src")}
    res = subprocess.run([sys.executable, "-m", "reloc.data.synth", *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert "rendered benchmark" in res.stdout and "night" in res.stdout and "depth valid" in res.stdout
    (scene,) = out.iterdir()
    assert (scene / "benchmark.json").is_file()
    assert list(cwd.iterdir()) == []  # no outputs/, .hydra/ or log files in the working directory
    bad = subprocess.run([sys.executable, "-m", "reloc.data.synth", "synth=replica", "synth.mesh=/no/such.ply",
                          "synth.trajectory=/no/such.txt", f"out={out}"], cwd=cwd, env=env, capture_output=True, text=True, timeout=120)
    assert bad.returncode != 0 and "/no/such" in bad.stderr
