"""python -m reloc.predict on fake 7-Scenes and TUM folders (without ground truth) with a tiny trained run.

The written files are parsed back here with numpy and checked against the Relocalizer API's poses for the
same frames (read with PIL), and the 4x4 pose files against fakedata.quat_to_matrix of the TUM lines.
"""

from __future__ import annotations

import csv
import json
import math
import shutil
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from hydra import compose, initialize_config_dir
from PIL import Image

from fakedata import quat_to_matrix, seven_scenes_K, truncate_file, write_tum
from reloc.data.io import DataError
from reloc.common.paths import CONF_DIR
from reloc.inference.folders import predict
from reloc.inference.relocalizer import Relocalizer
from reloc.scoring.predictions import PREDICT_COLUMNS, load_predictions

SIZE = (64, 48)
#: TUM's freiburg1 colour camera at 640x480
FR1 = (517.3, 516.5, 318.6, 255.3)


@pytest.fixture(scope="module")
def run(module_dir, tiny_runs):
    """conftest's shared tiny_runs (seq-01: 10 training frames, seq-02: 5 test frames, SIZE), read only, and the
    frame folders predicted here."""
    base = module_dir
    scene, common = tiny_runs.scene, tiny_runs.common
    # a sequence folder without pose files (what a robot records), in no scene
    frames = base / "frames" / "today"
    frames.mkdir(parents=True)
    for p in sorted((scene / "seq-02").glob("frame-*")):
        if not p.name.endswith(".pose.txt"):
            shutil.copy(p, frames / p.name)
    tum = write_tum(base / "tum", n=5, size=SIZE)
    (tum / "groundtruth.txt").unlink()  # not needed to predict
    return SimpleNamespace(base=base, scene=scene, out=tiny_runs.out, common=common, frames=frames, tum=tum,
                           dual=tiny_runs.out / "smoke" / "finetune_all" / "final.ckpt",
                           posenet=tiny_runs.out / "posenet" / "single" / "final.ckpt")


def predict_cfg(run, *extra):
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return compose("predict", overrides=["experiment=smoke", f"paths.output_root={run.out}", *run.common,
                                             "trainer.accelerator=cpu", *extra])


def read_outputs(out: Path):
    """(trajectory rows [(timestamp, [tx ty tz qx qy qz qw])], pose files {name: 4x4}, predictions.csv rows)."""
    traj = []
    for line in (out / "trajectory.tum.txt").read_text().splitlines():
        if line.startswith("#"):
            continue
        f = line.split()
        assert len(f) == 8, line
        traj.append((f[0], np.array([float(v) for v in f[1:]])))
    poses = {str(p.relative_to(out / "poses")): np.loadtxt(p) for p in sorted((out / "poses").rglob("*.pose.txt"))}
    with open(out / "predictions.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    return traj, poses, rows


def seven_scenes_frames(folder: Path, depth: bool = True):
    colors = sorted(folder.glob("frame-*.color.png"))
    c = np.stack([np.array(Image.open(p).convert("RGB")) for p in colors])
    if not depth:
        return colors, c, None
    d = []
    for p in colors:
        raw = np.array(Image.open(str(p).replace(".color.png", ".depth.png"))).astype(np.float64)
        raw[(raw == 0) | (raw == 65535)] = 0
        d.append((raw / 1000).astype(np.float32))
    return colors, c, np.stack(d)


def check_rigid_and_tum(traj, poses, names):
    """Every pose file is rigid and equals the matrix of its trajectory line."""
    assert sorted(poses) == sorted(names)
    for (_, v), name in zip(traj, names):
        T = poses[name]
        t, (qx, qy, qz, qw) = v[:3], v[3:]
        assert math.isclose(qw * qw + qx * qx + qy * qy + qz * qz, 1.0, abs_tol=1e-12) and qw >= 0
        np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)
        assert math.isclose(np.linalg.det(T[:3, :3]), 1.0, abs_tol=1e-12)
        np.testing.assert_array_equal(T[3], [0, 0, 0, 1])
        np.testing.assert_allclose(T[:3, :3], quat_to_matrix([qw, qx, qy, qz]), atol=1e-12)
        np.testing.assert_allclose(T[:3, 3], t, atol=0)


# ------------------------------------------------------------------------------------------ 7-Scenes


def test_seven_scenes_folder_without_poses(run, tmp_path):
    out = tmp_path / "pred"
    payload = predict(predict_cfg(run, f"input={run.frames}", f"out_dir={out}", "batch_size=2"))
    assert payload["frames"] == 5 and payload["input_format"] == "7scenes" and payload["head"] == "fused"
    assert json.loads((out / "predict.json").read_text()) == payload
    traj, poses, rows = read_outputs(out)
    assert [t for t, _ in traj] == ["0", "1", "2", "3", "4"]  # the frame numbers
    names = [f"frame-{i:06d}.pose.txt" for i in range(5)]
    check_rigid_and_tum(traj, poses, names)

    paths, colors, depths = seven_scenes_frames(run.frames)
    api = Relocalizer.from_checkpoint(run.dual, device="cpu").predict(colors, depths, seven_scenes_K(SIZE))
    pred = np.array([[float(r[f"pred_{k}"]) for k in ("x", "y", "z", "qw", "qx", "qy", "qz")] for r in rows])
    np.testing.assert_allclose(pred, api.pose, atol=1e-5, rtol=0)
    for (_, v), p in zip(traj, api.pose):  # the TUM line: tx ty tz qx qy qz qw
        np.testing.assert_allclose(v, [*p[:3], *p[4:], p[3]], atol=1e-5, rtol=0)
    assert [r["path"] for r in rows] == [str(p) for p in paths]
    assert {r["sequence"] for r in rows} == {"today"} and "position_std_m" not in rows[0]
    cols = load_predictions(out / "predictions.csv", PREDICT_COLUMNS)  # the one reader of prediction tables
    np.testing.assert_array_equal(np.hstack([cols["pred_xyz"], cols["pred_quat"]]), pred)
    assert cols["timestamp"].tolist() == ["0", "1", "2", "3", "4"]
    assert cols["depth_fallback"].tolist() == [float(r["depth_fallback"]) for r in rows]
    assert not [p for p in out.rglob("*") if ".tmp" in p.name or p.name.startswith(".")]


def test_configured_split_and_scene_folder(run, tmp_path):
    """input=null predicts the configured dataset's test split; a scene folder predicts every sequence."""
    split = predict(predict_cfg(run, "split=test", f"out_dir={tmp_path / 'split'}"))
    assert split["frames"] == 5
    seq = predict(predict_cfg(run, f"input={run.scene / 'seq-02'}", f"out_dir={tmp_path / 'seq'}"))
    a, b = read_outputs(tmp_path / "split")[2], read_outputs(tmp_path / "seq")[2]
    assert [r["pred_x"] for r in a] == [r["pred_x"] for r in b] and seq["frames"] == 5

    predict(predict_cfg(run, f"input={run.scene}", f"out_dir={tmp_path / 'scene'}"))
    traj, poses, rows = read_outputs(tmp_path / "scene")
    assert len(traj) == 15 and sorted({p.split("/")[0] for p in poses}) == ["seq-01", "seq-02"]
    text = (tmp_path / "scene" / "trajectory.tum.txt").read_text()
    assert "# sequence seq-01" in text and "# sequence seq-02" in text
    names = [f"{r['sequence']}/frame-{int(r['timestamp']):06d}.pose.txt" for r in rows]
    check_rigid_and_tum(traj, poses, names)


def test_bayesian_columns_and_rerun_replaces_the_pose_folder(run, tmp_path):
    out = tmp_path / "bayes"
    predict(predict_cfg(run, f"input={run.scene / 'seq-02'}", f"out_dir={out}", "bayesian.samples=3"))
    traj, _, rows = read_outputs(out)
    std = np.array([[float(r["position_std_m"]), float(r["orientation_std_deg"])] for r in rows])
    assert std.shape == (5, 2) and (std > 0).all()
    # a second prediction into the same folder with fewer frames leaves no pose file of the first
    few = tmp_path / "few"
    few.mkdir()
    for p in sorted(run.frames.glob("frame-00000[02].*")):
        shutil.copy(p, few / p.name)
    predict(predict_cfg(run, f"input={few}", f"out_dir={out}"))
    traj, poses, rows = read_outputs(out)
    assert sorted(poses) == ["frame-000000.pose.txt", "frame-000002.pose.txt"] and len(traj) == 2
    assert "position_std_m" not in rows[0]


# ----------------------------------------------------------------------------------------------- TUM


def test_tum_folder_timestamps_intrinsics_and_poses(run, tmp_path):
    out = tmp_path / "tum"
    payload = predict(predict_cfg(run, f"input={run.tum}", f"out_dir={out}"))
    assert payload["input_format"] == "tum" and payload["frames"] == 5
    traj, poses, rows = read_outputs(out)
    rgb = [ln.split() for ln in (run.tum / "rgb.txt").read_text().splitlines() if not ln.startswith("#")]
    assert [t for t, _ in traj] == [r[0] for r in rgb]  # the timestamps of rgb.txt
    check_rigid_and_tum(traj, poses, [f"frame-{i:06d}.pose.txt" for i in range(5)])

    # the API on the same frames: depth matched by timestamp (fakedata writes depth a few ms apart, in order),
    # 5000 units per metre, freiburg1 intrinsics scaled to the image size
    dep = [ln.split() for ln in (run.tum / "depth.txt").read_text().splitlines() if not ln.startswith("#")]
    colors = np.stack([np.array(Image.open(run.tum / r[1]).convert("RGB")) for r in rgb])
    depths = []
    for r in dep:
        raw = np.array(Image.open(run.tum / r[1])).astype(np.float64)
        raw[(raw == 0) | (raw == 65535)] = 0
        depths.append((raw / 5000).astype(np.float32))
    sx, sy = SIZE[0] / 640, SIZE[1] / 480
    K = np.array([[FR1[0] * sx, 0, (FR1[2] + 0.5) * sx - 0.5], [0, FR1[1] * sy, (FR1[3] + 0.5) * sy - 0.5], [0, 0, 1]])
    api = Relocalizer.from_checkpoint(run.dual, device="cpu").predict(colors, np.stack(depths), K)
    for (_, v), p in zip(traj, api.pose):
        np.testing.assert_allclose(v, [*p[:3], *p[4:], p[3]], atol=1e-5, rtol=0)
    assert [r["path"] for r in rows] == [str(run.tum / r[1]) for r in rgb]


# ------------------------------------------------------------------------------- RGB only, bad input


def test_rgb_model_reads_colour_only(run, tmp_path):
    rgb_only = tmp_path / "rgb-only"
    rgb_only.mkdir()
    for p in sorted(run.frames.glob("frame-*.color.png")):
        shutil.copy(p, rgb_only / p.name)
    out = tmp_path / "out"
    payload = predict(predict_cfg(run, "model=posenet_rgb", "name=posenet", f"input={rgb_only}", f"out_dir={out}"))
    assert payload["head"] == "pose" and payload["frames"] == 5
    _, colors, _ = seven_scenes_frames(rgb_only, depth=False)
    api = Relocalizer.from_checkpoint(run.posenet, device="cpu").predict(colors)
    traj, _, _ = read_outputs(out)
    np.testing.assert_allclose(np.stack([v[:3] for _, v in traj]), api.pose[:, :3], atol=1e-5, rtol=0)
    # the dual-stream model needs the depth images this folder lacks
    with pytest.raises(DataError, match=r"frame .*frame-000000.color.png has no depth file: expected .*"
                                        r"frame-000000.depth.png .*this model uses depth"):
        predict(predict_cfg(run, f"input={rgb_only}", f"out_dir={tmp_path / 'x'}"))


def test_bad_inputs_name_the_folder_or_file(run, tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(DataError, match=rf"input={empty} is empty"):
        predict(predict_cfg(run, f"input={empty}"))
    with pytest.raises(DataError, match="no such folder"):
        predict(predict_cfg(run, f"input={tmp_path / 'missing'}"))
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("hello")
    with pytest.raises(DataError, match="has no frame-XXXXXX.color.png files, seq-XX folders or rgb.txt"):
        predict(predict_cfg(run, f"input={other}"))

    broken = tmp_path / "broken"
    shutil.copytree(run.frames, broken)
    (broken / "frame-000003.color.png").write_bytes(b"this is not a png")
    with pytest.raises(DataError, match=r"frame-000003.color.png is unreadable"):
        predict(predict_cfg(run, f"input={broken}", f"out_dir={tmp_path / 'o1'}"))
    shutil.copy(run.frames / "frame-000003.color.png", broken / "frame-000003.color.png")
    truncate_file(broken / "frame-000004.depth.png", keep=0.5)  # a valid header, pixels missing
    with pytest.raises(DataError, match=r"frame-000004.depth.png is unreadable or truncated"):
        predict(predict_cfg(run, f"input={broken}", f"out_dir={tmp_path / 'o2'}"))
    assert not (tmp_path / "o2" / "trajectory.tum.txt").exists()  # nothing half-written
    shutil.copy(run.frames / "frame-000004.depth.png", broken / "frame-000004.depth.png")
    Image.open(broken / "frame-000002.color.png").resize((66, 48)).save(broken / "frame-000002.color.png")
    with pytest.raises(DataError, match=r"colour file .*frame-000002.color.png is 66x48 \(WxH\), expected 64x48 like "
                                        r"the rest of the input \(e.g. .*frame-000000.color.png\)"):
        predict(predict_cfg(run, f"input={broken}", f"out_dir={tmp_path / 'o3'}"))

    with pytest.raises(ValueError, match=r"intrinsics=.*not a pinhole intrinsics matrix"):
        predict(predict_cfg(run, f"input={run.frames}", "intrinsics=[[1,0,0],[0,1,0],[1,0,1]]"))


def test_cli_finds_the_run_checkpoint(run, tmp_path):
    out = tmp_path / "cli"
    proc = subprocess.run(
        [sys.executable, "-m", "reloc.predict", "experiment=smoke", f"paths.output_root={run.out}", *run.common,
         f"input={run.tum}", f"out_dir={out}", "trainer.accelerator=cpu"],
        capture_output=True, text=True, cwd=tmp_path, timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert f"Predicted 5 frames of {run.tum}" in proc.stdout
    assert json.loads((out / "predict.json").read_text())["checkpoint"] == str(run.dual)
    traj, poses, _ = read_outputs(out)
    assert len(traj) == 5 and len(poses) == 5
    assert not (tmp_path / "outputs").exists() and not list(tmp_path.glob(".hydra"))  # nothing of Hydra's written
