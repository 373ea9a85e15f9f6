"""Bayesian sampling (reloc.experiment.stages.sampling): Monte Carlo dropout over random crops, averaged with sign-aligned quaternions.

Untrained tiny networks (no training needed) on random raw batches, and a stub network with known outputs.
"""

import math

import numpy as np
import pytest
import torch
from torch import nn

from conftest import compose_train
from reloc.experiment.stages.sampling import aggregate, predict
from reloc.scoring.scorer import run_model
from reloc.common.geometry import normalize_pose
from reloc.models import dropout_modules
from reloc.experiment.stages.modules import STAGES


@pytest.fixture(scope="module")
def cfg(tmp_path_factory):
    return compose_train(["data=sevenscenes", "data.root=/nonexistent"], tmp_path_factory.mktemp("unused"))


def build(cfg, stage, **model):
    torch.manual_seed(0)
    model_cfg = {**dict(cfg.model), **model} if stage != "single" else {"_target_": "reloc.models.PoseNet", "name": "posenet", "backbone": "tiny", "input": "rgb"}
    return STAGES[stage](model=model_cfg, encoding=cfg.encoding, loss=cfg.loss, crop=cfg.crop)


def raw_batch(n=3, h=56, w=64, seed=0):
    g = torch.Generator().manual_seed(seed)
    K = torch.tensor([[60.0, 0, w / 2], [0, 60.0, h / 2], [0, 0, 1]]).repeat(n, 1, 1)
    q = normalize_pose(torch.cat([torch.zeros(n, 3), torch.randn(n, 4, generator=g)], 1))
    return {
        "color": torch.randint(0, 256, (n, 3, h, w), dtype=torch.uint8, generator=g),
        "depth": 0.5 + 3 * torch.rand(n, 1, h, w, generator=g),
        "K": K,
        "pose": torch.cat([torch.randn(n, 3, generator=g), q[:, 3:]], 1),
        "path": [f"frame-{i}" for i in range(n)],
        "sequence": ["seq-01"] * n,
        "condition": ["normal"] * n,
    }


def deterministic(module, batch):
    module.eval()
    with torch.no_grad():
        b = module.preprocess(batch, train=False)
        out = module.model(*module.net_inputs(b))
    return {h: normalize_pose(p.double()) for h, p in module.head_poses(out).items()}


@pytest.mark.parametrize("stage", ["finetune_all", "separate", "single"])
def test_one_crop_without_dropout_is_the_deterministic_prediction(cfg, stage):
    module = build(cfg, stage)
    batch = raw_batch()
    det = deterministic(module, batch)
    bayes = predict(module, batch, samples=1, dropout=False)
    assert set(bayes) == set(det)
    for h, (pose, pos_std, ori_std) in bayes.items():
        assert pose.shape == (3, 7) and pos_std.shape == (3,) and ori_std.shape == (3,)
        torch.testing.assert_close(pose, det[h], atol=1e-9, rtol=0)
        assert (pose[:, 3] >= 0).all()
        assert float(pos_std.abs().max()) == 0.0 and float(ori_std.max()) < 1e-6


def test_crops_of_a_frame_as_large_as_the_crop_are_all_the_same(cfg):
    """Frames exactly crop-sized: every random crop is the whole frame, so without dropout all N samples
    equal the deterministic prediction and the spread is zero; frame-major rows keep frames apart."""
    module = build(cfg, "finetune_all")
    batch = raw_batch(n=3, h=cfg.crop, w=cfg.crop, seed=1)
    det = deterministic(module, batch)
    bayes = predict(module, batch, samples=5, dropout=False)
    for h, (pose, pos_std, ori_std) in bayes.items():
        torch.testing.assert_close(pose, det[h], atol=1e-5, rtol=0)
        assert float(pos_std.max()) < 1e-5 and float(ori_std.max()) < 1e-2
    # the frames differ from each other, so a mix-up of rows would show
    assert (det["fused"][0] - det["fused"][1]).abs().max() > 1e-4


def test_dropout_sampling_spreads_and_leaves_batch_norm_alone(cfg):
    module = build(cfg, "finetune_all")
    module.train()  # predict must switch to eval itself (and restore this afterwards)
    bn = [m for m in module.modules() if isinstance(m, nn.BatchNorm2d)]
    assert bn, "the tiny backbone has batch norm"
    before = {k: v.clone() for k, v in module.state_dict().items()}
    seen = {"bn": set(), "dropout": set()}
    hooks = [m.register_forward_pre_hook(lambda m, a: seen["bn"].add(m.training)) for m in bn]
    hooks += [m.register_forward_pre_hook(lambda m, a: seen["dropout"].add(m.training)) for m in dropout_modules(module.model)]
    torch.manual_seed(0)
    out = predict(module, raw_batch(), samples=8)
    for h in hooks:
        h.remove()
    assert seen["bn"] == {False}, "batch norm must stay in eval mode while sampling"
    assert True in seen["dropout"], "dropout must be active while sampling"
    for k, v in module.state_dict().items():
        assert torch.equal(v, before[k]), f"sampling changed {k}"
    assert module.training and all(m.training for m in dropout_modules(module.model)), "modes not restored"
    for h, (pose, pos_std, ori_std) in out.items():
        assert (pos_std > 0).all() and (ori_std > 0).all(), h
        assert torch.allclose(pose[:, 3:].norm(dim=1), torch.ones(3, dtype=pose.dtype)) and (pose[:, 3] >= 0).all()
    # seeded: the same seed gives the same samples, another seed other ones
    torch.manual_seed(0)
    again = predict(module, raw_batch(), samples=8)
    torch.manual_seed(1)
    other = predict(module, raw_batch(), samples=8)
    assert torch.equal(again["fused"][0], out["fused"][0])
    assert not torch.equal(other["fused"][0], out["fused"][0])


class StubNet(nn.Module):
    """Returns the given per-row poses; has a dropout module so ``dropout_active`` has something to switch."""

    def __init__(self, poses):
        super().__init__()
        self.poses = poses
        self.drop = nn.Dropout(0.5)
        self.rows_seen = []

    def forward(self, rows):
        self.rows_seen.append(rows.clone())
        return {"pose": self.poses[rows]}


class StubStage(nn.Module):
    """The interface reloc.experiment.stages.sampling uses: preprocess, net_inputs, model, head_poses."""

    def __init__(self, poses, samples):
        super().__init__()
        self.model = StubNet(poses)
        self.samples = samples

    def preprocess(self, batch, train=False, n_crops=1):
        frames = batch["frame"]  # global frame numbers of this (sub)batch
        return {"frame_index": torch.arange(len(frames)).repeat_interleave(n_crops),
                "rows": (frames.repeat_interleave(n_crops) * n_crops + torch.arange(n_crops).repeat(len(frames)))}

    def net_inputs(self, b):
        return (b["rows"],)

    def head_poses(self, out):
        return {"pose": out["pose"]}


def rot_z(deg):
    a = math.radians(deg) / 2
    return [math.cos(a), 0.0, 0.0, math.sin(a)]


def test_quaternion_signs_and_position_spread():
    S = 4
    q = torch.tensor(normalize_pose(torch.tensor([[0, 0, 0, 0.3, -0.5, 0.2, 0.7]])).tolist()[0][3:], dtype=torch.float64)
    rows = [
        # frame 0: one rotation written as q and -q; positions at the corners of a 2 m square
        [0, 0, 0, *q], [2, 0, 0, *(-q)], [0, 2, 0, *q], [2, 2, 0, *(-q)],
        # frame 1: +-10 degrees about z, two of them with flipped signs: mean identity, RMS angle 10 degrees
        [1, 1, 1, *rot_z(10)], [1, 1, 1, *[-v for v in rot_z(-10)]], [1, 1, 1, *rot_z(-10)], [1, 1, 1, *[-v for v in rot_z(10)]],
    ]
    poses = torch.tensor(rows, dtype=torch.float64)
    module = StubStage(poses, S)
    out = predict(module, {"frame": torch.arange(2), "color": torch.zeros(2, 3, 1, 1)}, samples=S)
    pose, pos_std, ori_std = out["pose"]
    assert poses[:4, 3:].mean(0).abs().max() < 1e-12  # a plain average of q and -q would vanish
    torch.testing.assert_close(pose[0], torch.tensor([1.0, 1.0, 0.0, *q], dtype=torch.float64))
    torch.testing.assert_close(pose[1], torch.tensor([1.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0], dtype=torch.float64))
    assert pos_std[0] == pytest.approx(math.sqrt(2)) and pos_std[1] == pytest.approx(0.0, abs=1e-12)
    assert ori_std[0] == pytest.approx(0.0, abs=1e-6) and ori_std[1] == pytest.approx(10.0, rel=1e-9)


def test_max_rows_keeps_a_frames_samples_in_one_pass():
    S = 4
    g = torch.Generator().manual_seed(3)
    poses = torch.cat([torch.randn(5 * S, 3, generator=g), torch.randn(5 * S, 4, generator=g)], 1).double()
    whole = StubStage(poses, S)
    ref = predict(whole, {"frame": torch.arange(5), "color": torch.zeros(5, 3, 1, 1)}, samples=S)
    split = StubStage(poses, S)
    got = predict(split, {"frame": torch.arange(5), "color": torch.zeros(5, 3, 1, 1)}, samples=S, max_rows=9)
    assert [len(r) for r in split.model.rows_seen] == [8, 8, 4]  # 2 frames (8 rows) per pass, never a split frame
    for a, b in zip(ref["pose"], got["pose"]):
        assert torch.equal(a, b)


def test_rows_must_be_frame_major():
    S = 3
    poses = torch.randn(6, 7).double()
    module = StubStage(poses, S)
    inputs = {"frame_index": torch.tensor([0, 1, 0, 1, 0, 1])}  # crop-major: wrong
    with pytest.raises(ValueError, match="frame-major"):
        aggregate(module, inputs, {"pose": poses}, S)


def test_bad_sample_counts(cfg):
    module = build(cfg, "single")
    for bad in (0, -2, 2.5, True):
        with pytest.raises(ValueError, match="samples"):
            predict(module, raw_batch(), samples=bad)
    with pytest.raises(ValueError, match="samples"):
        run_model(module, [raw_batch()], samples=-1)


def test_run_model_sampling_matches_predict(cfg):
    """The evaluation core's Bayesian path is reloc.experiment.stages.sampling.predict (same seed, same numbers)."""
    module = build(cfg, "finetune_all")
    batch = raw_batch(n=4, seed=5)
    torch.manual_seed(7)
    ref = predict(module, batch, samples=3)
    torch.manual_seed(7)
    res = run_model(module, [batch], samples=3)
    assert res.samples == 3 and set(res.heads) == set(ref)
    for h, (pose, pos_std, ori_std) in ref.items():
        np.testing.assert_array_equal(res.heads[h].pose, pose.numpy())
        np.testing.assert_array_equal(res.heads[h].position_std_m, pos_std.numpy())
        np.testing.assert_array_equal(res.heads[h].orientation_std_deg, ori_std.numpy())


def test_sampled_crops_are_turned_back_before_they_are_averaged():
    """crop_pose: a network that predicts each crop's turned camera exactly averages back to the frame's pose."""
    from reloc.common.geometry import rotate_camera, rotation_between

    S = 3
    frame = torch.tensor([[1.0, 2.0, 3.0, 0.8, 0.2, -0.4, 0.4]], dtype=torch.float64)
    frame[:, 3:] /= frame[:, 3:].norm()
    dirs = torch.tensor([[0.05, 0.0, 1.0], [-0.03, 0.04, 1.0], [0.0, -0.06, 1.0]], dtype=torch.float64)
    turn = rotation_between(torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64).expand(S, 3), dirs)
    per_crop = rotate_camera(frame.expand(S, 7), turn)
    module = StubStage(per_crop, S)
    inputs = {"frame_index": torch.zeros(S, dtype=torch.long), "crop_rotation": turn.float()}
    pose, _, ori_std = aggregate(module, inputs, {"pose": per_crop}, S)["pose"]
    torch.testing.assert_close(pose[0], frame[0], atol=1e-6, rtol=0)
    assert ori_std[0] < 1e-3
    pose, _, ori_std = aggregate(module, {"frame_index": inputs["frame_index"]}, {"pose": per_crop}, S)["pose"]
    assert ori_std[0] > 1.0  # without the turns, the crops disagree by degrees
