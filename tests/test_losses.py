"""Losses against hand computations on a batch of two."""

from __future__ import annotations

import logging
import math

import pytest
import torch
from omegaconf import OmegaConf

from reloc.models.losses import (
    DualStreamLoss,
    EuclideanLoss,
    L1Loss,
    LearnedWeightingLoss,
    PoseLoss,
    build_dual_loss,
    build_loss,
    pose_distances,
)

# ground truth: positions at the origin; q1 = identity, q2 = 180° about x (qw = 0)
GT = torch.tensor(
    [
        [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0],
        [0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0],
    ]
)
# predictions: p̂1 = (1, 2, 3), p̂2 = (0, 0, 1); q̂1 = (0.9, 0.1, 0, 0), q̂2 = (0.5, 0.5, 0.5, 0.5) (raw)
PRED = torch.tensor(
    [
        [1.0, 2.0, 3.0, 0.9, 0.1, 0.0, 0.0],
        [0.0, 0.0, 1.0, 0.5, 0.5, 0.5, 0.5],
    ]
)
# by hand:
#   ‖p̂1 − p1‖² = 1 + 4 + 9 = 14, ‖p̂2 − p2‖² = 1            → Ep = (14 + 1) / (2·2) = 3.75
#   ‖q̂1 − q1‖² = 0.01 + 0.01 = 0.02, ‖q̂2 − q2‖² = 4·0.25 = 1 → Eq = (0.02 + 1) / (2·2) = 0.255
EP, EQ = 3.75, 0.255
#   L1: |p̂1 − p1|₁ = 6, |p̂2 − p2|₁ = 1 → 3.5;  |q̂1 − q1|₁ = 0.2, |q̂2 − q2|₁ = 2 → 1.1
L1P, L1Q = 3.5, 1.1


def test_euclidean_matches_hand_computation():
    lp, lq = pose_distances(PRED, GT, "euclidean")
    assert lp.item() == pytest.approx(3.75)
    assert lq.item() == pytest.approx(0.255)
    total, parts = EuclideanLoss(beta=250, pos_weight=1)(PRED, GT)
    assert total.item() == pytest.approx(3.75 + 250 * 0.255)  # 67.5
    assert parts["pos"].item() == pytest.approx(EP) and parts["ori"].item() == pytest.approx(EQ)
    assert parts["final"].item() == pytest.approx(67.5) and parts["total"].item() == pytest.approx(67.5)
    # depth-stream weights of the paper: 1.2·3.75 + 300·0.255 = 4.5 + 76.5
    total, _ = EuclideanLoss(beta=300, pos_weight=1.2)({"pose": PRED, "aux": []}, GT)
    assert total.item() == pytest.approx(81.0)


def test_ground_truth_quaternion_is_canonicalised():
    gt = GT.clone()
    gt[0, 3:] = torch.tensor([-1.0, 0.0, 0.0, 0.0])  # same rotation, qw < 0
    total, _ = EuclideanLoss(beta=250)(PRED, gt)
    assert total.item() == pytest.approx(67.5)


def test_raw_predicted_quaternion_is_used():
    pred = PRED.clone()
    pred[0, 3:] = torch.tensor([2.0, 0.0, 0.0, 0.0])  # not normalised: ‖(2,0,0,0) − (1,0,0,0)‖² = 1
    _, parts = EuclideanLoss()(pred, GT)
    assert parts["ori"].item() == pytest.approx((1.0 + 1.0) / 4)
    _, parts = PoseLoss(normalize_pred_quat=True)(pred, GT)
    assert parts["ori"].item() == pytest.approx((0.0 + 1.0) / 4)


def test_aux_weights():
    reg1 = GT.clone()  # perfect: 0
    reg2 = GT.clone()
    reg2[:, 0] += 1.0  # position off by 1 m on both: Ep = (1 + 1) / 4 = 0.5, Eq = 0
    out = {"pose": PRED, "aux": [reg1, reg2]}
    total, parts = EuclideanLoss(beta=250)(out, GT)
    assert total.item() == pytest.approx(0.3 * 0.0 + 0.3 * 0.5 + 1.0 * 67.5)  # 67.65
    assert parts["reg1"].item() == 0.0
    assert parts["reg2_pos"].item() == pytest.approx(0.5) and parts["reg2_ori"].item() == 0.0
    assert parts["pos"].item() == pytest.approx(EP)  # final head
    total, _ = EuclideanLoss(beta=250, aux_weights=(1.0, 2.0, 0.5))(out, GT)
    assert total.item() == pytest.approx(0.0 + 2.0 * 0.5 + 0.5 * 67.5)
    with pytest.raises(ValueError, match="0 or 2"):
        EuclideanLoss()({"pose": PRED, "aux": [reg1]}, GT)


def test_l1():
    lp, lq = pose_distances(PRED, GT, "l1")
    assert lp.item() == pytest.approx(3.5) and lq.item() == pytest.approx(1.1)
    total, parts = L1Loss(beta=250)(PRED, GT)
    assert total.item() == pytest.approx(3.5 + 250 * 1.1)  # 278.5
    assert parts["pos"].item() == pytest.approx(L1P)


def test_l2_distance():
    lp, lq = pose_distances(PRED, GT, "l2")
    assert lp.item() == pytest.approx((math.sqrt(14) + 1) / 2)
    assert lq.item() == pytest.approx((math.sqrt(0.02) + 1) / 2)


def test_learned_weighting_at_init_and_gradients():
    loss = LearnedWeightingLoss()  # L1 distances, s_x = 0, s_q = -3
    assert isinstance(loss.s_x, torch.nn.Parameter) and isinstance(loss.s_q, torch.nn.Parameter)
    assert loss.s_x.item() == 0.0 and loss.s_q.item() == -3.0
    assert {n for n, _ in loss.named_parameters()} == {"s_x", "s_q"}
    pred = PRED.clone().requires_grad_(True)
    total, parts = loss(pred, GT)
    # exp(0)·3.5 + 0 + exp(3)·1.1 − 3
    assert total.item() == pytest.approx(1.0 * 3.5 + 0.0 + math.exp(3) * 1.1 - 3.0)
    assert parts["s_q"].item() == -3.0
    total.backward()
    # d/ds_x = −exp(−s_x)·Lx + 1 = −2.5 ; d/ds_q = −exp(3)·1.1 + 1
    assert loss.s_x.grad.item() == pytest.approx(-2.5)
    assert loss.s_q.grad.item() == pytest.approx(-math.exp(3) * 1.1 + 1.0)
    assert pred.grad is not None


def test_learned_with_aux_heads_combines_distances_first():
    loss = LearnedWeightingLoss(distance="euclidean")
    reg = GT.clone()
    reg[:, 0] += 1.0  # Ep = 0.5, Eq = 0 for each aux head
    total, _ = loss({"pose": PRED, "aux": [reg, reg]}, GT)
    P = 0.3 * 0.5 + 0.3 * 0.5 + 3.75
    Q = 0.255
    assert total.item() == pytest.approx(P + 0.0 + math.exp(3) * Q - 3.0)


def _dual_out(requires_grad=False):
    color = PRED.clone().requires_grad_(requires_grad)
    depth = PRED.clone().requires_grad_(requires_grad)
    fused = GT.clone()
    fused[:, 1] += 1.0  # Ep = (1 + 1) / 4 = 0.5, Eq = 0 → fused loss 0.5
    fused.requires_grad_(requires_grad)
    return {"pose": fused, "color": {"pose": color, "aux": []}, "depth": {"pose": depth, "aux": []}}


def test_dual_stream_loss_stages_and_terms():
    out = _dual_out()
    loss = DualStreamLoss()  # stage 1 by default: colour (1, 250) + depth (1.2, 300)
    assert loss.terms == ("color", "depth")
    total, parts = loss(out, GT)
    assert total.item() == pytest.approx(67.5 + 81.0)
    assert parts["color/total"].item() == pytest.approx(67.5) and parts["depth/total"].item() == pytest.approx(81.0)
    assert parts["fused/total"].item() == pytest.approx(0.5)  # logged, not in the total
    total, _ = loss.set_terms(stage=2)(out, GT)
    assert total.item() == pytest.approx(0.5)
    total, _ = DualStreamLoss(stage=3)(out, GT)
    assert total.item() == pytest.approx(0.5)
    total, _ = DualStreamLoss(terms=["fused", "color"])(out, GT)
    assert total.item() == pytest.approx(67.5 + 0.5)
    total, _ = DualStreamLoss(terms=["color", "depth", "fused"], term_weights={"fused": 10})(out, GT)
    assert total.item() == pytest.approx(67.5 + 81.0 + 10 * 0.5)
    _, parts = DualStreamLoss(stage=2, log_inactive=False)(out, GT)
    assert not any(k.startswith("color/") for k in parts)


def test_dual_stream_loss_gradients_only_through_active_terms():
    out = _dual_out(requires_grad=True)
    total, _ = DualStreamLoss(stage=2)(out, GT)
    total.backward()
    assert out["pose"].grad is not None
    assert out["color"]["pose"].grad is None and out["depth"]["pose"].grad is None


def test_dual_stream_loss_missing_active_output():
    with pytest.raises(KeyError, match="color"):
        DualStreamLoss(stage=1)({"pose": PRED}, GT)
    total, _ = DualStreamLoss(stage=2)({"pose": PRED}, GT)  # stage 2 with precomputed features
    assert total.item() == pytest.approx(67.5)


EUCLIDEAN = "reloc.models.losses.EuclideanLoss"


def test_build_loss():
    cfg = {"_target_": EUCLIDEAN, "aux_weights": [0.3, 0.3, 1.0], "color": {"beta": 250}, "depth": {"beta": 300, "pos_weight": 1.2}}
    loss = build_loss(cfg, "depth")  # the shared keys and the stream's own
    assert isinstance(loss, EuclideanLoss) and loss(PRED, GT)[0].item() == pytest.approx(81.0)
    assert (build_loss(cfg, "color").beta, build_loss(cfg, "color").pos_weight) == (250.0, 1.0)
    assert build_loss(cfg, "fused").beta == 250.0  # a stream without an entry: the loss's own defaults
    assert isinstance(build_loss(OmegaConf.create({"_target_": "reloc.models.losses.L1Loss", "beta": 250})), L1Loss)
    learned = build_loss({"_target_": "reloc.models.losses.LearnedWeightingLoss", "distance": "l1", "s_q_init": -2.0})
    assert isinstance(learned, LearnedWeightingLoss) and learned.s_q.item() == -2.0
    with pytest.raises(ValueError, match="unexpected keyword argument 'betta'"):
        build_loss({"_target_": EUCLIDEAN, "color": {"betta": 1}}, "color")
    with pytest.raises(ValueError, match="unexpected keyword argument 's_x_init'"):
        build_loss({"_target_": EUCLIDEAN, "s_x_init": 1})
    with pytest.raises(ValueError, match="no _target_"):
        build_loss({"beta": 1})
    # a checkpoint's config from before loss configs named their _target_: the loss by its kind
    old = build_loss({"kind": "l1", "aux_weights": [0.3, 0.3, 1.0], "color": {"beta": 25.0}}, "color")
    assert isinstance(old, L1Loss) and old.beta == 25.0


def test_build_dual_stream_loss():
    cfg = OmegaConf.create({"_target_": EUCLIDEAN, "color": {"beta": 250}, "depth": {"beta": 600, "pos_weight": 1.2}})
    loss = build_dual_loss(cfg, ["color", "depth"])
    assert isinstance(loss, DualStreamLoss) and loss.terms == ("color", "depth")
    assert (loss.color.beta, loss.color.pos_weight) == (250.0, 1.0)
    assert (loss.depth.beta, loss.depth.pos_weight) == (600.0, 1.2)
    learned = build_dual_loss({"_target_": "reloc.models.losses.LearnedWeightingLoss"}, ["fused"])
    assert learned.terms == ("fused",) and learned.fused.weighting == "learned"
    assert {n for n, _ in learned.named_parameters()} == {"color.s_x", "color.s_q", "depth.s_x", "depth.s_q",
                                                         "fused.s_x", "fused.s_q"}
    with pytest.raises(ValueError, match="terms"):
        build_dual_loss(cfg, ["huber"])


def test_loss_on_real_models():
    from reloc.models import DualStream, PoseNet

    torch.manual_seed(0)
    m = PoseNet("tiny").train()
    x = torch.randn(2, 3, 64, 64)
    total, parts = EuclideanLoss()(m(x), GT)
    assert {"reg1", "reg2", "final", "pos", "ori"} <= set(parts)
    total.backward()
    assert m.aux1.fc.weight.grad is not None and m.head.fc.weight.grad is not None

    dual = DualStream(PoseNet("tiny"), PoseNet("tiny", in_channels=1), fusion_dim=256).train()
    out = dual(x, torch.randn(2, 1, 64, 64))
    total, parts = DualStreamLoss(stage=1)(out, GT)
    assert "color/reg1" in parts and "depth/reg2" in parts
    total.backward()
    assert dual.fusion.fc.weight.grad is None  # stage one: the fusion layers get nothing
    assert dual.depth_stream.head.fc.weight.grad is not None
