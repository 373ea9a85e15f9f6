"""reloc.data.readers on fake datasets in the real layouts (tests/fakedata.py), and on the real
7-Scenes frames when /work/shared/data is present."""

from __future__ import annotations

import time
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from fakedata import (
    fake_color,
    fake_depth,
    quat_to_matrix,
    random_pose,
    seven_scenes_K,
    truncate_file,
    tum_default_times,
    write_color,
    write_depth_png,
    write_flat_seven_scenes,
    write_pose_txt,
    write_posenet_txt,
    write_seven_scenes,
    write_tum,
)
from reloc.data.io import DataError, DataWarning
from reloc.data.readers import (
    PoseNetText,
    SevenScenes,
    TUMRGBD,
    build_dataset,
    concat_datasets,
    detect_kind,
    list_seven_scenes_frames,
    list_tum_frames,
    scale_intrinsics,
    seven_scenes_intrinsics,
    seven_scenes_sequences,
    tum_intrinsics,
)
from reloc.data.schema import SAMPLE_KEYS
from reloc.common.geometry import matrix_to_pose, pose_errors, pose_to_matrix

REAL_7SCENES = Path("/work/shared/data/7scenes-redkitchen-frames-150-199")
REAL_TUM = Path("/work/shared/data/rgbd_dataset_freiburg1_rpy")


def _expected_pose(pose_file: Path) -> np.ndarray:
    T = np.loadtxt(pose_file)
    return matrix_to_pose(torch.from_numpy(T)).numpy()


def _raw_depth(path: Path) -> np.ndarray:
    return np.asarray(Image.open(path)).astype(np.int64)


def _assert_same_pose(a, b, tol=1e-5):
    a = torch.as_tensor(np.asarray(a, np.float64))[None]
    b = torch.as_tensor(np.asarray(b, np.float64))[None]
    pos, ang = pose_errors(a, b)
    assert pos.item() < tol and ang.item() < 1e-3, (a, b)


@pytest.fixture
def no_warnings():
    with warnings.catch_warnings():
        warnings.simplefilter("error", DataWarning)
        yield


# --------------------------------------------------------------------------- 7-Scenes: values


def test_seven_scenes_splits_and_values(tmp_path, no_warnings):
    scene = write_seven_scenes(tmp_path, sequences={"seq-01": 4, "seq-02": 3, "seq-03": 2}, train=[1, 3], test=[2])
    train = SevenScenes(scene, split="train")
    test = SevenScenes(scene, split="test")
    all_ = SevenScenes(scene, split="all")
    assert len(train) == 6 and len(test) == 3 and len(all_) == 9
    assert [f.sequence for f in train.frames] == ["seq-01"] * 4 + ["seq-03"] * 2
    assert [f.extra["frame"] for f in train.frames] == [0, 1, 2, 3, 0, 1]
    assert train.name == "chess" and train.conditions == ["normal"]

    s = train[5]
    assert set(s) == set(SAMPLE_KEYS)
    assert s["color"].dtype == torch.uint8 and s["color"].shape == (3, 48, 64)
    assert s["depth"].dtype == torch.float32 and s["depth"].shape == (1, 48, 64)
    assert s["pose"].dtype == torch.float32 and s["pose"].shape == (7,)
    assert s["K"].dtype == torch.float32 and s["K"].shape == (3, 3)
    assert s["sequence"] == "seq-03" and s["condition"] == "normal"
    assert s["path"].endswith("seq-03/frame-000001.color.png")

    # depth in metres = mm / 1000; 0 and 65535 both invalid → 0
    raw = _raw_depth(scene / "seq-03/frame-000001.depth.png")
    assert (raw == 0).any() and (raw == 65535).any()
    valid = (raw > 0) & (raw < 65535)
    d = s["depth"][0].numpy()
    np.testing.assert_allclose(d[valid], raw[valid] / 1000.0, rtol=1e-6)
    assert (d[~valid] == 0).all()

    # colour is the written image
    np.testing.assert_array_equal(
        s["color"].numpy(), np.asarray(Image.open(scene / "seq-03/frame-000001.color.png")).transpose(2, 0, 1)
    )
    # poses are the written matrices
    for f in all_.frames:
        np.testing.assert_allclose(f.pose, _expected_pose(f.color_path.with_name(f.color_path.name.replace("color.png", "pose.txt"))), atol=1e-7)
        assert f.pose[3] >= 0
    T = random_pose((0, "seq-02", 1))
    _assert_same_pose(test.frames[1].pose, matrix_to_pose(torch.from_numpy(T)).numpy())
    np.testing.assert_allclose(pose_to_matrix(torch.from_numpy(test.frames[1].pose)).numpy(), T, atol=1e-6)

    # K: f=585, c=(320, 240) at 640x480 scaled to 64x48 (c' = (c + 0.5)·0.1 − 0.5)
    np.testing.assert_allclose(s["K"].numpy(), [[58.5, 0, 31.55], [0, 58.5, 23.55], [0, 0, 1]], rtol=1e-6)


def test_seven_scenes_k_scaling_anisotropic(tmp_path):
    scene = write_seven_scenes(tmp_path, sequences={"seq-01": 1}, train=[1], test=None, size=(80, 30))
    K = SevenScenes(scene, "train").frames[0].K
    np.testing.assert_allclose(K, [[585 * 80 / 640, 0, 320.5 / 8 - 0.5], [0, 585 * 30 / 480, 240.5 / 16 - 0.5], [0, 0, 1]])
    np.testing.assert_allclose(scale_intrinsics(K, (80, 30), (640, 480)), seven_scenes_K((640, 480)))


def test_seven_scenes_intrinsics_sources(tmp_path):
    K_file = np.array([[50.0, 0, 31.5], [0, 51, 23.5], [0, 0, 1]])
    scene = write_seven_scenes(tmp_path, sequences={"seq-01": 2, "seq-02": 1}, intrinsics=K_file)
    np.testing.assert_allclose(SevenScenes(scene, "train").frames[0].K, K_file)
    K_user = np.array([[40.0, 0, 30], [0, 40, 20], [0, 0, 1]])
    np.testing.assert_allclose(SevenScenes(scene, "train", intrinsics=K_user).frames[0].K, K_user)
    with pytest.raises(ValueError, match="3x3"):
        SevenScenes(scene, "train", intrinsics=np.eye(4))


def test_seven_scenes_jpg_and_conditions(tmp_path):
    scene = write_seven_scenes(
        tmp_path,
        sequences={"seq-01": 2, "seq-02": 2, "seq-03": 1},
        train=[1],
        test=[2, 3],
        fmt="jpg",
        conditions={"seq-02": "night", "seq-03": "fast"},
    )
    ds = SevenScenes(scene, "test")
    assert ds.conditions == ["fast", "night"]
    assert [f.condition for f in ds.frames] == ["night", "night", "fast"]
    s = ds[0]
    assert s["path"].endswith(".color.jpg") and s["color"].shape == (3, 48, 64)
    assert s["condition"] == "night"
    assert SevenScenes(scene, "train").conditions == ["normal"]


def test_seven_scenes_bad_condition(tmp_path):
    scene = write_seven_scenes(tmp_path, conditions={"seq-01": "very dark"})
    with pytest.raises(DataError, match=r"seq-01/condition\.txt.*one word"):
        SevenScenes(scene, "train")


def test_seven_scenes_val_split(tmp_path):
    scene = write_seven_scenes(tmp_path, sequences={"seq-01": 2, "seq-02": 1, "seq-03": 1}, train=[1], test=[2], val=[3])
    val = SevenScenes(scene, "val")
    assert [f.sequence for f in val.frames] == ["seq-03"]
    scene2 = write_seven_scenes(tmp_path / "b")
    with pytest.raises(DataError, match=r"ValSplit\.txt.*does not exist"):
        SevenScenes(scene2, "val")


def test_seven_scenes_split_file_comments(tmp_path):
    scene = write_seven_scenes(tmp_path, sequences={"seq-01": 1, "seq-02": 1}, train=[2, 1], test=None, comments=True)
    (scene / "TrainSplit.txt").write_bytes("\ufeff# train\r\n\r\nsequence2   # the second\r\nsequence1\r\n\n\n".encode())
    assert [f.sequence for f in SevenScenes(scene, "train").frames] == ["seq-01", "seq-02"]


def test_seven_scenes_inf_poses_skipped_with_one_warning(tmp_path):
    scene = write_seven_scenes(
        tmp_path,
        sequences={"seq-01": 5, "seq-02": 4},
        train=[1, 2],
        inf_poses={"seq-01": [1, 3], "seq-02": [0]},
    )
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        ds = SevenScenes(scene, "train")
    ours = [w for w in rec if issubclass(w.category, DataWarning)]
    assert len(ours) == 1
    msg = str(ours[0].message)
    assert "skipped 3 frame(s)" in msg and "seq-01: 2" in msg and "seq-02: 1" in msg
    assert len(ds) == 6 and ds.skipped == {"seq-01": 2, "seq-02": 1}
    assert [f.extra["frame"] for f in ds.frames] == [0, 2, 4, 1, 2, 3]


def test_seven_scenes_all_inf_is_an_error(tmp_path):
    scene = write_seven_scenes(tmp_path, sequences={"seq-01": 2}, train=[1], test=None, inf_poses={"seq-01": [0, 1]})
    with pytest.warns(DataWarning), pytest.raises(DataError, match="no frame with a valid pose"):
        SevenScenes(scene, "train")


# ------------------------------------------------------------------------------- 7-Scenes: flat


def test_flat_seven_scenes(tmp_path, no_warnings):
    K = seven_scenes_K((64, 48))
    folder = write_flat_seven_scenes(tmp_path, n=4, start=150)
    ds = SevenScenes(folder, split="all")
    assert len(ds) == 4 and ds.layout == "flat"
    assert {f.sequence for f in ds.frames} == {folder.name}
    assert [f.extra["frame"] for f in ds.frames] == [150, 151, 152, 153]
    np.testing.assert_allclose(ds.frames[0].K, K, rtol=1e-7)
    np.testing.assert_allclose(ds.frames[2].pose, _expected_pose(folder / "frame-000152.pose.txt"), atol=1e-7)
    for split in ("train", "test", "val"):
        with pytest.raises(DataError, match=r"flat folder.*split files.*split='all'"):
            SevenScenes(folder, split=split)


def test_flat_seven_scenes_without_intrinsics_file_uses_default(tmp_path):
    folder = write_flat_seven_scenes(tmp_path, n=1, size=(128, 96), intrinsics=False)
    np.testing.assert_allclose(SevenScenes(folder, "all").frames[0].K, seven_scenes_K((128, 96)))


# --------------------------------------------------------------------------- 7-Scenes: errors


def test_missing_root(tmp_path):
    for cls in (SevenScenes, TUMRGBD, PoseNetText):
        with pytest.raises(DataError, match=r"nope.*does not exist"):
            cls(tmp_path / "nope")


def test_root_without_frames(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(DataError, match=r"empty.*neither seq-XX"):
        SevenScenes(tmp_path / "empty", "all")


def test_bad_split_name(tmp_path):
    scene = write_seven_scenes(tmp_path, sequences={"seq-01": 1})
    with pytest.raises(ValueError, match="split"):
        SevenScenes(scene, "training")


def test_split_file_bad_line(tmp_path):
    scene = write_seven_scenes(tmp_path)
    (scene / "TrainSplit.txt").write_text("sequence1\nseq-02\n")
    with pytest.raises(DataError, match=r"TrainSplit\.txt, line 2.*sequenceN.*seq-02"):
        SevenScenes(scene, "train")


def test_split_file_names_missing_sequence(tmp_path):
    scene = write_seven_scenes(tmp_path, train=[1, 4])
    with pytest.raises(DataError, match=r"TrainSplit\.txt.*sequence4.*seq-04 does not exist"):
        SevenScenes(scene, "train")


def test_missing_split_file(tmp_path):
    scene = write_seven_scenes(tmp_path, test=None)
    with pytest.raises(DataError, match=r"TestSplit\.txt.*does not exist"):
        SevenScenes(scene, "test")


@pytest.mark.parametrize("kind", ["depth.png", "pose.txt"])
def test_frame_missing_depth_or_pose(tmp_path, kind):
    scene = write_seven_scenes(tmp_path)
    (scene / f"seq-01/frame-000002.{kind}").unlink()
    with pytest.raises(DataError) as e:
        SevenScenes(scene, "train")
    msg = str(e.value)
    assert "frame-000002.color.png" in msg and f"frame-000002.{kind}" in msg


def test_frame_missing_colour(tmp_path):
    scene = write_seven_scenes(tmp_path)
    (scene / "seq-01/frame-000003.color.png").unlink()
    with pytest.raises(DataError, match=r"frame-000003\.(depth\.png|pose\.txt) has no colour image"):
        SevenScenes(scene, "train")


def test_depth_size_mismatch(tmp_path):
    scene = write_seven_scenes(tmp_path)
    write_depth_png(scene / "seq-01/frame-000002.depth.png", fake_depth((32, 24)))
    with pytest.raises(DataError) as e:
        SevenScenes(scene, "train")
    msg = str(e.value)
    assert "seq-01/frame-000002.depth.png" in msg and "32x24" in msg and "64x48" in msg


def test_colour_size_mismatch(tmp_path):
    scene = write_seven_scenes(tmp_path)
    write_color(scene / "seq-01/frame-000004.color.png", fake_color((66, 48)))
    with pytest.raises(DataError) as e:
        SevenScenes(scene, "train")
    msg = str(e.value)
    assert "frame-000004.color.png" in msg and "66x48" in msg and "expected 64x48" in msg


def test_sequences_may_differ_in_size(tmp_path):
    scene = write_seven_scenes(tmp_path / "a", sequences={"seq-01": 2}, train=[1], test=None)
    write_seven_scenes(tmp_path / "a", sequences={"seq-02": 1}, train=None, test=None, size=(32, 24))
    ds = SevenScenes(scene, "all")
    assert ds[0]["color"].shape == (3, 48, 64) and ds[2]["color"].shape == (3, 24, 32)
    np.testing.assert_allclose(ds.frames[2].K, seven_scenes_K((32, 24)))


@pytest.mark.parametrize("mode", ["L", "RGB"])
def test_depth_not_16bit(tmp_path, mode):
    scene = write_seven_scenes(tmp_path)
    p = scene / "seq-01/frame-000001.depth.png"
    Image.fromarray(np.zeros((48, 64), np.uint8)).convert(mode).save(p)
    with pytest.raises(DataError) as e:
        SevenScenes(scene, "train")
    msg = str(e.value)
    assert "seq-01/frame-000001.depth.png" in msg and repr(mode) in msg and "16-bit" in msg


def test_bad_pose_file(tmp_path):
    scene = write_seven_scenes(tmp_path)
    T = random_pose(1)
    T[:3, :3] *= 1.5
    write_pose_txt(scene / "seq-01/frame-000001.pose.txt", T)
    with pytest.raises(DataError, match=r"seq-01/frame-000001\.pose\.txt.*not a rigid"):
        SevenScenes(scene, "train")
    (scene / "seq-01/frame-000001.pose.txt").write_text("1 0 0 0\n0 1 0 0\n0 0 1 0\n")
    with pytest.raises(DataError, match=r"seq-01/frame-000001\.pose\.txt.*4 lines of 4"):
        SevenScenes(scene, "train")


def test_truncated_image_fails_on_access(tmp_path):
    scene = write_seven_scenes(tmp_path)
    truncate_file(scene / "seq-01/frame-000001.color.png", 0.5)
    truncate_file(scene / "seq-01/frame-000002.depth.png", 0.3)
    ds = SevenScenes(scene, "train")  # headers are intact
    ds[0]
    with pytest.raises(DataError, match=r"frame-000001\.color\.png.*(truncated|unreadable)"):
        ds[1]
    with pytest.raises(DataError, match=r"frame-000002\.depth\.png.*(truncated|unreadable)"):
        ds[2]


def test_garbage_image_fails_eagerly(tmp_path):
    scene = write_seven_scenes(tmp_path)
    (scene / "seq-01/frame-000001.color.png").write_bytes(b"garbage")
    with pytest.raises(DataError, match=r"frame-000001\.color\.png.*unreadable"):
        SevenScenes(scene, "train")


def test_indexing_is_fast(tmp_path):
    folder = tmp_path / "big"
    folder.mkdir()
    write_color(folder / "frame-000000.color.png", fake_color((8, 6)))
    write_depth_png(folder / "frame-000000.depth.png", fake_depth((8, 6)))
    write_pose_txt(folder / "frame-000000.pose.txt", random_pose(0))
    for kind in ("color.png", "depth.png", "pose.txt"):
        data = (folder / f"frame-000000.{kind}").read_bytes()
        for i in range(1, 1000):
            (folder / f"frame-{i:06d}.{kind}").write_bytes(data)
    t = time.perf_counter()
    ds = SevenScenes(folder, "all")
    elapsed = time.perf_counter() - t
    assert len(ds) == 1000
    assert elapsed < 3.0, f"indexing 1000 frames took {elapsed:.2f} s"


# ------------------------------------------------------------------------------------- TUM


def _parse_gt(path: Path) -> np.ndarray:
    return np.loadtxt(path, comments="#")


def test_tum_association_and_values(tmp_path):
    rgb, depth, gt = tum_default_times(8)
    # rgb 2: its depth is 0.03 s early (and nearer rgb 1, which keeps its own closer depth) →
    # dropped; rgb 5: no ground truth near it → dropped
    depth = depth.copy()
    depth[2] = rgb[2] - 0.03
    gt = gt[(np.abs(gt - rgb[5]) > 0.025)]
    # an extra depth frame close to rgb 6, but further than its own one: one-to-one keeps the closest
    depth = np.append(depth, rgb[6] + 0.015)
    root = write_tum(tmp_path, rgb_times=rgb, depth_times=depth, gt_times=gt)
    with pytest.warns(DataWarning) as rec:
        ds = TUMRGBD(root)
    msg = str(rec[0].message)
    assert "dropped 2 of 8" in msg and "1 without a depth image" in msg and "1 without ground truth" in msg
    assert ds.skipped == {"no_depth": 1, "no_groundtruth": 1}
    assert len(ds) == 6
    kept = [0, 1, 3, 4, 6, 7]
    t0 = rgb[0]
    np.testing.assert_allclose([f.extra["timestamp"] - t0 for f in ds.frames], rgb[kept] - t0, rtol=0, atol=1e-5)
    np.testing.assert_allclose(
        [f.extra["depth_timestamp"] - t0 for f in ds.frames], depth[kept] - t0, rtol=0, atol=1e-5
    )
    assert all(f.depth_path.name == f"{depth[k]:.6f}.png" for f, k in zip(ds.frames, kept))

    # poses: xyzw → wxyz, qw >= 0, nearest ground-truth line
    G = _parse_gt(root / "groundtruth.txt")
    assert (G[:, 7] < 0).any()  # the fake data does exercise the hemisphere flip
    for f in ds.frames:
        row = G[np.argmin(np.abs(G[:, 0] - f.extra["timestamp"]))]
        assert abs(row[0] - f.extra["timestamp"]) <= 0.02
        q = np.array([row[7], row[4], row[5], row[6]])
        q = q / np.linalg.norm(q)
        q = -q if q[0] < 0 else q
        np.testing.assert_allclose(f.pose[:3], row[1:4])
        np.testing.assert_allclose(f.pose[3:], q, atol=1e-12)
        assert f.depth_scale == 5000.0 and f.sequence == root.name

    s = ds[0]
    raw = _raw_depth(ds.frames[0].depth_path)
    valid = (raw > 0) & (raw < 65535)
    np.testing.assert_allclose(s["depth"][0].numpy()[valid], raw[valid] / 5000.0, rtol=1e-6)
    assert (s["depth"][0].numpy()[~valid] == 0).all()
    # freiburg1 (from the folder name: f 517.3 / 516.5, c 318.6 / 255.3), scaled from 640x480 to 64x48
    np.testing.assert_allclose(s["K"].numpy(), [[51.73, 0, 31.41], [0, 51.65, 25.08], [0, 0, 1]], rtol=1e-5)


def test_tum_one_to_one_depth(tmp_path):
    # two colour frames 10 ms apart compete for one depth frame: the closer one gets it
    t0 = 1305031102.0
    root = write_tum(
        tmp_path, rgb_times=[t0, t0 + 0.010], depth_times=[t0 + 0.007], gt_times=np.arange(t0 - 0.1, t0 + 0.1, 0.01)
    )
    with pytest.warns(DataWarning, match="1 without a depth image"):
        ds = TUMRGBD(root)
    assert len(ds) == 1 and abs(ds.frames[0].extra["timestamp"] - (t0 + 0.010)) < 1e-6


def test_tum_max_dt(tmp_path):
    t0 = 1305031102.0
    rgb = t0 + np.arange(4) * 0.1  # 10 Hz, depth 30 ms late
    root = write_tum(tmp_path, rgb_times=rgb, depth_times=rgb + 0.03, gt_times=np.arange(t0 - 0.1, t0 + 0.5, 0.01))
    with pytest.warns(DataWarning, match="4 without a depth image"), pytest.raises(DataError, match="max_dt=0.02"):
        TUMRGBD(root)
    with warnings.catch_warnings():
        warnings.simplefilter("error", DataWarning)
        assert len(TUMRGBD(root, max_dt=0.05)) == 4


@pytest.mark.parametrize(
    "name,preset", [("rgbd_dataset_freiburg2_desk", "freiburg2"), ("rgbd_dataset_freiburg3_long_office", "freiburg3")]
)
def test_tum_intrinsics_auto(tmp_path, name, preset, no_warnings):
    root = write_tum(tmp_path, name=name, n=2, size=(640, 480))
    K = TUMRGBD(root).frames[0].K
    fx, fy, cx, cy = {"freiburg2": (520.9, 521.0, 325.1, 249.7), "freiburg3": (535.4, 539.2, 320.1, 247.6)}[preset]
    np.testing.assert_allclose(K, [[fx, 0, cx], [0, fy, cy], [0, 0, 1]])


def test_tum_intrinsics_unknown_camera(tmp_path):
    root = write_tum(tmp_path, name="my_sequence", n=2)
    with pytest.raises(DataError, match=r"my_sequence.*intrinsics="):
        TUMRGBD(root)
    K = np.array([[50.0, 0, 32], [0, 50, 24], [0, 0, 1]])
    np.testing.assert_allclose(TUMRGBD(root, intrinsics=K).frames[0].K, K)
    np.testing.assert_allclose(TUMRGBD(root, intrinsics="freiburg3").frames[0].K[0, 0], 53.54)
    with pytest.raises(ValueError, match="freiburg4"):
        TUMRGBD(root, intrinsics="freiburg4")


def test_tum_bad_files(tmp_path):
    root = write_tum(tmp_path, n=3)
    (root / "groundtruth.txt").write_text("# header\n1305031102.1 1 2 3 0 0 0\n")
    with pytest.raises(DataError, match=r"groundtruth\.txt, line 2.*8 fields"):
        TUMRGBD(root)
    root = write_tum(tmp_path / "b", n=3)
    (root / "depth.txt").unlink()
    with pytest.raises(DataError, match=r"depth\.txt does not exist"):
        TUMRGBD(root)
    root = write_tum(tmp_path / "c", n=3)
    lines = (root / "rgb.txt").read_text().splitlines()
    (root / lines[4].split()[1]).unlink()
    with pytest.raises(DataError, match=lines[4].split()[1].replace(".", r"\.") + ".*does not exist"):
        TUMRGBD(root)
    root = write_tum(tmp_path / "d", n=3)
    lines = (root / "depth.txt").read_text().splitlines()
    Image.fromarray(np.zeros((48, 64), np.uint8)).save(root / lines[3].split()[1])
    with pytest.raises(DataError, match=lines[3].split()[1].replace(".", r"\.") + ".*'L'.*16-bit"):
        TUMRGBD(root)


def test_tum_split_and_concat(tmp_path, no_warnings):
    a = write_tum(tmp_path, name="rgbd_dataset_freiburg1_xyz", n=3)
    b = write_tum(tmp_path, name="rgbd_dataset_freiburg1_desk", n=2)
    assert len(TUMRGBD(a, split="train")) == 3
    with pytest.raises(ValueError, match="split"):
        TUMRGBD(a, split="everything")
    both = build_dataset("tum", [a, b], "train")
    assert len(both) == 5 and both.has_depth
    assert [f.sequence for f in both.frames] == [a.name] * 3 + [b.name] * 2
    assert set(both[4]) == set(SAMPLE_KEYS)


# ------------------------------------------------------------------- without ground truth (reloc.predict)


def test_folders_without_ground_truth_list_their_frames(tmp_path, no_warnings):
    """A 7-Scenes scene without pose files and a TUM folder without groundtruth.txt, through the readers' listing."""
    K_scene = np.array([[50.0, 0, 31.5], [0, 51, 23.5], [0, 0, 1]])
    scene = write_seven_scenes(tmp_path, sequences={"seq-01": 3, "seq-02": 2}, intrinsics=K_scene)
    for p in scene.rglob("*.pose.txt"):
        p.unlink()
    seq1, seq2 = scene / "seq-01", scene / "seq-02"
    assert detect_kind(scene) == detect_kind(seq1) == "7scenes" and seven_scenes_sequences(scene) == {1: seq1, 2: seq2}
    assert seven_scenes_sequences(seq1) == {}
    listed = list_seven_scenes_frames(seq1, poses=False)
    assert listed == [(i, seq1 / f"frame-{i:06d}.color.png", seq1 / f"frame-{i:06d}.depth.png", None) for i in range(3)]
    with pytest.raises(DataError, match=r"frame-000000\.color\.png has no pose file: expected .*frame-000000\.pose\.txt"):
        list_seven_scenes_frames(seq1)
    (seq2 / "frame-000001.depth.png").unlink()
    with pytest.raises(DataError, match=r"frame-000001\.color\.png has no depth file: .*16-bit PNG.*\); the hint$"):
        list_seven_scenes_frames(seq2, poses=False, depth_hint="; the hint")
    assert [d for _, _, d, _ in list_seven_scenes_frames(seq2, depth=False, poses=False)] == [None, None]
    # K: the sequence's camera-intrinsics.txt, else the scene's, else the 7-Scenes default at the image size
    np.testing.assert_allclose(seven_scenes_intrinsics(seq1, (64, 48), scene), K_scene)
    np.testing.assert_allclose(seven_scenes_intrinsics(seq1, (64, 48)), seven_scenes_K((64, 48)))
    with pytest.raises(DataError, match="has no pose file"):
        SevenScenes(scene, "all")

    tum = write_tum(tmp_path, n=4)
    (tum / "groundtruth.txt").unlink()
    assert detect_kind(tum) == "tum" and detect_kind(tmp_path) is None
    rgb = [ln.split() for ln in (tum / "rgb.txt").read_text().splitlines() if not ln.startswith("#")]
    dep = [ln.split() for ln in (tum / "depth.txt").read_text().splitlines() if not ln.startswith("#")]
    frames, skipped = list_tum_frames(tum, groundtruth=False)
    assert skipped == {"no_depth": 0, "no_groundtruth": 0}
    assert [f.color for f in frames] == [tum / r[1] for r in rgb] and [f.depth for f in frames] == [tum / r[1] for r in dep]
    np.testing.assert_allclose([f.timestamp for f in frames], [float(r[0]) for r in rgb], rtol=0, atol=1e-6)
    assert all(f.pose is None and f.pose_timestamp is None for f in frames)
    with pytest.raises(DataError, match=r"groundtruth\.txt does not exist"):
        TUMRGBD(tum)
    (tum / "depth.txt").unlink()  # an RGB-only model reads neither
    assert [f.depth for f in list_tum_frames(tum, depth=False, groundtruth=False)[0]] == [None] * 4
    np.testing.assert_allclose(tum_intrinsics("auto", tum, (640, 480))[0, 0], 517.3)



# 50 frames, blocks of 5 (block b = frames 5b .. 5b+4), period 4: blocks 3 and 7 are held out; gap 1
# drops the last frame before and the first frame after each held-out block from training
BLOCKS_5_4_1 = {"size": 5, "period": 4, "gap": 1}
TRAIN_5_4_1 = (
    [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13]  # blocks 0-2, less 14 (before block 3)
    + [21, 22, 23, 24, 25, 26, 27, 28, 29, 30, 31, 32, 33]  # blocks 4-6, less 20 (after 3) and 34 (before 7)
    + [41, 42, 43, 44, 45, 46, 47, 48, 49]  # blocks 8-9, less 40 (after block 7)
)
TEST_5_4_1 = [15, 16, 17, 18, 19, 35, 36, 37, 38, 39]  # blocks 3 and 7


@pytest.fixture(scope="module")
def tum50(tmp_path_factory):
    return write_tum(tmp_path_factory.mktemp("tum50"), n=50)


def _frames(ds) -> list[int]:
    """Positions of ``ds``'s frames in the sequence's 30 Hz timeline."""
    t0 = tum_default_times(1)[0][0]
    return [int(round((f.extra["timestamp"] - t0) * 30)) for f in ds.frames]


def test_tum_time_blocks_membership(tum50, no_warnings):
    train = TUMRGBD(tum50, split="train", time_blocks=BLOCKS_5_4_1)
    test = TUMRGBD(tum50, split="test", time_blocks=BLOCKS_5_4_1)
    val = TUMRGBD(tum50, split="val", time_blocks=BLOCKS_5_4_1)
    every = TUMRGBD(tum50, split="all", time_blocks=BLOCKS_5_4_1)
    assert _frames(train) == TRAIN_5_4_1 and _frames(test) == TEST_5_4_1
    assert [f.extra["frame"] for f in train.frames] == TRAIN_5_4_1
    assert [f.extra["time_block"] for f in test.frames] == [3] * 5 + [7] * 5
    assert _frames(val) == TEST_5_4_1  # val = test (a development split)
    assert _frames(every) == list(range(50))
    assert not set(TRAIN_5_4_1) & set(TEST_5_4_1)
    gap = {14, 20, 34, 40}
    assert set(TRAIN_5_4_1) | set(TEST_5_4_1) | gap == set(range(50)) and not gap & set(_frames(train))
    # no training frame is a time neighbour of a test frame
    assert not {i + d for i in TEST_5_4_1 for d in (-1, 1)} & set(TRAIN_5_4_1)
    assert train.time_blocks == BLOCKS_5_4_1 and train.split == "train"
    assert {f.sequence for f in train.frames} == {f.sequence for f in test.frames} == {tum50.name}
    assert set(test[0]) == set(SAMPLE_KEYS)
    # gap 0: the training split is every frame outside the held-out blocks
    no_gap = TUMRGBD(tum50, split="train", time_blocks={"size": 5, "period": 4, "gap": 0})
    assert _frames(no_gap) == [i for i in range(50) if i // 5 not in (3, 7)]
    # without time_blocks every split is the whole folder, as before
    plain = TUMRGBD(tum50, split="test")
    assert plain.time_blocks is None and _frames(plain) == list(range(50))
    assert "frame" not in plain.frames[0].extra


def test_tum_time_blocks_defaults_and_short_last_block(tum50, no_warnings):
    # defaults size 20, period 4, gap 2: blocks 0-19, 20-39, 40-49 (short); none held out → test empty
    ds = TUMRGBD(tum50, split="train", time_blocks={})
    assert ds.time_blocks == {"size": 20, "period": 4, "gap": 2} and len(ds) == 50
    # size 7, period 2: even blocks 0-6, 14-20, 28-34, 42-48 train; odd blocks 7-13, 21-27, 35-41 and
    # the short last block 7 (frame 49 alone) held out
    ds = TUMRGBD(tum50, split="test", time_blocks={"size": 7, "period": 2, "gap": 3})
    assert _frames(ds) == [*range(7, 14), *range(21, 28), *range(35, 42), 49]
    # gap 3: block 0 loses 4-6; blocks 2, 4, 6 (between two held-out blocks) lose 3 at each end and keep
    # only their middle frame
    ds = TUMRGBD(tum50, split="train", time_blocks={"size": 7, "period": 2, "gap": 3})
    assert _frames(ds) == [0, 1, 2, 3, 17, 31, 45]


def test_tum_time_blocks_counts_associated_frames(tmp_path, no_warnings):
    # blocks are cut over the associated frames: a colour frame without ground truth does not count
    rgb, depth, gt = tum_default_times(12)
    gt = gt[np.abs(gt - rgb[1]) > 0.025]
    root = write_tum(tmp_path, rgb_times=rgb, depth_times=depth, gt_times=gt)
    with pytest.warns(DataWarning, match="1 without ground truth"):
        ds = TUMRGBD(root, split="test", time_blocks={"size": 3, "period": 2, "gap": 0})
    # associated frames 0, 2, 3, ..., 11 → blocks [0 2 3] [4 5 6] [7 8 9] [10 11]; held out: 1 and 3
    assert _frames(ds) == [4, 5, 6, 10, 11]


@pytest.mark.parametrize(
    "blocks,match",
    [
        ({"size": 0}, r"time_blocks\.size.*>= 1.*got 0"),
        ({"period": 1}, r"time_blocks\.period.*>= 2.*got 1"),
        ({"gap": -1}, r"time_blocks\.gap.*>= 0.*got -1"),
        ({"size": 4, "gap": 2}, r"time_blocks\.gap.*2\*gap < size.*got 2"),
        ({"size": 20.5}, r"time_blocks\.size.*integer.*20\.5"),
        ({"period": True}, r"time_blocks\.period.*integer.*True"),
        ({"sise": 10}, r"time_blocks\.sise.*unknown key.*10.*size, period, gap"),
        ([20, 4, 2], r"time_blocks must be a mapping.*\[20, 4, 2\]"),
    ],
)
def test_tum_time_blocks_bad_values(tum50, blocks, match):
    with pytest.raises(ValueError, match=match):
        TUMRGBD(tum50, split="train", time_blocks=blocks)


def test_tum_time_blocks_empty_split(tum50, no_warnings):
    # 50 frames in blocks of 20: blocks 0, 1, 2 — none has b % 4 == 3
    with pytest.raises(DataError, match=r"tum50.*rgbd_dataset_freiburg1_xyz: split 'test' is empty under "
                                        r"time_blocks=\{'size': 20, 'period': 4, 'gap': 2\}"):
        TUMRGBD(tum50, split="test", time_blocks={"size": 20})
    with pytest.raises(DataError, match="split 'val' is empty"):
        TUMRGBD(tum50, split="val", time_blocks={"size": 20})
    assert len(TUMRGBD(tum50, split="all", time_blocks={"size": 20})) == 50
    # build_dataset passes time_blocks through, per folder of a list
    both = build_dataset("tum", [tum50, tum50], "test", time_blocks=BLOCKS_5_4_1)
    assert len(both) == 20

# --------------------------------------------------------------------------------- PoseNet


def test_posenet_text(tmp_path):
    root = write_posenet_txt(tmp_path, train={"seq1": 3, "seq3": 2}, test={"seq2": 2})
    ds = PoseNetText(root, "train")
    assert len(ds) == 5 and not ds.has_depth
    assert [f.sequence for f in ds.frames] == ["seq1"] * 3 + ["seq3"] * 2
    assert len(PoseNetText(root, "test")) == 2 and len(PoseNetText(root, "all")) == 7

    lines = (root / "dataset_train.txt").read_text().splitlines()[3:]
    for f, line in zip(ds.frames, lines):
        fields = line.split()
        assert f.color_path == root / fields[0]
        x, y, z, w, p, q, r = map(float, fields[1:])
        # the file: camera centre + world-to-camera rotation; ours: camera-to-world
        R_wc = quat_to_matrix([w, p, q, r])
        T = pose_to_matrix(torch.from_numpy(f.pose)).numpy()
        np.testing.assert_allclose(T[:3, :3], R_wc.T, atol=1e-5)
        np.testing.assert_allclose(T[:3, 3], [x, y, z])
        assert f.pose[3] >= 0
        # world-to-camera maps the camera centre to the camera origin
        np.testing.assert_allclose(R_wc @ (T[:3, 3] - np.array([x, y, z])), 0, atol=1e-9)
    # and it is the pose the fake data was generated from
    T_true = random_pose((0, "seq1", 1))
    _assert_same_pose(ds.frames[0].pose, matrix_to_pose(torch.from_numpy(T_true)).numpy(), tol=1e-5)

    s = ds[0]
    assert set(s) == set(SAMPLE_KEYS)
    assert s["depth"].shape == (1, 48, 64) and (s["depth"] == 0).all()
    assert s["color"].shape == (3, 48, 64)
    np.testing.assert_allclose(s["K"].numpy(), [[744.375 * 64 / 852, 0, 32], [0, 744.375 * 64 / 852, 24], [0, 0, 1]], rtol=1e-6)
    with pytest.raises(ValueError, match=r"needs depth.*has none.*RGB only"):
        ds.require_depth("DualStream")


def test_posenet_errors(tmp_path):
    root = write_posenet_txt(tmp_path)
    text = (root / "dataset_train.txt").read_text().splitlines()
    (root / "dataset_train.txt").write_text("\n".join(text + ["seq1/frame00001.png 1 2 3 1 0 0"]) + "\n")
    with pytest.raises(DataError, match=rf"dataset_train\.txt, line {len(text) + 1}.*8 fields"):
        PoseNetText(root, "train")
    (root / "dataset_train.txt").write_text("\n".join(text + ["seq1/missing.png 1 2 3 1 0 0 0"]) + "\n")
    with pytest.raises(DataError, match=r"dataset_train\.txt.*missing\.png does not exist"):
        PoseNetText(root, "train")
    (root / "dataset_train.txt").write_text("\n".join(text + ["seq1/frame00001.png 1 2 3 2 0 0 0"]) + "\n")
    with pytest.raises(DataError, match=r"dataset_train\.txt.*unit quaternion"):
        PoseNetText(root, "train")
    (root / "dataset_test.txt").unlink()
    with pytest.raises(DataError, match=r"dataset_test\.txt does not exist"):
        PoseNetText(root, "test")
    write_color(root / "seq1/frame00002.png", fake_color((60, 48)))
    (root / "dataset_train.txt").write_text("\n".join(text) + "\n")
    with pytest.raises(DataError, match=r"seq1/frame00002\.png is 60x48.*expected 64x48"):
        PoseNetText(root, "train")


# --------------------------------------------------------------------------------- factory


def test_build_dataset(tmp_path):
    scene = write_seven_scenes(tmp_path)
    assert isinstance(build_dataset("7scenes", scene, "train"), SevenScenes)
    assert isinstance(build_dataset("posenet", write_posenet_txt(tmp_path), "test"), PoseNetText)
    tum = build_dataset("tum", write_tum(tmp_path, n=2), "all", max_dt=0.02)
    assert isinstance(tum, TUMRGBD)
    with pytest.raises(ValueError, match=r"unknown dataset kind 'kitti'.*7scenes, tum, posenet"):
        build_dataset("kitti", scene, "train")


def test_concat_has_depth(tmp_path):
    a = SevenScenes(write_seven_scenes(tmp_path), "train")
    b = PoseNetText(write_posenet_txt(tmp_path), "train")
    c = concat_datasets([a, b])
    assert len(c) == len(a) + len(b) and not c.has_depth
    with pytest.raises(ValueError, match="needs depth"):
        c.require_depth("x")


# ------------------------------------------------------------------------------- real data


@pytest.mark.skipif(not REAL_TUM.is_dir(), reason="real TUM RGB-D sequence not available")
def test_real_tum_time_blocks():
    # 347 colour frames, one without ground truth within 20 ms: 346 associated frames = 17 blocks of 20
    # and one of 6; blocks 3, 7, 11, 15 held out (80 frames); 16 gap frames
    with pytest.warns(DataWarning, match="1 without ground truth"):
        train = TUMRGBD(REAL_TUM, split="train", time_blocks={"size": 20, "period": 4, "gap": 2})
    with pytest.warns(DataWarning):
        test = TUMRGBD(REAL_TUM, split="test", time_blocks={"size": 20, "period": 4, "gap": 2})
    assert len(train) == 250 and len(test) == 80
    assert not {f.color_path for f in train.frames} & {f.color_path for f in test.frames}
    np.testing.assert_allclose(train.frames[0].K, [[517.3, 0, 318.6], [0, 516.5, 255.3], [0, 0, 1]])


@pytest.mark.skipif(not REAL_7SCENES.is_dir(), reason="real 7-Scenes frames not available")
def test_real_seven_scenes_flat(no_warnings):
    ds = SevenScenes(REAL_7SCENES, split="all")
    assert len(ds) == 50
    assert [f.extra["frame"] for f in ds.frames] == list(range(150, 200))
    np.testing.assert_allclose(ds.frames[0].K, [[585, 0, 320], [0, 585, 240], [0, 0, 1]])
    s = ds[0]
    assert s["color"].shape == (3, 480, 640) and s["depth"].shape == (1, 480, 640)
    invalid = (s["depth"] == 0).float().mean().item()
    assert 0.08 < invalid < 0.16
    valid = s["depth"][s["depth"] > 0]
    assert 0.3 < valid.min().item() and valid.max().item() < 6.0
    np.testing.assert_allclose(s["pose"].numpy(), _expected_pose(REAL_7SCENES / "frame-000150.pose.txt"), atol=1e-6)
    # consecutive frames move a little
    pos, ang = pose_errors(torch.from_numpy(ds.frames[0].pose)[None], torch.from_numpy(ds.frames[1].pose)[None])
    assert pos.item() < 0.1 and ang.item() < 5
    for split in ("train", "test"):
        with pytest.raises(DataError, match="split='all'"):
            SevenScenes(REAL_7SCENES, split=split)
