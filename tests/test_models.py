"""Networks: shapes, train/eval behaviour, dropout control, fusion split, pretrained loading."""

from __future__ import annotations

import urllib.request

import pytest
import torch
import torchvision
from omegaconf import OmegaConf
from torch import nn

from reloc.models import (
    DualStream,
    PoseNet,
    PretrainedWeightsNotFound,
    adapt_first_conv_weight,
    available_backbones,
    build_backbone,
    build_model,
    dropout_active,
    dropout_modules,
    set_dropout,
)
from reloc.models.regressors import AuxPool

DUAL = "reloc.models.DualStream.build"
SMALL = "tiny"
B = 2


def _x(c: int, size: int = 64) -> torch.Tensor:
    g = torch.Generator().manual_seed(c * 1000 + size)
    return torch.randn(B, c, size, size, generator=g)


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


# ------------------------------------------------------------------------------------------
# backbones


@pytest.mark.parametrize("name", ["tiny", "mobilenet_v3_small", "resnet18", "resnet50", "mobilenet_v3_large"])
def test_backbone_taps(name):
    bb = build_backbone(name, in_channels=4).eval()
    with torch.no_grad():
        t = bb(_x(4))
    assert t["reg1"].shape[:2] == (B, bb.channels["reg1"])
    assert t["reg2"].shape[:2] == (B, bb.channels["reg2"])
    assert t["final"].shape == (B, bb.channels["final"])
    assert t["final_map"].ndim == 4


def test_registry_lists_required_backbones():
    names = set(available_backbones())
    assert {"googlenet", "resnet18", "resnet34", "resnet50", "mobilenet_v3_small", "tiny"} <= names
    with pytest.raises(ValueError, match="unknown backbone"):
        build_backbone("vgg_nope")


def test_backbone_rejects_wrong_channel_count():
    bb = build_backbone(SMALL, in_channels=3)
    with pytest.raises(ValueError, match="expected input"):
        bb(_x(4))


def test_aux_pool_is_posenet_pool_at_224():
    x = torch.randn(1, 8, 14, 14)  # inception4a map of a 224 px input
    assert torch.allclose(AuxPool()(x), nn.functional.avg_pool2d(x, 5, 3))
    assert AuxPool()(torch.randn(1, 8, 7, 7)).shape == (1, 8, 4, 4)  # 112 px input
    assert AuxPool()(torch.randn(1, 8, 2, 2)).shape == (1, 8, 4, 4)


# ------------------------------------------------------------------------------------------
# PoseNet


@pytest.mark.parametrize("c", [1, 3, 4, 6])
def test_posenet_shapes_train_and_eval(c):
    m = PoseNet(SMALL, in_channels=c)
    m.train()
    out = m(_x(c))
    assert out["pose"].shape == (B, 7)
    assert out["feat"].shape == (B, 2048)
    assert len(out["aux"]) == 2 and all(a.shape == (B, 7) for a in out["aux"])
    assert out["reg1_feat"].shape == (B, 1024) and out["reg2_feat"].shape == (B, 1024)
    m.eval()
    out = m(_x(c))
    assert out["pose"].shape == (B, 7) and out["feat"].shape == (B, 2048)
    assert out["aux"] == [] and "reg1_feat" not in out
    # asked for explicitly in eval
    out = m(_x(c), aux=True, features=True, taps=True)
    assert len(out["aux"]) == 2 and out["reg2_feat"].shape == (B, 1024)
    assert set(out["taps"]) >= {"reg1", "reg2", "final"}
    out = m(_x(c), features=True)
    assert out["aux"] == [] and out["reg1_feat"].shape == (B, 1024)


def test_posenet_without_aux_heads():
    m = PoseNet(SMALL, aux_heads=False).train()
    assert m.aux1 is None and m.aux2 is None
    assert m(_x(3))["aux"] == []
    with pytest.raises(RuntimeError, match="aux_heads=False"):
        m(_x(3), features=True)


def test_googlenet_shapes_112():
    m = PoseNet("googlenet", in_channels=6).train()
    assert m.backbone.channels == {"reg1": 512, "reg2": 528, "final": 1024}
    out = m(_x(6, 112))
    assert out["pose"].shape == (B, 7) and out["feat"].shape == (B, 2048)
    assert [a.shape for a in out["aux"]] == [(B, 7), (B, 7)]
    with torch.no_grad():
        taps = m.backbone.eval()(_x(6, 112))
    assert taps["reg1"].shape == (B, 512, 7, 7) and taps["reg2"].shape == (B, 528, 7, 7)
    assert taps["final"].shape == (B, 1024)
    assert m.backbone.conv1.conv.in_channels == 6


def test_googlenet_dual_stream_paper_sizes():
    m = build_model({"_target_": DUAL, "backbone": "googlenet", "color_channels": 3, "depth_channels": 3}).eval()
    with torch.no_grad():
        out = m(_x(3, 112), _x(3, 112) + 1)
    assert out["pose"].shape == (B, 7)
    assert out["color"]["feat"].shape == (B, 2048) and out["depth"]["feat"].shape == (B, 2048)
    assert out["concat"].shape == (B, 4096) and out["fused_feat"].shape == (B, 4096)
    assert m.fusion.fc.in_features == 4096 and m.fusion.fc.out_features == 4096


def test_eval_is_deterministic_and_train_is_not():
    m = PoseNet(SMALL, in_channels=3).eval()
    x = _x(3)
    with torch.no_grad():
        a, b = m(x)["pose"], m(x)["pose"]
    assert torch.equal(a, b)
    m.train()
    with torch.no_grad():
        a, b = m(x)["pose"], m(x)["pose"]
    assert not torch.equal(a, b)  # dropout


def test_set_dropout_turns_only_dropout_on():
    m = PoseNet(SMALL, in_channels=3).eval()
    drops = dropout_modules(m)
    assert len(drops) == 3 and all(isinstance(d, nn.Dropout) for d in drops)
    assert [d.p for d in drops] == [0.7, 0.7, 0.5]
    set_dropout(m, True)
    for mod in m.modules():
        assert mod.training == (mod in drops), type(mod).__name__
    x = _x(3)
    with torch.no_grad():
        o1, o2 = m(x), m(x)
    assert not torch.equal(o1["pose"], o2["pose"])  # dropout samples
    assert torch.equal(o1["feat"], o2["feat"])  # BatchNorm frozen, features before dropout
    assert o1["aux"] == []  # the model is still in eval mode
    set_dropout(m, False)
    assert not any(mod.training for mod in m.modules())
    with dropout_active(m):
        assert all(d.training for d in drops) and not m.backbone.training
    assert not any(mod.training for mod in m.modules())


def test_predict_normalises():
    m = PoseNet(SMALL).eval()
    p = m.predict(_x(3))
    assert p.shape == (B, 7) and not p.requires_grad
    assert torch.allclose(p[:, 3:].norm(dim=1), torch.ones(B), atol=1e-6)
    assert (p[:, 3] >= 0).all()


# ------------------------------------------------------------------------------------------
# dual stream


@pytest.mark.parametrize(
    "fusion,concat", [("final", 4096), ("regression1", 2048), ("regression2", 2048)]
)
@pytest.mark.parametrize("channels", [(3, 3), (3, 1), (4, 6)])
def test_dual_stream_shapes(fusion, concat, channels):
    cc, dc = channels
    m = DualStream(PoseNet(SMALL, cc), PoseNet(SMALL, dc), fusion=fusion)
    m.train()
    out = m(_x(cc), _x(dc))
    assert out["pose"].shape == (B, 7)
    assert out["concat"].shape == (B, concat)
    assert out["fused_feat"].shape == (B, 4096)
    for s in ("color", "depth"):
        assert out[s]["pose"].shape == (B, 7) and out[s]["feat"].shape == (B, 2048)
        assert len(out[s]["aux"]) == 2
    m.eval()
    out = m(_x(cc), _x(dc))
    assert out["color"]["aux"] == [] and out["depth"]["aux"] == []


def test_dual_stream_submodules():
    m = DualStream(PoseNet(SMALL), PoseNet(SMALL))
    assert isinstance(m.color_stream, PoseNet) and isinstance(m.depth_stream, PoseNet)
    fusion_params = {id(p) for p in m.fusion.parameters()}
    assert id(m.fusion.fc.weight) in fusion_params and id(m.fusion.pose.xyz.weight) in fusion_params
    assert id(m.fusion.pose.wpqr.bias) in fusion_params
    n_all = sum(1 for _ in m.parameters())
    n_parts = sum(1 for s in (m.color_stream, m.depth_stream, m.fusion) for _ in s.parameters())
    assert n_all == n_parts  # nothing outside the three submodules


@pytest.mark.parametrize("fusion", ["final", "regression1", "regression2"])
def test_stream_features_plus_fusion_forward_equals_forward(fusion):
    m = DualStream(PoseNet(SMALL, 3), PoseNet(SMALL, 3), fusion=fusion).eval()
    c, d = _x(3), _x(3) * 0.5
    with torch.no_grad():
        out = m(c, d)
        feats = m.stream_features(c, d)
        pose = m.fusion_forward(feats)
    assert torch.equal(feats, out["concat"])
    assert torch.equal(pose, out["pose"])
    with pytest.raises(ValueError, match="concatenated"):
        m.fusion_forward(feats[:, :10])


def test_freeze_streams():
    m = DualStream(PoseNet(SMALL), PoseNet(SMALL)).freeze_streams()
    m.train()
    assert not m.color_stream.training and not m.depth_stream.training and m.fusion.training
    assert not any(p.requires_grad for p in m.color_stream.parameters())
    assert all(p.requires_grad for p in m.fusion.parameters())
    out = m(_x(3), _x(3))
    out["pose"].sum().backward()
    assert m.fusion.fc.weight.grad is not None
    m.freeze_streams(False).train()
    assert m.color_stream.training and all(p.requires_grad for p in m.depth_stream.parameters())


def test_regression_fusion_needs_aux_heads():
    with pytest.raises(ValueError, match="aux_heads"):
        DualStream(PoseNet(SMALL, aux_heads=False), PoseNet(SMALL), fusion="regression1")
    with pytest.raises(ValueError, match="fusion must be"):
        DualStream(PoseNet(SMALL), PoseNet(SMALL), fusion="early")


# ------------------------------------------------------------------------------------------
# build_model / hparams


def test_build_model_posenet_and_round_trip():
    cfg = OmegaConf.create({"_target_": "reloc.models.PoseNet", "name": "posenet", "input": "rgbd",
                            "backbone": SMALL, "dropout": 0.3})
    m = build_model(cfg, in_channels=4)  # the stage's keys (name, input) are not the network's; it gives the channels
    assert isinstance(m, PoseNet) and m.in_channels == 4 and m.head.dropout.p == 0.3
    assert m.hparams_dict["_target_"] == "reloc.models.PoseNet" and m.hparams_dict["name"] == "posenet"
    m2 = build_model(m.hparams_dict, load_pretrained=False)
    assert {k: v.shape for k, v in m.state_dict().items()} == {k: v.shape for k, v in m2.state_dict().items()}
    with pytest.raises(ValueError, match="unexpected keyword argument 'in_chanels'"):
        build_model({"_target_": "reloc.models.PoseNet", "backbone": SMALL, "in_chanels": 4})
    # a checkpoint's config from before model configs named their _target_: the network by its name
    assert isinstance(build_model({"name": "posenet", "backbone": SMALL}), PoseNet)
    with pytest.raises(ValueError, match="no _target_"):
        build_model({"name": "vgg", "backbone": SMALL})


def test_build_model_dual_stream_and_round_trip():
    cfg = {
        "_target_": DUAL, "name": "dual_stream", "backbone": SMALL, "color_channels": 3, "depth_channels": 1,
        "fusion": "regression1", "fusion_dim": 512, "dropout": 0.4, "depth_encoding": "single", "fusion_init": "color",
    }  # fmt: skip
    m = build_model(cfg)
    assert isinstance(m, DualStream) and m.fusion_point == "regression1"
    assert m.depth_stream.in_channels == 1 and m.fusion.out_dim == 512 and m.fusion.dropout.p == 0.4
    assert m.color_stream.head.dropout.p == 0.4
    hp = m.hparams_dict
    assert hp["_target_"] == DUAL and hp["depth"]["in_channels"] == 1 and hp["color"]["in_channels"] == 3
    m2 = build_model(OmegaConf.create(hp), load_pretrained=False)
    assert {k: v.shape for k, v in m.state_dict().items()} == {k: v.shape for k, v in m2.state_dict().items()}
    out = m2.eval()(_x(3), _x(1))
    assert out["concat"].shape == (B, 2048) and out["fused_feat"].shape == (B, 512)
    with pytest.raises(ValueError, match="color_channels"):
        build_model({"_target_": DUAL, "backbone": SMALL, "in_channels": 3})


# ------------------------------------------------------------------------------------------
# pretrained weights


def test_adapt_first_conv_rule():
    w = torch.arange(2 * 3 * 1 * 1, dtype=torch.float32).reshape(2, 3, 1, 1)  # filters (0,1,2), (3,4,5)
    four = adapt_first_conv_weight(w, 4)
    assert torch.equal(four[:, :3], w)
    assert four[:, 3].flatten().tolist() == [1.0, 4.0]  # mean of (0,1,2) and of (3,4,5)
    one = adapt_first_conv_weight(w, 1)
    assert one.flatten().tolist() == [3.0, 12.0]  # sums
    six = adapt_first_conv_weight(w, 6, mode="scaled")
    assert six[0].flatten().tolist() == pytest.approx([0.0, 0.5, 1.0, 0.5, 0.5, 0.5])  # · 3/6
    # the "scaled" rule preserves the response to a channel-replicated input
    x = torch.full((1, 1, 1, 1), 2.0)
    conv3 = nn.functional.conv2d(x.repeat(1, 3, 1, 1), w)
    assert torch.allclose(nn.functional.conv2d(x.repeat(1, 6, 1, 1), six), conv3)
    assert torch.allclose(nn.functional.conv2d(x, one), conv3)


def _save_rgb_state_dict(tmp_path, backbone="tiny"):
    sd = build_backbone(backbone, in_channels=3).state_dict()
    sd = {k: v.clone() for k, v in sd.items()}
    path = tmp_path / f"{backbone}_rgb.pt"
    torch.save(sd, path)
    return path, sd


@pytest.mark.parametrize("c", [1, 4, 6])
def test_first_conv_adaptation_from_state_dict_file(tmp_path, c):
    path, sd = _save_rgb_state_dict(tmp_path)
    m = PoseNet(SMALL, in_channels=c, pretrained=str(path))
    w = m.backbone.stem[0].weight.detach()
    w_rgb = sd["stem.0.weight"]
    assert w.shape[1] == c
    if c == 1:
        assert torch.allclose(w[:, 0], w_rgb.sum(dim=1))
    else:
        assert torch.equal(w[:, :3], w_rgb)
        for extra in range(3, c):
            assert torch.allclose(w[:, extra], w_rgb.mean(dim=1))
    report = m.pretrained_report
    assert report.adapted == ["stem.0.weight"] and report.complete
    assert torch.equal(m.backbone.stage3[0].weight, sd["stage3.0.weight"])  # everything else as saved
    assert m.hparams_dict["pretrained"] == str(path)


def test_first_conv_adaptation_googlenet(tmp_path):
    sd = torchvision.models.googlenet(weights=None, aux_logits=False, init_weights=True).state_dict()
    path = tmp_path / "places365_googlenet.pt"
    torch.save({"state_dict": sd}, path)  # checkpoint layout is unwrapped
    bb = build_backbone("googlenet", in_channels=4, pretrained=path)
    w = bb.conv1.conv.weight.detach()
    assert torch.equal(w[:, :3], sd["conv1.conv.weight"])
    assert torch.allclose(w[:, 3], sd["conv1.conv.weight"].mean(dim=1))
    rep = bb.pretrained_report
    assert rep.missing == [] and rep.unexpected == [] and rep.mismatched == []
    assert set(rep.ignored) == {"fc.weight", "fc.bias"}
    assert torch.equal(bb.inception5b.branch1.conv.weight, sd["inception5b.branch1.conv.weight"])


def test_load_report_missing_unexpected_mismatch(tmp_path):
    _, sd = _save_rgb_state_dict(tmp_path)
    del sd["stage2.0.weight"]  # missing
    sd["bogus.weight"] = torch.zeros(3)  # unexpected
    sd["stage3.0.weight"] = torch.zeros(7, 7, 3, 3)  # shape mismatch
    sd["fc.weight"] = torch.zeros(10, 192)  # a classifier: ignored
    path = tmp_path / "broken.pt"
    torch.save(sd, path)
    fresh = build_backbone(SMALL, in_channels=3)
    torch.manual_seed(0)
    bb = build_backbone(SMALL, in_channels=3, pretrained=str(path))
    rep = bb.pretrained_report
    assert rep.missing == ["stage2.0.weight"]
    assert rep.unexpected == ["bogus.weight"]
    assert rep.mismatched == [("stage3.0.weight", (7, 7, 3, 3), (192, 128, 3, 3))]
    assert rep.ignored == ["fc.weight"]
    assert not rep.complete
    s = rep.summary()
    assert "missing" in s and "bogus.weight" in s and "stage3.0.weight" in s
    assert bb.stage3[0].weight.shape == fresh.stage3[0].weight.shape  # kept its own init
    assert torch.equal(bb.stage1[0][0].weight, sd["stage1.0.0.weight"])


def test_posenet_state_dict_with_backbone_prefix(tmp_path):
    src = PoseNet(SMALL, in_channels=3)
    path = tmp_path / "posenet.pt"
    torch.save(src.state_dict(), path)
    m = PoseNet(SMALL, in_channels=4, pretrained=path)
    rep = m.pretrained_report
    assert rep.missing == [] and rep.adapted == ["stem.0.weight"]
    assert all(k.startswith(("aux1.", "aux2.", "head.")) for k in rep.unexpected)
    assert torch.equal(m.backbone.stage2[0].weight, src.backbone.stage2[0].weight)


def _forbid_network(monkeypatch):
    def boom(*a, **k):
        raise AssertionError("network access attempted")

    monkeypatch.setattr(torch.hub, "load_state_dict_from_url", boom)
    monkeypatch.setattr(torch.hub, "download_url_to_file", boom)
    monkeypatch.setattr(urllib.request, "urlopen", boom)
    import torchvision.models._api as tv_api

    monkeypatch.setattr(tv_api, "load_state_dict_from_url", boom)


def test_imagenet_without_cache_is_a_clear_error(tmp_path, monkeypatch):
    _forbid_network(monkeypatch)
    monkeypatch.setattr(torch.hub, "get_dir", lambda: str(tmp_path / "hub"))
    with pytest.raises(PretrainedWeightsNotFound) as err:
        PoseNet("googlenet", pretrained="imagenet")
    msg = str(err.value)
    assert str(tmp_path / "hub" / "checkpoints" / "googlenet-1378be20.pth") in msg and "never downloads" in msg
    with pytest.raises(PretrainedWeightsNotFound, match="no ImageNet weights"):
        build_backbone("tiny", pretrained="imagenet")
    with pytest.raises(FileNotFoundError, match="not found"):
        build_backbone("tiny", pretrained=str(tmp_path / "nope.pt"))


def test_imagenet_from_local_cache(tmp_path, monkeypatch):
    _forbid_network(monkeypatch)
    ckpt = tmp_path / "hub" / "checkpoints"
    ckpt.mkdir(parents=True)
    sd = torchvision.models.mobilenet_v3_small(weights=None).state_dict()
    torch.save(sd, ckpt / "mobilenet_v3_small-047dcff4.pth")
    monkeypatch.setattr(torch.hub, "get_dir", lambda: str(tmp_path / "hub"))
    bb = build_backbone("mobilenet_v3_small", in_channels=4, pretrained="imagenet")
    rep = bb.pretrained_report
    assert rep.missing == [] and rep.unexpected == [] and rep.mismatched == []
    assert rep.adapted == ["features.0.0.weight"]
    assert all(k.startswith("classifier.") for k in rep.ignored) and rep.ignored
    w = bb.features[0][0].weight.detach()
    assert torch.equal(w[:, :3], sd["features.0.0.weight"])
    assert torch.allclose(w[:, 3], sd["features.0.0.weight"].mean(dim=1))


@pytest.mark.parametrize("fusion", ["final", "regression1", "regression2"])
def test_warm_started_fusion_reproduces_the_stream_regressors(fusion):
    """fusion_init=color: the fused pose equals the colour stream's exactly; mean: the mean of both streams'."""
    model = build_model({"_target_": DUAL, "backbone": SMALL, "fusion": fusion, "fusion_dim": 4096,
                         "depth_channels": 1}).eval()
    with torch.no_grad():
        for m in model.modules():  # pose layers that depend on the input, and position outputs not at the origin
            if hasattr(m, "xyz_mean"):
                m.xyz.weight.normal_(std=0.5)
                m.wpqr.weight.normal_(std=0.5)
                m.xyz_mean.copy_(torch.tensor([1.0, -2.0, 0.5]))
                m.xyz_scale.copy_(torch.tensor([0.3, 0.2, 0.1]))
                m.set_orientation_scale(torch.tensor([0.1, 0.4, 0.25, 0.5]))  # standardize_orientation
        color, depth = _x(3), _x(1)
        aux = 0 if fusion == "regression1" else 1
        stream = (lambda out: out["pose"]) if fusion == "final" else (lambda out: out["aux"][aux])
        before = model(color, depth, aux=True)
        model.warm_start_fusion((1.0, 0.0))
        after = model(color, depth, aux=True)
        assert not torch.allclose(before["pose"], stream(before["color"]), atol=1e-3)
        torch.testing.assert_close(after["pose"], stream(after["color"]), rtol=0, atol=1e-5)
        model.warm_start_fusion((0.5, 0.5))
        mean = model(color, depth, aux=True)
        torch.testing.assert_close(mean["pose"], (stream(mean["color"]) + stream(mean["depth"])) / 2, rtol=0, atol=1e-5)
    with pytest.raises(ValueError, match="fusion_dim >= "):
        build_model({"_target_": DUAL, "backbone": SMALL, "fusion_dim": 64}).warm_start_fusion()


def test_pose_prior_standardises_positions_inside_the_network():
    from reloc.models import set_pose_prior

    poses = torch.tensor([[1.0, 2.0, 0.5, 1, 0, 0, 0], [3.0, 2.2, 0.5, 1, 0, 0, 0], [2.0, 1.8, 0.5, 0.8, 0.6, 0, 0]])
    m = PoseNet(SMALL, in_channels=3).eval()
    prior = set_pose_prior(m, poses)
    assert prior["xyz_mean"] == pytest.approx([2.0, 2.0, 0.5])
    # per-axis std (population), at least 5 cm on an axis the camera does not move along
    assert prior["xyz_scale"] == pytest.approx([(2 / 3) ** 0.5, (0.08 / 3) ** 0.5, 0.05], rel=1e-5)
    with torch.no_grad():
        for reg in (m.head.pose, m.aux1.pose, m.aux2.pose):
            assert torch.equal(reg.xyz_mean, torch.tensor(prior["xyz_mean"]))
            reg.xyz.weight.zero_()
            reg.xyz.bias.copy_(torch.tensor([1.0, -1.0, 0.0]))  # one standard deviation off in x and y
            reg.wpqr.weight.zero_()
        out = m(_x(3), aux=True)
    expected = torch.tensor(prior["xyz_mean"]) + torch.tensor([1.0, -1.0, 0.0]) * torch.tensor(prior["xyz_scale"])
    torch.testing.assert_close(out["pose"][:, :3], expected.expand(B, 3))  # metres, un-standardised by the layer
    q = torch.nn.functional.normalize(out["pose"][:, 3:], dim=1)
    assert (q[:, 0] > 0.9).all() and (q[:, 1] > 0.1).all()  # the mean training orientation (all three rotations)
    # the prior travels with the weights; a state dict from before the prior loads as the identity
    sd = m.state_dict()
    assert "head.pose.xyz_mean" in sd and "head.pose.xyz_scale" in sd
    old = {k: v for k, v in sd.items() if not k.endswith(("xyz_mean", "xyz_scale"))}
    fresh = PoseNet(SMALL, in_channels=3)
    fresh.load_state_dict(old, strict=True)
    assert torch.equal(fresh.head.pose.xyz_mean, torch.zeros(3)) and torch.equal(fresh.head.pose.xyz_scale, torch.ones(3))


def test_orientation_prior_standardises_the_quaternion_outputs():
    """standardize_orientation: raw quaternion = bias + spread * (W x), the spread the per-component std of the
    training quaternions after each is sign-aligned with their mean (q and -q are one rotation)."""
    from reloc.models import PoseRegressor, set_pose_prior

    poses = torch.tensor([[0, 0, 0, 1.0, 0, 0, 0], [0, 0, 0, 0.8, 0.6, 0, 0], [0, 0, 0, -0.8, 0, -0.6, 0]])
    m = PoseNet(SMALL, in_channels=3)
    # aligned: w (1, .8, .8), x (0, .6, 0), y (0, 0, .6), z (0, 0, 0): population std, z at the 0.05 floor
    expected = [0.08**0.5 / 3, 0.08**0.5, 0.08**0.5, 0.05]
    assert set_pose_prior(m, poses, orientation=True)["quaternion_scale"] == pytest.approx(expected, rel=1e-6)
    for reg in (m.head.pose, m.aux1.pose, m.aux2.pose):
        torch.testing.assert_close(reg.wpqr_scale, torch.tensor(expected))
    assert set_pose_prior(m, poses)["quaternion_scale"] == [1.0] * 4  # off: the plain linear layer
    assert torch.equal(m.head.pose.wpqr_scale, torch.ones(4))

    r = PoseRegressor(2)
    with torch.no_grad():
        r.wpqr.weight.copy_(torch.tensor([[1.0, 0], [0, 1], [1, 1], [0, 0]]))
        r.wpqr.bias.copy_(torch.tensor([0.9, 0.1, -0.2, 0.0]))
        r.set_orientation_scale(torch.tensor([0.5, 0.25, 0.1, 2.0]))
        out = r(torch.tensor([[2.0, 3.0]]))
    # hand-computed: bias + scale * (W x) = (0.9 + 0.5*2, 0.1 + 0.25*3, -0.2 + 0.1*5, 0 + 2*0)
    torch.testing.assert_close(out[0, 3:], torch.tensor([1.9, 0.85, 0.3, 0.0]))
    loaded = PoseRegressor(2)  # a scaled state dict loads as the scaled layer
    loaded.load_state_dict(r.state_dict())
    assert torch.equal(loaded(torch.tensor([[2.0, 3.0]])), out)
    # a state dict from before the orientation scale loads as the plain layer (ones)
    old = {k: v for k, v in r.state_dict().items() if k != "wpqr_scale"}
    fresh = PoseRegressor(2)
    fresh.wpqr_scale.fill_(3.0)
    fresh.load_state_dict(old, strict=True)
    assert torch.equal(fresh.wpqr_scale, torch.ones(4)) and not fresh.orientation_scaled and loaded.orientation_scaled
    # off (ones), the head is the plain linear layer to the last bit, so earlier runs train to the same digits
    wide = PoseRegressor(2048)
    x = torch.randn(8, 2048, generator=torch.Generator().manual_seed(0))
    assert torch.equal(wide(x)[:, 3:], wide.wpqr(x))


def test_warmup_cosine_schedule():
    from reloc.experiment.stages.schedules import warmup_cosine

    opt = torch.optim.SGD([torch.zeros(1, requires_grad=True)], lr=1.0)
    sched = warmup_cosine(opt, total_steps=100, warmup_fraction=0.1, final_factor=0.01)
    lrs = []
    for _ in range(100):
        lrs.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    assert lrs[0] == pytest.approx(1 / 11) and lrs[9] == pytest.approx(10 / 11)  # linear warm-up
    assert lrs[10] == pytest.approx(1.0) and max(lrs) == pytest.approx(1.0)
    assert lrs[55] == pytest.approx(0.01 + 0.99 * 0.5, abs=0.01)  # half-way down the cosine
    assert opt.param_groups[0]["lr"] == pytest.approx(0.01)  # at total_steps
    assert all(a >= b for a, b in zip(lrs[10:], lrs[11:]))
    with pytest.raises(ValueError, match="total_steps"):
        warmup_cosine(opt, total_steps=0)


def test_stage_three_freeze_bn_keeps_the_statistics_and_trains_the_weights():
    """stages.finetune_all.freeze_bn: batch-norm layers stay in eval mode in training (running statistics
    bit-identical after a step), while every weight, batch-norm affine parameters included, still trains."""
    from omegaconf import OmegaConf

    from reloc.common.paths import CONF_DIR
    from reloc.experiment.stages.modules import STAGES

    def conf(group, name):
        return OmegaConf.to_container(OmegaConf.load(CONF_DIR / group / f"{name}.yaml"))

    torch.manual_seed(0)
    mcfg = {**conf("model", "dual_stream"), "backbone": "tiny", "pretrained": None, "fusion_dim": 512}
    kwargs = dict(model=mcfg, encoding=conf("encoding", "mnd"), loss=conf("loss", "euclidean"), crop=32)
    frozen = STAGES["finetune_all"](**kwargs, freeze_bn=True)  # as built: Lightning calls no train() itself
    plain = STAGES["finetune_all"](**kwargs)
    assert not any(m.training for m in frozen.model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm))
    frozen.train()
    plain.train()
    bns = [m for m in frozen.model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    assert bns and not any(m.training for m in bns) and frozen.model.training
    assert all(m.training for m in plain.model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm))
    K = torch.tensor([[40.0, 0, 20], [0, 40.0, 15], [0, 0, 1]]).repeat(4, 1, 1)
    batch = {"color": torch.randint(0, 255, (4, 3, 36, 44), dtype=torch.uint8), "depth": torch.rand(4, 1, 36, 44) + 1,
             "K": K, "pose": torch.cat([torch.randn(4, 3), torch.nn.functional.normalize(torch.randn(4, 4), dim=1)], 1)}
    before = {k: v.clone() for k, v in frozen.state_dict().items()}
    opt = torch.optim.Adam(frozen.parameters(), 1e-2)
    x = frozen.preprocess(batch, train=True)
    loss, _ = frozen.criterion(frozen.model(*frozen.net_inputs(x)), x["pose"])
    loss.backward()
    opt.step()
    after = frozen.state_dict()
    stats = [k for k in before if k.endswith(("running_mean", "running_var", "num_batches_tracked"))]
    assert stats and all(torch.equal(before[k], after[k]) for k in stats)
    affine = [k for k in before if k.endswith(".weight") and k.replace(".weight", ".running_mean") in before]
    assert affine and any(not torch.equal(before[k], after[k]) for k in affine)
