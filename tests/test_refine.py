"""Refinement against a scene map (reloc.refine): analytic rooms ray-cast by tests/refine_scenes.py."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from reloc.common.geometry import pose_errors
from reloc.refine.refiner import AcceptRule, Refiner, choose_thresholds
from reloc.refine.scene_map import MapError, MapSettings, SceneMap, backproject, build_map, map_for_frames

from refine_scenes import BOXES, K, ROOM, matrix, perturbed, pose_of, render_depth, rotation, training_views, write_frame

pytestmark = pytest.mark.xdist_group("refine")

SETTINGS = {"frame_step": 1}


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    """The furnished room's training frames and their map."""
    folder = tmp_path_factory.mktemp("room")
    frames = [write_frame(folder, i, T) for i, T in enumerate(training_views())]
    return frames, build_map(frames, SETTINGS, name="room", source="tum")


def errors(pose, T):
    pe, oe = pose_errors(torch.from_numpy(np.asarray(pose, np.float64))[None], torch.from_numpy(pose_of(T))[None])
    return float(pe), float(oe)


def test_backproject_matches_the_pinhole_model():
    Kc = np.array([[100.0, 0, 20], [0, 100.0, 15], [0, 0, 1]])
    d = np.full((30, 40), 2.0)
    d[0, 1] = 0.0  # invalid: left out
    pts, idx = backproject(d, Kc, 1)
    assert len(pts) == 30 * 40 - 1 and 1 not in idx
    np.testing.assert_allclose(pts[0], [(0 - 20) / 100 * 2, (0 - 15) / 100 * 2, 2.0])
    # every second pixel: pixel (2u, 2v) of the image
    pts2, idx2 = backproject(np.full((30, 40), 2.0), Kc, 2)
    assert len(pts2) == 15 * 20
    np.testing.assert_allclose(pts2[21], [(2 - 20) / 100 * 2, (2 - 15) / 100 * 2, 2.0])


def test_map_points_lie_on_the_room_surfaces(room):
    frames, scene = room
    assert scene.meta["frames"] == len(frames) and scene.meta["skipped"] == {"pose": 0, "depth": 0}
    p = scene.points.astype(np.float64)
    lo, hi = ROOM
    # a point is on a wall, the floor, the ceiling or a box face (within the voxel's averaging)
    dist = np.min(np.abs(np.concatenate([p - lo, hi - p], axis=1)), axis=1)
    for blo, bhi in BOXES:
        outside = np.maximum(np.maximum(blo - p, p - bhi), 0).max(axis=1)
        inside = np.min(np.abs(np.concatenate([p - blo, bhi - p], axis=1)), axis=1)
        dist = np.minimum(dist, np.where(outside > 0, outside, inside))
    assert np.quantile(dist, 0.99) < 0.01


@pytest.mark.parametrize("coarse_method", ["gicp", "vgicp"])
@pytest.mark.parametrize("yaw", [60, 150, 240, 330])
def test_known_motion_is_recovered_from_a_far_start(room, yaw, coarse_method):
    """A camera seeing corners and furniture, started 0.3 m / 15 degrees off: recovered to < 1 mm / 0.05 degrees
    through either kind of coarse level."""
    _, scene = room
    T = matrix(np.array([1.9, 1.4, 1.3]), rotation(yaw, -10))
    start = perturbed(T, 0.3, 15.0, np.random.default_rng(yaw))
    assert errors(pose_of(start), T)[1] == pytest.approx(15.0, abs=1e-6)
    refiner = Refiner(map=SETTINGS, nearest_train=0, visual=None, accept={"inlier_fraction": 0.8},
                      coarse_method=coarse_method).use_map(scene)
    r = refiner.refine(render_depth(T), K, {"network": pose_of(start)})
    pe, oe = errors(r.pose, T)
    assert r.refined and r.status == "accepted" and r.start == "network"
    assert pe < 1e-3 and oe < 0.05
    assert r.fitness["inlier_fraction"] > 0.9 and r.fitness["rmse_m"] < 0.01


def test_the_coarse_levels_keep_a_right_pose_where_large_voxels_move_it(room):
    """Started at the true pose, an alignment level should stay there. Over 36 views of the furnished room, GICP on
    the map's points (the default coarse levels, 0.5 / 0.25 / 0.1 m) keeps two thirds within 1 cm and every one
    within 2.1 degrees; VGICP on 0.5 / 0.25 m Gaussian voxel maps, whose voxels merge a corner's surfaces, keeps
    fewer than half within 1 cm and turns one by 74 degrees (the reason ``coarse_method`` is ``gicp``)."""
    _, scene = room
    kept, turned = {}, {}
    for method, coarse in (("gicp", [0.5, 0.25, 0.1]), ("vgicp", [0.5, 0.25])):
        refiner = Refiner(map=SETTINGS, visual=None, coarse_method=method, coarse=coarse).use_map(scene)
        moved, angles = [], []
        for yaw in range(0, 360, 30):
            for position in ([1.9, 1.4, 1.3], [1.0, 2.5, 1.2], [3.0, 1.0, 1.5]):
                T = matrix(np.array(position), rotation(yaw, -10))
                (cloud, _), _ = refiner.source(render_depth(T), K)
                pe, oe = errors(pose_of(refiner._coarse(cloud, T).T_target_source), T)
                moved.append(pe)
                angles.append(oe)
        kept[method], turned[method] = float(np.mean(np.array(moved) < 0.01)), max(angles)
    assert kept["gicp"] >= 0.6 and turned["gicp"] < 5.0
    assert kept["gicp"] >= kept["vgicp"] + 0.15 and turned["vgicp"] > 30.0


def test_a_wrong_basin_of_a_symmetric_room_is_not_accepted(tmp_path):
    """An empty box room looks the same from a camera and from its mirror image through the room's centre: both fits
    explain the frame fully, so the margin between them is nil and the pose is not accepted."""
    frames = [write_frame(tmp_path, i, T, boxes=[]) for i, T in enumerate(training_views())]
    scene = build_map(frames, SETTINGS, source="tum")
    T = matrix(np.array([1.2, 1.0, 1.25]), rotation(210, 0))
    mirror = matrix(np.array([4.0, 3.0, 2.5]) - T[:3, 3], rotation(30, 0) @ np.diag([1, 1, 1]))
    # the mirror camera (180 degrees about the vertical through the centre) sees the same depth
    mirror[:3, :3] = np.diag([-1.0, -1.0, 1.0]) @ T[:3, :3]
    np.testing.assert_allclose(render_depth(mirror, boxes=[]), render_depth(T, boxes=[]), atol=1e-6)
    rng = np.random.default_rng(1)
    refiner = Refiner(map=SETTINGS, nearest_train=0, visual=None,
                      accept={"inlier_fraction": 0.5, "margin": 0.05}).use_map(scene)
    starts = {"network": pose_of(perturbed(mirror, 0.05, 2.0, rng)), "other": pose_of(perturbed(T, 0.05, 2.0, rng))}
    r = refiner.refine(render_depth(T, boxes=[]), K, starts)
    assert not r.refined and r.status == "rejected"
    assert r.fitness["margin"] < 0.05
    np.testing.assert_array_equal(r.pose, starts["network"])  # the network's pose stands, flagged


def test_a_frame_without_depth_keeps_the_network_pose(room):
    _, scene = room
    refiner = Refiner(map=SETTINGS, visual=None).use_map(scene)
    T = training_views()[0]
    start = pose_of(perturbed(T, 0.2, 5.0, np.random.default_rng(0)))
    depth = render_depth(T)
    depth[:, 10:] = 0.0  # 6% of the pixels valid: below min_valid_depth
    r = refiner.refine(depth, K, {"network": start})
    assert not r.refined and r.registered is None and "too little depth" in r.status
    np.testing.assert_array_equal(r.pose, start)
    assert all(math.isnan(v) for v in r.fitness.values())


def test_map_cache_is_reused_and_rebuilt_when_settings_change(room, tmp_path):
    frames, _ = room
    a, path_a = map_for_frames(frames, SETTINGS, cache_dir=tmp_path)
    mtime = path_a.stat().st_mtime_ns
    b, path_b = map_for_frames(frames, SETTINGS, cache_dir=tmp_path)
    assert path_b == path_a and path_a.stat().st_mtime_ns == mtime  # read, not rebuilt
    np.testing.assert_array_equal(a.points, b.points)
    c, path_c = map_for_frames(frames, {**SETTINGS, "voxel": 0.05}, cache_dir=tmp_path)
    assert path_c != path_a and len(c) < len(a)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([path_a.name, path_c.name])  # no temporary left


def test_a_map_of_other_frames_or_settings_is_refused_naming_both(room, tmp_path):
    frames, scene = room
    path = scene.save(tmp_path / "map.npz")
    with pytest.raises(MapError, match=r"built from the frames of dataset \w+ \(room\), not from those of dataset abc"):
        SceneMap.load(path, dataset="abc")
    with pytest.raises(MapError, match=r"voxel 0.02 \(map\) vs 0.05 \(asked\)"):
        SceneMap.load(path, settings={**SETTINGS, "voxel": 0.05})
    with pytest.raises(MapError, match="no such map file"):
        SceneMap.load(tmp_path / "missing.npz")
    (tmp_path / "bad.npz").write_text("not a map")
    with pytest.raises(MapError, match="not a reloc scene map"):
        SceneMap.load(tmp_path / "bad.npz")
    with pytest.raises(MapError, match="voxel=0: expected a size in metres > 0"):
        MapSettings.coerce({"voxel": 0})
    with pytest.raises(MapError, match="unknown key.*voxels"):
        MapSettings.coerce({"voxels": 0.1})


def test_invalid_poses_are_skipped_and_counted(room, caplog):
    import dataclasses

    frames, _ = room
    bad = [dataclasses.replace(frames[0], pose=np.full(7, np.nan)), *frames[1:]]
    scene = build_map(bad, SETTINGS, name="room")
    assert scene.meta["skipped"] == {"pose": 1, "depth": 0} and scene.meta["frames"] == len(frames) - 1
    assert "skipped 1 frame(s) with a non-finite pose" in caplog.text


def test_too_few_points_names_the_cause(tmp_path):
    T = training_views()[0]
    f = write_frame(tmp_path, 0, T)
    with pytest.raises(MapError, match=r"points after .* fewer than the 500 registration needs"):
        build_map([f], {"voxel": 2.0})
    empty = write_frame(tmp_path / "far", 0, T)
    with pytest.raises(MapError, match="none of its 1 frames has a finite pose and valid depth"):
        build_map([empty], {"max_depth": 0.1})


def test_thresholds_keep_the_precision_asked_for():
    rng = np.random.default_rng(0)
    inl = rng.uniform(0.3, 1.0, 200)
    correct = inl > 0.7  # the good fits are the ones explaining most of the frame
    fitness = [{"inlier_fraction": a, "degeneracy": 0.05, "visual_inliers": 0.0, "margin": 0.5} for a in inl]
    rule = choose_thresholds(fitness, correct, precision=0.99)
    accepted = np.array([rule.accepts(f) for f in fitness])
    assert rule.chosen_on == "val" and correct[accepted].all()
    assert accepted.sum() >= 0.9 * correct.sum()
    # nothing registered: nothing accepted
    none = choose_thresholds([{"inlier_fraction": math.nan}] * 3, [False] * 3)
    assert not none.accepts({"inlier_fraction": 1.0, "degeneracy": 1.0, "visual_inliers": 100.0, "margin": 1.0})


def test_the_free_space_threshold_chosen_is_at_most_the_largest_violation_of_a_right_pose():
    """A validation split whose frames are all right needs no violation check to reach its precision; the rule
    still refuses a violation that no right pose showed (here 0.004 at most), rather than leaving the check off."""
    viol = np.linspace(0.0, 0.004, 40)
    fitness = [{"inlier_fraction": 0.9, "degeneracy": 0.05, "visual_inliers": 0.0, "margin": 0.5,
                "free_space_violation": v} for v in viol]
    rule = choose_thresholds(fitness, [True] * 40, precision=0.99)
    assert rule.free_space_violation == pytest.approx(0.004)
    assert all(rule.accepts(f) for f in fitness)
    assert not rule.accepts({**fitness[0], "free_space_violation": 0.01})
    # a wrong fit among them with a larger violation does not raise the cap
    wrong = {**fitness[0], "free_space_violation": 0.3}
    rule = choose_thresholds(fitness + [wrong], [True] * 40 + [False], precision=0.99)
    assert rule.free_space_violation == pytest.approx(0.004) and not rule.accepts(wrong)


def test_the_visual_start_recovers_the_camera_from_its_keypoints(monkeypatch):
    """PnP on the keypoints of the map: 300 world points seen by a camera, each with its own descriptor, the
    query's keypoints their projections with 0.5 px of noise and 20 % of them matched to wrong points. RANSAC keeps
    exactly the 240 right matches and Levenberg-Marquardt on them puts the camera within 1 cm / 0.2 degrees."""
    from reloc.refine import features

    rng = np.random.default_rng(0)
    T = matrix(np.array([1.0, 2.0, 1.2]), rotation(40, -10))
    cam = np.c_[rng.uniform(-1.5, 1.5, (300, 2)), rng.uniform(1.5, 4.0, 300)]
    cam[:, :2] *= cam[:, 2:3] / 2.5
    world = cam @ T[:3, :3].T + T[:3, 3]
    desc = rng.integers(0, 256, (300, 32), dtype=np.uint8)
    uv = cam[:, :2] / cam[:, 2:3] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]] + rng.normal(0, 0.5, (300, 2))
    wrong = rng.choice(300, 60, replace=False)
    query_desc = desc.copy()
    query_desc[wrong] = desc[np.roll(wrong, 1)]  # these keypoints look like other map points
    monkeypatch.setattr(features, "detect", lambda color, n: (uv, query_desc))
    matcher = features.FeatureMatcher(world, desc, np.zeros(300, np.int32))
    pose, inliers = matcher.locate(np.zeros((3, 8, 8), np.uint8), K, np.array([0]))
    pe, oe = errors(pose, T)
    assert inliers == 240
    assert pe < 0.01 and oe < 0.2


def test_accept_rule_needs_geometry_or_a_visual_agreement():
    rule = AcceptRule(inlier_fraction=0.6, degeneracy=0.01, visual_inliers=30, margin=0.1)
    good = {"inlier_fraction": 0.9, "degeneracy": 0.02, "visual_inliers": 0.0, "margin": 0.5}
    assert rule.accepts(good)
    assert not rule.accepts({**good, "degeneracy": 0.001})  # a wall: a free direction
    assert rule.accepts({**good, "degeneracy": 0.001, "visual_inliers": 40})  # ... that the texture fixes
    assert not rule.accepts({**good, "margin": 0.05})
    assert not rule.accepts({**good, "inlier_fraction": 0.5})


def test_bad_settings_name_the_key():
    with pytest.raises(ValueError, match=r"coarse=\[0.25, 0.5\]: expected a list of sizes \(m\) > 0, largest first"):
        Refiner(coarse=[0.25, 0.5])
    with pytest.raises(ValueError, match="fine_method='icp': expected vgicp or gicp"):
        Refiner(fine_method="icp")
    with pytest.raises(ValueError, match="coarse_method='icp': expected vgicp or gicp"):
        Refiner(coarse_method="icp")
    with pytest.raises(ValueError, match="coarse_map_voxel=0: expected metres > 0"):
        Refiner(coarse_map_voxel=0)
    with pytest.raises(MapError, match="no map"):
        Refiner().refine(np.ones((4, 4)), K, {"n": np.r_[0, 0, 0, 1.0, 0, 0, 0]})


def test_free_space_violation_is_nil_at_the_right_pose_and_counts_the_furniture_a_slid_pose_misplaces(room):
    """A camera facing a box in front of a wall: at its true pose no map point lies in front of what it sees; slid
    0.3 m sideways (the wall behind still fits the depth), the box's map points land where the frame sees the wall
    far behind, in front of the observed surface."""
    _, scene = room
    T = matrix(np.array([1.9, 1.4, 1.3]), rotation(60, -10))
    depth = render_depth(T)
    refiner = Refiner(map=SETTINGS, visual=None).use_map(scene)
    assert refiner.free_space_violation(depth, K, T) < 0.005
    slid = T.copy()
    slid[:3, 3] += 0.3 * T[:3, 0]  # along the camera's x axis
    assert refiner.free_space_violation(depth, K, slid) > 0.05
    # nothing in view (the camera looks out of the map): no verdict
    away = T.copy()
    away[:3, 3] += 100.0
    assert math.isnan(refiner.free_space_violation(depth, K, away))
    # the rule: above its threshold, not accepted; a rule of 1.0 does not check it
    good = {"inlier_fraction": 0.9, "degeneracy": 0.02, "visual_inliers": 0.0, "margin": 0.5}
    assert not AcceptRule(inlier_fraction=0.6, free_space_violation=0.01).accepts({**good, "free_space_violation": 0.2})
    assert AcceptRule(inlier_fraction=0.6, free_space_violation=0.01).accepts({**good, "free_space_violation": 0.0})
    assert AcceptRule(inlier_fraction=0.6).accepts(good)


def test_a_frame_registered_again_from_the_same_starts_reuses_its_registration(room, monkeypatch):
    from reloc.refine import frames as frames_mod

    frames, scene = room
    refiner = Refiner(map=SETTINGS, nearest_train=0, visual=None, accept={"inlier_fraction": 0.8}).use_map(scene)
    starts = {"network": np.stack([perturbed_pose(f.pose, i) for i, f in enumerate(frames[:3])])}
    first = frames_mod.refine_frames(refiner, frames[:3], starts)
    assert all(r.refined for r in first)
    calls = []
    monkeypatch.setattr(refiner, "refine", lambda *a, **k: calls.append(a) or first[0])
    again = frames_mod.refine_frames(refiner, frames[:3], starts)
    assert not calls and [r.pose.tolist() for r in again] == [r.pose.tolist() for r in first]
    # judged by the refiner's current rule
    refiner.accept = AcceptRule(inlier_fraction=1.01)
    assert not any(r.refined for r in frames_mod.refine_frames(refiner, frames[:3], starts))
    # other starts are registered
    moved = {"network": starts["network"] + np.r_[0.01, 0, 0, 0, 0, 0, 0]}
    frames_mod.refine_frames(refiner, frames[:3], moved)
    assert len(calls) == 3


def test_frames_registered_by_worker_processes_give_the_results_of_one(room, monkeypatch):
    """refine_frames in two forked processes: every pose and fitness value bit-identical to one process's."""
    from reloc.refine import frames as frames_mod

    here = []  # registrations in this process (a forked worker counts in its own copy)
    one = frames_mod._register_one
    monkeypatch.setattr(frames_mod, "_register_one", lambda *a: here.append(1) or one(*a))
    frames, scene = room
    frames = frames[:frames_mod._MIN_PARALLEL]
    starts = {"network": np.stack([perturbed_pose(f.pose, i) for i, f in enumerate(frames)])}
    out = {}
    for workers in (1, 2):
        frames_mod._DONE.clear()
        refiner = Refiner(map=SETTINGS, visual=None, workers=workers, accept={"inlier_fraction": 0.8}).use_map(scene)
        out[workers] = frames_mod.refine_frames(refiner, frames, starts)
    assert len(here) == len(frames)  # one process: all here; two: none here
    assert [r.pose.tobytes() for r in out[2]] == [r.pose.tobytes() for r in out[1]]
    assert [np.array(list(r.fitness.values())).tobytes() for r in out[2]] == \
        [np.array(list(r.fitness.values())).tobytes() for r in out[1]]
    assert sum(r.refined for r in out[2]) >= 14  # real registrations, not fallbacks
    with pytest.raises(ValueError, match="workers=0"):
        Refiner(map=SETTINGS, workers=0)


def perturbed_pose(pose, seed):
    from reloc.common.geometry import pose_to_matrix

    T = pose_to_matrix(torch.from_numpy(np.asarray(pose, np.float64))).numpy()
    return pose_of(perturbed(T, 0.1, 5.0, np.random.default_rng(seed)))


def test_global_starts_recover_a_frame_whose_network_pose_is_in_another_part_of_the_room(room):
    """The network's pose 1.5 m and 120 degrees off (no local alignment reaches the frame's view): the training
    poses at which the frame's unaligned depth best fits the map give a start that does."""
    frames, scene = room
    T = perturbed(training_views()[5], 0.03, 1.0, np.random.default_rng(0))  # near a training view
    far = perturbed(T, 1.5, 120.0, np.random.default_rng(1))
    depth = render_depth(T)
    local = Refiner(map=SETTINGS, visual=None, global_starts=0, accept={"inlier_fraction": 0.0}).use_map(scene)
    assert errors(local.refine(depth, K, {"network": pose_of(far)}).registered, T)[0] > 0.3
    refiner = Refiner(map=SETTINGS, visual=None, global_starts=3, accept={"inlier_fraction": 0.0}).use_map(scene)
    r = refiner.refine(depth, K, {"network": pose_of(far)})
    assert r.start.startswith("train-")
    pe, oe = errors(r.registered, T)
    assert pe < 0.005 and oe < 0.2


def test_the_free_space_floor_is_what_training_frames_left_out_of_the_map_violate_at_their_own_poses(tmp_path):
    """A map from exact poses: frames it leaves out violate almost nothing at their poses (the voxels round the
    box edges). Depth images taken
    4 cm / 1.5 degrees away from their recorded poses (a real recording's sync and calibration errors): the
    left-out frames look through the map's surfaces at their poses, and the floor says how much."""
    from reloc.refine.frames import measure_free_space_floor

    views = training_views()
    exact = [write_frame(tmp_path / "exact", i, T) for i, T in enumerate(views)]
    refiner = Refiner(map={"frame_step": 2}, visual=None).use_map(build_map(exact, {"frame_step": 2}, source="tum"))
    exact_floor = measure_free_space_floor(refiner, exact)
    assert exact_floor < 0.03
    rng = np.random.default_rng(3)
    noisy = [write_frame(tmp_path / "noisy", i, perturbed(T, 0.04, 1.5, rng)) for i, T in enumerate(views)]
    noisy = [dataclasses.replace(f, pose=pose_of(T)) for f, T in zip(noisy, views)]  # the recorded poses
    refiner = Refiner(map={"frame_step": 2}, visual=None).use_map(build_map(noisy, {"frame_step": 2}, source="tum"))
    floor = measure_free_space_floor(refiner, noisy)
    assert floor > exact_floor + 0.05 and refiner.free_space_floor == floor
    # the violation of a left-out frame at its pose is reported over the floor
    d = render_depth(perturbed(views[1], 0.0, 0.0, rng))
    assert refiner.free_space_violation(d, K, views[1]) == pytest.approx(
        max(0.0, refiner.free_space_violation(d, K, views[1], floor=False) - floor))


def test_bad_start_counts_name_the_key():
    with pytest.raises(ValueError, match=r"global_starts=-1: expected an integer >= 0"):
        Refiner(global_starts=-1)
    with pytest.raises(ValueError, match=r"retries=1.5: expected an integer >= 0"):
        Refiner(retries=1.5)
    with pytest.raises(ValueError, match=r"max_inlier_threshold=0: expected a fraction in \(0, 1\]"):
        Refiner(max_inlier_threshold=0)
