"""reloc.inference.relocalizer.Relocalizer on tiny trained runs: the same poses as reloc.evaluate, Bayesian sampling, bad input.

The frames are read here with PIL and numpy (not reloc.data.io), the intrinsics are fakedata's, and the
rotation matrices are checked against fakedata.quat_to_matrix (not reloc.common.geometry).
"""

from __future__ import annotations

import math
import shutil
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from PIL import Image

from fakedata import quat_to_matrix, seven_scenes_K
from reloc.experiment.stages.sampling import forward_samples
from reloc.experiment.checkpoints import CheckpointError
from reloc.scoring.run import evaluate
from reloc.scoring.predictions import load_predictions
from reloc.common.geometry import rotate_camera
from reloc.common.paths import CONF_DIR
from reloc.inference.relocalizer import Prediction, Relocalizer

SIZE = (64, 48)  # (W, H) of the fake frames
POSE = ("x", "y", "z", "qw", "qx", "qy", "qz")


def eval_cfg(run, *extra):
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return compose("evaluate", overrides=["experiment=smoke", f"paths.output_root={run.out}",
                                              "trainer.enable_progress_bar=false", "report=false", *run.common, *extra])


@pytest.fixture(scope="module")
def run(module_dir, tiny_runs):
    """A dual-stream run (three stages) and a PoseNet RGB run (a copy of conftest's shared tiny_runs: seq-01,
    10 training frames, seq-02, 5 test frames, SIZE), each evaluated by reloc.evaluate."""
    base = module_dir
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("RELOC_CACHE", str(base / "cache"))
        scene, common = tiny_runs.scene, tiny_runs.common
        out = base / "out"
        shutil.copytree(tiny_runs.out, out)  # reloc.evaluate writes into the run
        r = SimpleNamespace(base=base, scene=scene, out=out, common=common, exp=out / "smoke")
        evaluate(eval_cfg(r))                         # finetune_all
        evaluate(eval_cfg(r, "+stage=separate"))      # stage one: colour and depth heads
        evaluate(eval_cfg(r, "model=posenet_rgb", "name=posenet"))
    return r


def read_frames(paths):
    """Colour (B, H, W, 3) uint8 and depth (B, H, W) metres of 7-Scenes frames, read with PIL."""
    colors, depths = [], []
    for p in paths:
        colors.append(np.array(Image.open(p).convert("RGB")))
        raw = np.array(Image.open(str(p).replace(".color.png", ".depth.png"))).astype(np.float64)
        raw[(raw == 0) | (raw == 65535)] = 0.0
        depths.append((raw / 1000.0).astype(np.float32))
    return np.stack(colors), np.stack(depths)


def csv_poses(path: Path):
    cols = load_predictions(path)
    return cols["path"], np.stack([cols[f"pred_{k}"] for k in POSE], axis=1)


# ------------------------------------------------------------------------- agreement with reloc.evaluate


def test_dual_stream_poses_equal_reloc_evaluate(run):
    paths, expected = csv_poses(run.exp / "finetune_all" / "eval-test" / "predictions.csv")
    reloc = Relocalizer.from_checkpoint(run.exp / "finetune_all" / "final.ckpt", refine="none", device="cpu")
    assert (reloc.stage, reloc.head, reloc.encoding, reloc.short_side, reloc.crop) == ("finetune_all", "fused", "mnd",
                                                                                       56, (48, 48))
    colors, depths = read_frames(paths)
    K = seven_scenes_K(SIZE)
    batch = reloc.predict(colors, depths, K)
    assert isinstance(batch, Prediction) and batch.pose.shape == (len(paths), 7) and batch.pose.dtype == np.float64
    np.testing.assert_allclose(batch.pose, expected, atol=1e-5, rtol=0)
    assert batch.position_std_m is None and batch.orientation_std_deg is None
    # the poses differ between frames by far more than the tolerance: the comparison can tell frames apart
    assert np.abs(expected - expected[:1]).max() > 1e-3
    # one frame at a time, and torch inputs (channel-first, (B, 1, H, W) depth, per-frame K) give the same poses
    for i in (0, len(paths) - 1):
        one = reloc.predict(colors[i], depths[i], K)
        assert one.pose.shape == (7,) and one.matrix.shape == (4, 4)
        np.testing.assert_allclose(one.pose, expected[i], atol=1e-5, rtol=0)
    t = reloc.predict(torch.from_numpy(colors).permute(0, 3, 1, 2), torch.from_numpy(depths)[:, None],
                      torch.from_numpy(np.stack([K] * len(paths))))
    np.testing.assert_allclose(t.pose, expected, atol=1e-5, rtol=0)


def test_posenet_rgb_poses_equal_reloc_evaluate_without_depth_or_K(run):
    paths, expected = csv_poses(run.out / "posenet" / "single" / "eval-test" / "predictions.csv")
    reloc = Relocalizer.from_checkpoint(run.out / "posenet" / "single" / "final.ckpt", refine="none", device="cpu")
    assert (reloc.head, reloc.needs_depth, reloc.needs_intrinsics) == ("pose", False, False)
    colors, _ = read_frames(paths)
    np.testing.assert_allclose(reloc.predict(colors).pose, expected, atol=1e-5, rtol=0)
    pil = Image.open(paths[0])  # a PIL image works too
    np.testing.assert_allclose(reloc.predict(pil).pose, expected[0], atol=1e-5, rtol=0)


def test_stage_one_reports_the_colour_stream_unless_asked_for_depth(run):
    stage1 = run.exp / "separate"
    paths, colour = csv_poses(stage1 / "eval-test" / "predictions-color.csv")
    _, depth_head = csv_poses(stage1 / "eval-test" / "predictions-depth.csv")
    _, primary = csv_poses(stage1 / "eval-test" / "predictions.csv")
    np.testing.assert_array_equal(primary, colour)  # evaluation's primary head of stage one
    colors, depths = read_frames(paths)
    K = seven_scenes_K(SIZE)
    default = Relocalizer.from_checkpoint(stage1 / "final.ckpt", refine="none", device="cpu")
    assert default.head == "color" and default.heads == ("color", "depth")
    np.testing.assert_allclose(default.predict(colors, depths, K).pose, colour, atol=1e-5, rtol=0)
    d = Relocalizer.from_checkpoint(stage1 / "final.ckpt", refine="none", device="cpu", head="depth")
    np.testing.assert_allclose(d.predict(colors, depths, K).pose, depth_head, atol=1e-5, rtol=0)
    with pytest.raises(ValueError, match="head='fused'.*reports color, depth"):
        Relocalizer.from_checkpoint(stage1 / "final.ckpt", refine="none", head="fused")


def test_pose_and_matrix_are_one_rigid_camera_to_world_transform(run):
    reloc = Relocalizer.from_checkpoint(run.exp / "finetune_all" / "final.ckpt", refine="none", device="cpu")
    paths, _ = csv_poses(run.exp / "finetune_all" / "eval-test" / "predictions.csv")
    colors, depths = read_frames(paths)
    p = reloc.predict(colors, depths, seven_scenes_K(SIZE))
    assert p.matrix.shape == (len(paths), 4, 4)
    for pose, T in zip(p.pose, p.matrix):
        q = pose[3:]
        assert math.isclose(np.linalg.norm(q), 1.0, abs_tol=1e-12) and q[0] >= 0
        np.testing.assert_allclose(T[:3, :3], quat_to_matrix(q), atol=1e-12)
        np.testing.assert_allclose(T[:3, 3], pose[:3], atol=0)
        np.testing.assert_array_equal(T[3], [0, 0, 0, 1])
        np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)
        assert math.isclose(np.linalg.det(T[:3, :3]), 1.0, abs_tol=1e-12)
    np.testing.assert_array_equal(p.position, p.pose[:, :3])
    np.testing.assert_array_equal(p.quaternion, p.pose[:, 3:])


def test_short_side_override_changes_the_working_resolution(run):
    reloc = Relocalizer.from_checkpoint(run.exp / "finetune_all" / "final.ckpt", refine="none", device="cpu", short_side=64)
    colors, depths = read_frames(csv_poses(run.exp / "finetune_all" / "eval-test" / "predictions.csv")[0][:1])
    batch, batched = reloc.prepare(colors[0], depths[0], seven_scenes_K(SIZE))
    assert not batched
    assert tuple(batch["color"].shape) == (1, 3, 64, round(64 * 64 / 48))  # short side 64, the long side rounded
    assert tuple(batch["depth"].shape) == (1, 1, 64, 85)
    # K scaled on the half-pixel grid: fx' = sx*fx, cx' = sx*(cx + 0.5) - 0.5
    K, sx, sy = seven_scenes_K(SIZE), 85 / 64, 64 / 48
    np.testing.assert_allclose(batch["K"][0].numpy(), [[K[0, 0] * sx, 0, (K[0, 2] + 0.5) * sx - 0.5],
                                                       [0, K[1, 1] * sy, (K[1, 2] + 0.5) * sy - 0.5], [0, 0, 1]],
                               rtol=1e-6)


# --------------------------------------------------------------------------------------------- Bayesian


def test_bayesian_mean_and_spread_of_the_sampled_poses(run):
    """samples=N: the mean pose and RMS spreads of the N dropout samples, recomputed here with numpy."""
    path = run.exp / "finetune_all" / "final.ckpt"
    bayes = Relocalizer.from_checkpoint(path, refine="none", device="cpu", samples=6)
    colors, depths = read_frames(csv_poses(run.exp / "finetune_all" / "eval-test" / "predictions.csv")[0][:3])
    K = seven_scenes_K(SIZE)
    torch.manual_seed(7)
    p = bayes.predict(colors, depths, K)
    assert p.position_std_m.shape == (3,) and p.orientation_std_deg.shape == (3,)
    assert (p.position_std_m > 0).all() and (p.orientation_std_deg > 0).all()

    torch.manual_seed(7)  # the same crops and dropout masks, drawn directly
    batch, _ = bayes.prepare(colors, depths, K)
    with torch.inference_mode():
        b, out = forward_samples(bayes.module, batch, 6, dropout=True)
    # crop_pose (the default): each crop predicts the camera turned towards its centre; turned back, as sampling does
    assert bayes.module.hparams.crop_pose and b["crop_rotation"].shape == (18, 3, 3)
    raw = rotate_camera(bayes.module.head_poses(out)["fused"].double(), b["crop_rotation"].double().transpose(1, 2))
    raw = raw.numpy().reshape(3, 6, 7)
    for i in range(3):
        t, q = raw[i, :, :3], raw[i, :, 3:]
        q = q / np.linalg.norm(q, axis=1, keepdims=True)
        q = q * np.sign((q @ q[0])[:, None])  # q and -q are one rotation: align with the first sample
        qm = q.mean(0) / np.linalg.norm(q.mean(0))
        qm = qm * (1 if qm[0] >= 0 else -1)
        np.testing.assert_allclose(p.pose[i], np.concatenate([t.mean(0), qm]), atol=1e-9)
        np.testing.assert_allclose(p.position_std_m[i], np.sqrt(((t - t.mean(0)) ** 2).sum(1).mean()), rtol=1e-9)
        ang = np.degrees(2 * np.arccos(np.clip(np.abs(q @ qm), 0, 1)))
        np.testing.assert_allclose(p.orientation_std_deg[i], np.sqrt((ang ** 2).mean()), rtol=1e-4, atol=1e-6)

    one = bayes.predict(colors[0], depths[0], K)
    assert isinstance(one.position_std_m, float) and isinstance(one.orientation_std_deg, float)
    torch.manual_seed(7)
    again = bayes.predict(colors, depths, K)
    np.testing.assert_array_equal(again.pose, p.pose)  # reproducible for a seed


# ------------------------------------------------------------------------------------------- bad input


@pytest.fixture(scope="module")
def dual(run):
    reloc = Relocalizer.from_checkpoint(run.exp / "finetune_all" / "final.ckpt", refine="none", device="cpu")
    colors, depths = read_frames(csv_poses(run.exp / "finetune_all" / "eval-test" / "predictions.csv")[0][:2])
    return SimpleNamespace(reloc=reloc, color=colors[0], depth=depths[0], colors=colors, depths=depths,
                           K=seven_scenes_K(SIZE))


def test_non_finite_depth_counts_as_invalid_like_zero(dual):
    d = dual.depth.copy()
    d[5:9, 10:20] = np.nan
    d[20, 30:40] = np.inf
    zeros = dual.depth.copy()
    zeros[5:9, 10:20] = 0.0
    zeros[20, 30:40] = 0.0
    got = dual.reloc.predict(dual.color, d, dual.K).pose
    np.testing.assert_array_equal(got, dual.reloc.predict(dual.color, zeros, dual.K).pose)
    assert np.abs(got - dual.reloc.predict(dual.color, dual.depth, dual.K).pose).max() > 0  # the holes matter


@pytest.mark.parametrize("case, exc, match", [
    ("depth_size", ValueError, r"depth: is 24x32 .* but color is 48x64"),
    ("float_color", TypeError, r"color: expected uint8 RGB values 0-255, got torch.float32"),
    ("nan_color", ValueError, r"color: contains NaN or Inf"),
    ("chw_numpy", ValueError, r"color: .*numpy arrays are channel-last"),
    ("int_depth", TypeError, r"depth: expected metric depth as floats .* divide raw sensor values by the depth scale"),
    ("mm_depth", ValueError, r"depth: reaches 4000, .* millimetres"),
    ("negative_depth", ValueError, r"depth: expected metres >= 0"),
    ("no_depth", ValueError, r"depth: this 'finetune_all' checkpoint's model .*needs a depth image"),
    ("no_K", ValueError, r"K: the 'mnd' depth encoding computes surface normals"),
    ("K_shape", ValueError, r"K: expected a 3x3 matrix .* got shape \(4, 4\)"),
    ("K_nan", ValueError, r"K: contains NaN or Inf"),
    ("K_bad", ValueError, r"K: not a pinhole intrinsics matrix: focal lengths must be positive"),
    ("K_batch", ValueError, r"K: expected a 3x3 matrix \(shared\) or \(2, 3, 3\)"),
    ("depth_batch", ValueError, r"depth: expected \(2, 48, 64\) or \(2, 1, 48, 64\)"),
])  # fmt: skip
def test_bad_input_names_the_argument(dual, case, exc, match):
    c, d, K = dual.color, dual.depth, dual.K
    colors, depths = dual.colors, dual.depths
    args = {
        "depth_size": (c, d[::2, ::2], K),
        "float_color": (torch.from_numpy(c).permute(2, 0, 1).float(), d, K),
        "nan_color": (np.where(np.zeros(c.shape, bool), 0, np.full(c.shape, np.nan, np.float32)), d, K),
        "chw_numpy": (np.ascontiguousarray(c.transpose(2, 0, 1)), d, K),
        "int_depth": (c, (d * 1000).astype(np.uint16), K),
        "mm_depth": (c, np.full_like(d, 4000.0), K),
        "negative_depth": (c, d - 10.0, K),
        "no_depth": (c, None, K),
        "no_K": (c, d, None),
        "K_shape": (c, d, np.eye(4)),
        "K_nan": (c, d, np.where(np.eye(3) > 0, np.nan, K)),
        "K_bad": (c, d, np.diag([-500.0, 500.0, 1.0])),
        "K_batch": (colors, depths, np.stack([K] * 3)),
        "depth_batch": (colors, depths[:1], K),
    }[case]
    with pytest.raises(exc, match=match):
        dual.reloc.predict(*args)


def test_not_a_checkpoint_and_a_checkpoint_without_short_side(run, tmp_path):
    junk = tmp_path / "junk.ckpt"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="junk.ckpt: not a readable PyTorch checkpoint"):
        Relocalizer.from_checkpoint(junk, refine="none")
    other = tmp_path / "other.ckpt"
    torch.save({"state_dict": {}}, other)
    with pytest.raises(CheckpointError, match="not a reloc checkpoint"):
        Relocalizer.from_checkpoint(other, refine="none")

    ckpt = torch.load(run.out / "posenet" / "single" / "final.ckpt", map_location="cpu", weights_only=False)
    ckpt["reloc"]["short_side"] = None
    ckpt["hyper_parameters"]["short_side"] = None
    old = tmp_path / "old.ckpt"
    torch.save(ckpt, old)
    with pytest.raises(ValueError, match="records no short_side .* pass short_side="):
        Relocalizer.from_checkpoint(old, refine="none")
    reloc = Relocalizer.from_checkpoint(old, refine="none", short_side=56, device="cpu")
    paths, expected = csv_poses(run.out / "posenet" / "single" / "eval-test" / "predictions.csv")
    np.testing.assert_allclose(reloc.predict(read_frames(paths[:1])[0]).pose, expected[:1], atol=1e-5, rtol=0)


# ------------------------------------------------------------------------- backends (reloc.inference.backends)


def test_backends_give_the_eager_poses(run, tmp_path, monkeypatch):
    """TorchScript and ONNX Runtime run the same network: the poses of eager PyTorch (bit for bit what
    reloc.evaluate wrote) within float32 rounding; ``auto`` is ONNX on the CPU; the ONNX export is cached."""
    monkeypatch.setenv("RELOC_CACHE", str(tmp_path / "cache"))
    ckpt = run.exp / "finetune_all" / "final.ckpt"
    paths, expected = csv_poses(run.exp / "finetune_all" / "eval-test" / "predictions.csv")
    colors, depths = read_frames(paths)
    K = seven_scenes_K(SIZE)
    eager = Relocalizer.from_checkpoint(ckpt, refine="none", device="cpu", backend="eager")
    ref = eager.predict(colors, depths, K).pose
    np.testing.assert_allclose(ref, expected, atol=1e-6, rtol=0)
    for backend in ("torchscript", "onnx", "auto"):
        r = Relocalizer.from_checkpoint(ckpt, refine="none", device="cpu", backend=backend)
        assert r.backend_name == ("onnx" if backend == "auto" else backend) == r.describe()["backend"]
        got = r.predict(colors, depths, K).pose
        np.testing.assert_allclose(got[:, :3], ref[:, :3], atol=1e-4, rtol=0)
        np.testing.assert_allclose(got[:, 3:], ref[:, 3:], atol=1e-3, rtol=0)
        np.testing.assert_allclose(np.linalg.norm(got[:, 3:], axis=1), 1.0, atol=1e-9)
        np.testing.assert_allclose(r.predict(colors[0], depths[0], K).pose, got[0], atol=1e-6)  # batch 1 too
    cached = list((tmp_path / "cache" / "onnx").glob("*.onnx"))
    assert len(cached) == 1  # "onnx" and "auto" share one export of this checkpoint and head
    stamp = cached[0].stat().st_mtime_ns
    Relocalizer.from_checkpoint(ckpt, refine="none", device="cpu", backend="onnx")
    assert cached[0].stat().st_mtime_ns == stamp  # loaded, not exported again
    Relocalizer.from_checkpoint(ckpt, refine="none", device="cpu", backend="onnx", head="color")
    assert len(list((tmp_path / "cache" / "onnx").glob("*.onnx"))) == 2  # another head: its own export


def test_backend_choices_are_checked(run):
    ckpt = run.exp / "finetune_all" / "final.ckpt"
    with pytest.raises(ValueError, match=r"backend='tensorrt': expected one of auto, eager, torchscript, onnx"):
        Relocalizer.from_checkpoint(ckpt, refine="none", device="cpu", backend="tensorrt")
    with pytest.raises(ValueError, match=r"backend='onnx': Bayesian sampling \(samples=5\) runs dropout"):
        Relocalizer.from_checkpoint(ckpt, refine="none", device="cpu", backend="onnx", samples=5)
    assert Relocalizer.from_checkpoint(ckpt, refine="none", device="cpu", samples=5).backend_name == "eager"  # auto while sampling


# ------------------------------------------------------------------------- frames without usable depth


def test_frame_without_depth_gets_the_colour_streams_pose_flagged(run):
    """All-zero or all-NaN depth (sensor covered, unplugged): the dual-stream network reports its colour stream's
    pose for that frame, flagged; the other frames of the batch keep their fused poses."""
    ckpt = run.exp / "finetune_all" / "final.ckpt"
    paths, _ = csv_poses(run.exp / "finetune_all" / "eval-test" / "predictions.csv")
    colors, depths = read_frames(paths[:3])
    K = seven_scenes_K(SIZE)
    fused = Relocalizer.from_checkpoint(ckpt, refine="none", device="cpu", backend="eager")
    colour = Relocalizer.from_checkpoint(ckpt, refine="none", device="cpu", backend="eager", head="color")
    ref, ref_colour = fused.predict(colors, depths, K), colour.predict(colors, depths, K)
    assert not ref.depth_fallback.any() and (ref.depth_valid_fraction > 0.8).all()
    assert np.abs(ref.pose - ref_colour.pose).max() > 1e-3  # the heads differ: the test can tell them apart
    broken = depths.copy()
    broken[1] = 0.0            # no depth at all
    broken[2] = np.nan         # NaN everywhere
    broken[2, :3, :4] = 1.5    # but 12 valid pixels (0.4%: below the default 10%)
    for backend in ("eager", "onnx"):
        r = Relocalizer.from_checkpoint(ckpt, refine="none", device="cpu", backend=backend)
        got = r.predict(colors, broken, K)
        assert got.depth_fallback.tolist() == [False, True, True] and got.head == "fused"
        np.testing.assert_allclose(got.depth_valid_fraction[1:], [0.0, 12 / (48 * 64)], atol=2e-3)
        np.testing.assert_allclose(got.pose[0], ref.pose[0], atol=1e-4)
        # the colour stream alone does not read the depth: its pose is that of the intact frame
        np.testing.assert_allclose(got.pose[1:], ref_colour.pose[1:], atol=1e-5)
    one = Relocalizer.from_checkpoint(ckpt, refine="none", device="cpu", min_valid_depth=0.0).predict(colors[1], broken[1], K)
    assert one.depth_fallback is False and one.depth_valid_fraction == 0.0  # check turned off: the fused head
    with pytest.raises(ValueError, match=r"min_valid_depth: expected a fraction"):
        Relocalizer.from_checkpoint(ckpt, refine="none", device="cpu", min_valid_depth=1.5)
    with pytest.raises(ValueError, match=r"frame\(s\) 1 \(0.0%\), 2 \(0.4%\) .* the 'depth' head .* cannot do without it"):
        Relocalizer.from_checkpoint(ckpt, refine="none", device="cpu", head="depth").predict(colors, broken, K)
    bayes = Relocalizer.from_checkpoint(ckpt, refine="none", device="cpu", samples=4).predict(colors, broken, K)
    assert bayes.depth_fallback.tolist() == [False, True, True] and bayes.position_std_m.shape == (3,)


def test_from_checkpoint_takes_a_stage_or_run_folder(run, tmp_path):
    from reloc.experiment.checkpoints import CheckpointError as Err

    assert Relocalizer.from_checkpoint(run.exp, refine="none", device="cpu").checkpoint == str(run.exp / "finetune_all" / "final.ckpt")
    assert Relocalizer.from_checkpoint(run.exp / "separate", refine="none", device="cpu").stage == "separate"
    assert Relocalizer.from_checkpoint(run.out / "posenet", refine="none", device="cpu").stage == "single"
    with pytest.raises(Err, match=r"a folder without a trained checkpoint \(looked for final.ckpt in it and in its "
                                  r"finetune_all, finetune_fc, separate, single stage folders\)"):
        Relocalizer.from_checkpoint(tmp_path, refine="none", device="cpu")
    with pytest.raises(Err, match=r"no such checkpoint file or run folder"):
        Relocalizer.from_checkpoint(tmp_path / "nope", refine="none", device="cpu")
    bad = tmp_path / "final.ckpt"
    bad.write_bytes((run.exp / "finetune_all" / "final.ckpt").read_bytes()[:5000])  # truncated
    with pytest.raises(Err, match=r"final.ckpt: not a readable PyTorch checkpoint .* damaged or truncated"):
        Relocalizer.from_checkpoint(bad, refine="none", device="cpu")


def test_reloc_data_exports_the_readers():
    import reloc.data
    from reloc.data import CachedFrames, RelocDataModule, SevenScenes, TUMRGBD, build_dataset
    from reloc.data.readers import SevenScenes as S

    assert SevenScenes is S and callable(build_dataset) and TUMRGBD and CachedFrames and RelocDataModule
    assert "SevenScenes" in dir(reloc.data)
    with pytest.raises(AttributeError, match="no attribute 'Nope'"):
        reloc.data.Nope  # noqa: B018
