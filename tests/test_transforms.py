"""On-device batch preprocessing: crop consistency, intrinsics, randomness, n_crops, jitter, checks."""

import math

import pytest
import torch

from reloc.data.transforms import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    BatchPreprocessor,
    resized_shape,
    scale_intrinsics,
)
from reloc.data.encodings import encode_depth

H, W = 40, 56


def make_batch(B=2, h=H, w=W, device="cpu", frame_offset=0.5):
    """Colour and depth built from the same pixel coordinates, so every output pixel names its source pixel.

    color = (u, v, 7·b) as uint8; depth = 1 + b·frame_offset + (v·w + u) / 10000 metres (unique per pixel
    and frame, so n_crops rows can be traced back to their frame).
    """
    v, u = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
    b = torch.arange(B).view(B, 1, 1)
    color = torch.stack([u.expand(B, h, w), v.expand(B, h, w), (7 * b).expand(B, h, w)], dim=1).to(torch.uint8)
    depth = (1.0 + b * frame_offset + (v * w + u) / 10000.0).unsqueeze(1).float()
    K = torch.tensor([[300.0, 0.0, 27.5], [0.0, 310.0, 19.5], [0.0, 0.0, 1.0]])
    K = K.repeat(B, 1, 1)
    K[:, 0, 0] += torch.arange(B) * 10.0  # different K per frame
    return {
        "color": color.to(device),
        "depth": depth.to(device),
        "pose": torch.randn(B, 7, generator=torch.Generator().manual_seed(1)).to(device),
        "K": K.to(device),
        "path": [f"f{i}.png" for i in range(B)],
        "sequence": ["seq-01"] * B,
        "condition": ["normal"] * B,
    }


def denorm(color: torch.Tensor) -> torch.Tensor:
    """Normalised colour back to 0..255 values."""
    mean = torch.tensor(IMAGENET_MEAN, device=color.device).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD, device=color.device).view(1, 3, 1, 1)
    return (color * std + mean) * 255.0


def source_pixels(out):
    """(u, v, frame) of the source pixel of every output pixel, read from the colour."""
    c = denorm(out["color"]).round().long()
    return c[:, 0], c[:, 1], c[:, 2] // 7


def unproject(K, u, v, d):
    """Camera-frame points (N, 3) of pixels (u, v) at depth d, all (N,)."""
    x = (u - K[:, 0, 2]) / K[:, 0, 0] * d
    y = (v - K[:, 1, 2]) / K[:, 1, 1] * d
    return torch.stack([x, y, d], dim=-1)


def check_consistent(out, batch, frame_offset=0.5):
    """Colour, depth, crop box and K of every output pixel agree on one source pixel."""
    u, v, f = source_pixels(out)
    n, _, h, w = out["color"].shape
    # colour and depth come from the same source pixel of the same frame
    expected_depth = 1.0 + f * frame_offset + (v * W + u) / 10000.0
    torch.testing.assert_close(out["depth"][:, 0], expected_depth.float(), rtol=0, atol=1e-6)
    assert torch.equal(f[:, 0, 0], out["frame_index"])
    # the crop box says where they came from
    box = out["crop_box"]
    jj = torch.arange(w, device=u.device).view(1, 1, w)
    ii = torch.arange(h, device=u.device).view(1, h, 1)
    assert torch.equal(u, (box[:, 0].view(-1, 1, 1) + jj).expand(n, h, w))
    assert torch.equal(v, (box[:, 1].view(-1, 1, 1) + ii).expand(n, h, w))
    assert torch.equal(box[:, 2] - box[:, 0], torch.full_like(box[:, 0], w))
    assert torch.equal(box[:, 3] - box[:, 1], torch.full_like(box[:, 0], h))
    # K: unprojecting output pixel (j, i) with the new K = unprojecting source pixel (u, v) with the old K
    K_src = batch["K"][out["frame_index"]]
    for i, j in [(0, 0), (h - 1, w - 1), (h // 2, 3)]:
        d = out["depth"][:, 0, i, j]
        p_new = unproject(out["K"], torch.full_like(d, j), torch.full_like(d, i), d)
        p_old = unproject(K_src, u[:, i, j].float(), v[:, i, j].float(), d)
        torch.testing.assert_close(p_new, p_old, rtol=0, atol=1e-5)


# --------------------------------------------------------------------------------- crops


@pytest.mark.parametrize("train", [True, False])
def test_crop_consistency_and_K(train, device):
    batch = make_batch(B=4, device=device)
    pre = BatchPreprocessor(crop_size=(24, 32), encoding="single").to(device)
    out = pre(batch, train=train)
    assert out["color"].shape == (4, 3, 24, 32) and out["color"].dtype == torch.float32
    assert out["depth"].shape == (4, 1, 24, 32)
    assert out["depth_enc"].shape == (4, 1, 24, 32)
    assert out["K"].shape == (4, 3, 3)
    assert out["crop_box"].dtype == torch.int64 and out["crop_box"].shape == (4, 4)
    check_consistent(out, batch)
    torch.testing.assert_close(out["depth_enc"], out["depth"] / 10.0)
    assert torch.equal(out["pose"], batch["pose"])
    assert out["path"] == batch["path"] and out["sequence"] == batch["sequence"]


@pytest.mark.parametrize("method", ["normals", "mnd", "jet", "triple"])
def test_encoded_before_crop(method, device):
    """depth_enc is the full-frame encoding (with the full-frame K), cropped with the same window."""
    batch = make_batch(B=3, device=device)
    batch["depth"][:, :, 10:14, 20:26] = 0  # a hole
    pre = BatchPreprocessor(crop_size=(20, 28), encoding=method, max_depth=4.0).to(device)
    out = pre(batch, train=True)
    full = encode_depth(batch["depth"], batch["K"], method, 4.0)
    for k, (x0, y0, x1, y1) in enumerate(out["crop_box"].tolist()):
        assert torch.equal(out["depth_enc"][k], full[k, :, y0:y1, x0:x1])


def test_center_crop_deterministic(device):
    batch = make_batch(B=3, device=device)
    pre = BatchPreprocessor(crop_size=(24, 32), encoding="mnd").to(device)
    torch.manual_seed(0)
    a = pre(batch, train=False)
    torch.manual_seed(123)
    b = pre(batch, train=False)
    for key in ("color", "depth", "depth_enc", "K", "crop_box"):
        assert torch.equal(a[key], b[key]), key
    x0, y0 = (W - 32) // 2, (H - 24) // 2
    assert a["crop_box"].tolist() == [[x0, y0, x0 + 32, y0 + 24]] * 3
    check_consistent(a, batch)
    # the eval crop does not draw from the RNG
    torch.manual_seed(5)
    pre(batch, train=False)
    after = torch.rand(1)
    torch.manual_seed(5)
    assert torch.equal(after, torch.rand(1))


def test_random_crops_differ_across_samples_and_reproduce(device):
    batch = make_batch(B=8, device=device)
    batch["color"][:] = batch["color"][:1]  # eight identical frames
    batch["depth"][:] = batch["depth"][:1]
    pre = BatchPreprocessor(crop_size=(16, 20), encoding=None).to(device)
    torch.manual_seed(42)
    a = pre(batch, train=True)
    torch.manual_seed(42)
    b = pre(batch, train=True)
    torch.manual_seed(43)
    c = pre(batch, train=True)
    boxes = a["crop_box"]
    assert len({tuple(r) for r in boxes.tolist()}) > 1, "every sample got the same window"
    assert torch.equal(a["crop_box"], b["crop_box"]) and torch.equal(a["color"], b["color"])
    assert not torch.equal(a["crop_box"], c["crop_box"])
    assert (boxes[:, 0] >= 0).all() and (boxes[:, 2] <= W).all()
    assert (boxes[:, 1] >= 0).all() and (boxes[:, 3] <= H).all()


@pytest.mark.parametrize("train", [True, False])
def test_n_crops_frame_major(train, device):
    batch = make_batch(B=3, device=device)
    pre = BatchPreprocessor(crop_size=(16, 20), encoding="mnd").to(device)
    torch.manual_seed(0)
    out = pre(batch, train=train, n_crops=5)
    assert out["color"].shape == (15, 3, 16, 20)
    assert out["depth_enc"].shape == (15, 3, 16, 20)
    assert out["frame_index"].tolist() == [0] * 5 + [1] * 5 + [2] * 5
    assert torch.equal(out["pose"], batch["pose"].repeat_interleave(5, 0))
    assert out["path"] == [p for p in batch["path"] for _ in range(5)]
    assert out["condition"] == ["normal"] * 15
    check_consistent(out, batch)  # every row really comes from frame frame_index[row]
    # random crops, also in evaluation (test-time sampling)
    assert len({tuple(r) for r in out["crop_box"][:5].tolist()}) > 1


# -------------------------------------------------------------------------------- jitter, nearest


def test_color_jitter_never_touches_depth(device):
    batch = make_batch(B=4, device=device)
    batch["color"] = torch.randint(30, 220, batch["color"].shape, generator=torch.Generator().manual_seed(0),
                                   dtype=torch.uint8).to(device)
    plain = BatchPreprocessor(crop_size=(24, 32), encoding="mnd").to(device)
    jitter = BatchPreprocessor(crop_size=(24, 32), encoding="mnd", color_jitter=(0.5, 0.5, 0.5, 0.1)).to(device)
    torch.manual_seed(7)
    a = jitter(batch, train=True)
    full = encode_depth(batch["depth"], batch["K"], "mnd")
    changed = False
    for k, (x0, y0, x1, y1) in enumerate(a["crop_box"].tolist()):
        assert torch.equal(a["depth"][k], batch["depth"][k, :, y0:y1, x0:x1])
        assert torch.equal(a["depth_enc"][k], full[k, :, y0:y1, x0:x1])
        src = batch["color"][k : k + 1, :, y0:y1, x0:x1].float() / 255
        ref = (src - torch.tensor(IMAGENET_MEAN, device=device).view(1, 3, 1, 1)) / torch.tensor(
            IMAGENET_STD, device=device
        ).view(1, 3, 1, 1)
        changed |= not torch.allclose(a["color"][k : k + 1], ref, atol=1e-3)
    assert changed, "colour jitter had no effect"
    # evaluation never jitters; off by default
    torch.testing.assert_close(jitter(batch, train=False)["color"], plain(batch, train=False)["color"])
    assert plain.color_jitter is None


def test_nearest_no_new_depth_values(device):
    g = torch.Generator().manual_seed(3)
    batch = make_batch(B=2, h=48, w=64, device=device)
    levels = torch.tensor([0.0, 0.8, 1.7, 2.9, 4.4])
    batch["depth"] = levels[torch.randint(0, 5, (2, 1, 48, 64), generator=g)].to(device)
    for pre in (
        BatchPreprocessor(crop_size=(20, 20), encoding=None),
        BatchPreprocessor(crop_size=(20, 20), encoding="single", resize_short_side=30),
        BatchPreprocessor(crop_size=(16, 16), encoding="single", resize_short_side=17),
    ):
        out = pre.to(device)(batch, train=True)
        values = torch.unique(out["depth"]).cpu()
        assert all(bool((levels == x).any()) for x in values), values


# --------------------------------------------------------------------------------- resize, K


def test_resized_shape_and_scale_intrinsics():
    assert resized_shape(480, 640, 256) == (256, 341)
    assert resized_shape(640, 480, 256) == (341, 256)
    assert resized_shape(48, 64, 24) == (24, 32)
    K = torch.tensor([[585.0, 0.0, 320.0], [0.0, 585.0, 240.0], [0.0, 0.0, 1.0]])
    K2 = scale_intrinsics(K, 0.5, 0.5)
    torch.testing.assert_close(K2, torch.tensor([[292.5, 0.0, 159.75], [0.0, 292.5, 119.75], [0.0, 0.0, 1.0]]))
    assert torch.equal(K, torch.tensor([[585.0, 0.0, 320.0], [0.0, 585.0, 240.0], [0.0, 0.0, 1.0]]))  # not in place


def test_resize_scales_K(device):
    """A linear colour ramp survives bilinear resizing, so each output pixel names the (sub-pixel) source
    point it samples; the output K must unproject it to that point's ray under the source K."""
    h0, w0 = 48, 64
    batch = make_batch(B=2, h=h0, w=w0, device=device)
    v, u = torch.meshgrid(torch.arange(h0), torch.arange(w0), indexing="ij")
    batch["color"] = torch.stack([3 * u, 4 * v, torch.zeros_like(u)]).expand(2, 3, h0, w0).to(torch.uint8).to(device)
    pre = BatchPreprocessor(crop_size=(20, 28), encoding=None, resize_short_side=24).to(device)
    torch.manual_seed(0)
    out = pre(batch, train=True)
    c = denorm(out["color"])
    for k in range(2):
        for i, j in [(3, 4), (10, 14), (16, 22)]:
            x0, y0 = out["crop_box"][k, :2].tolist()
            if not (2 <= x0 + j <= 29 and 2 <= y0 + i <= 21):  # the ramp is exact away from the border
                continue
            us, vs = c[k, 0, i, j] / 3, c[k, 1, i, j] / 4  # source point, sub-pixel
            # it is where the half-pixel convention says: u_src = (u_resized + 0.5) * 2 - 0.5
            torch.testing.assert_close(us, torch.tensor(2.0 * (x0 + j) + 0.5, device=device), rtol=0, atol=0.02)
            torch.testing.assert_close(vs, torch.tensor(2.0 * (y0 + i) + 0.5, device=device), rtol=0, atol=0.02)
            one = torch.ones(1, device=device)
            p_new = unproject(out["K"][k : k + 1], one * j, one * i, one)
            p_old = unproject(batch["K"][k : k + 1], us.view(1), vs.view(1), one)
            torch.testing.assert_close(p_new, p_old, rtol=0, atol=1e-4)


# ------------------------------------------------------------------------------- outputs, checks


def test_colour_normalisation_and_rgb_only(device):
    batch = make_batch(B=2, device=device)
    batch["color"][:] = 128
    del batch["depth"]
    pre = BatchPreprocessor(crop_size=16, encoding=None).to(device)
    out = pre(batch, train=False)
    assert "depth" not in out and "depth_enc" not in out
    exp = (128 / 255 - torch.tensor(IMAGENET_MEAN)) / torch.tensor(IMAGENET_STD)
    torch.testing.assert_close(out["color"][0, :, 0, 0].cpu(), exp.float())
    custom = BatchPreprocessor(crop_size=16, encoding=None, mean=(0.5, 0.5, 0.5), std=(0.5, 0.5, 0.5)).to(device)
    expected = torch.full((2, 3, 16, 16), (128 / 255 - 0.5) / 0.5, device=device)
    torch.testing.assert_close(custom(batch, train=False)["color"], expected)


def test_train_flag_follows_module_mode():
    batch = make_batch(B=6)
    pre = BatchPreprocessor(crop_size=(16, 20), encoding=None)
    pre.eval()
    assert len({tuple(r) for r in pre(batch)["crop_box"].tolist()}) == 1
    pre.train()
    torch.manual_seed(0)
    assert len({tuple(r) for r in pre(batch)["crop_box"].tolist()}) > 1


def test_input_checks():
    pre = BatchPreprocessor(crop_size=16, encoding="mnd")
    good = make_batch()

    def bad(**changes):
        b = dict(good)
        b.update(changes)
        return b

    with pytest.raises(TypeError, match="uint8"):
        pre(bad(color=good["color"].float()), train=True)
    with pytest.raises(TypeError, match="metric depth"):
        pre(bad(depth=(good["depth"] * 1000).to(torch.int32)), train=True)
    with pytest.raises(ValueError, match="millimetres"):
        pre(bad(depth=good["depth"] * 1000), train=True)
    with pytest.raises(ValueError, match=">= 0"):
        pre(bad(depth=good["depth"] - 2), train=True)
    with pytest.raises(ValueError, match=r"expected depth \(2, 1, 40, 56\)"):
        pre(bad(depth=good["depth"][:, :, :30]), train=True)
    with pytest.raises(ValueError, match=r"expected color \(B, 3, H, W\)"):
        pre(bad(color=good["color"][:, :1]), train=True)
    with pytest.raises(ValueError, match=r"expected K \(2, 3, 3\)"):
        pre(bad(K=good["K"][0]), train=True)
    with pytest.raises(KeyError, match="needs batch\\['depth'\\]"):
        pre({k: v for k, v in good.items() if k != "depth"}, train=True)
    with pytest.raises(ValueError, match="does not fit"):
        BatchPreprocessor(crop_size=(41, 20), encoding=None)(good, train=True)
    with pytest.raises(ValueError, match="n_crops"):
        pre(good, train=False, n_crops=0)
    with pytest.raises(ValueError, match="unknown depth encoding"):
        BatchPreprocessor(encoding="hha")
    # NaN / inf depth is treated as invalid, not an error
    d = good["depth"].clone()
    d[:, :, 0, 0] = float("nan")
    d[:, :, 1, 1] = float("inf")
    out = pre(bad(depth=d), train=False)
    assert torch.isfinite(out["depth_enc"]).all()
    # the plausibility check can be switched off
    BatchPreprocessor(crop_size=16, encoding="single", max_plausible_depth=None)(bad(depth=good["depth"] * 1000))


COLOR_AUG = dict(p=1.0, gain=[0.2, 0.4], gamma=[1.2, 1.5], saturation=0.2, noise_std=0.03, noise_p=1.0, blur_p=1.0,
                 blur_kernel=5)


def test_colour_augmentation_darkens_colour_only_and_only_in_training(device):
    batch = make_batch(B=4, device=device)
    batch["color"] = torch.randint(60, 200, batch["color"].shape, generator=torch.Generator().manual_seed(1),
                                   dtype=torch.uint8).to(device)
    plain = BatchPreprocessor(crop_size=(24, 32), encoding="mnd").to(device)
    aug = BatchPreprocessor(crop_size=(24, 32), encoding="mnd", color_aug=COLOR_AUG).to(device)
    torch.manual_seed(3)
    a = aug(batch, train=True)
    torch.manual_seed(3)
    b = plain(batch, train=True)
    assert torch.equal(a["crop_box"], b["crop_box"])  # the same windows: augmentation comes after the crop
    assert torch.equal(a["depth"], b["depth"]) and torch.equal(a["depth_enc"], b["depth_enc"])  # depth untouched
    mean = torch.tensor(IMAGENET_MEAN, device=device).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD, device=device).view(1, 3, 1, 1)
    bright_a, bright_b = (a["color"] * std + mean).mean(), (b["color"] * std + mean).mean()
    assert bright_a < 0.6 * bright_b  # gain 0.2-0.4 with gamma > 1: a much darker image
    torch.testing.assert_close(aug(batch, train=False)["color"], plain(batch, train=False)["color"])
    with pytest.raises(ValueError, match=r"augment: unknown keys \['brightness'\]"):
        BatchPreprocessor(crop_size=8, color_aug={"brightness": 0.3})
    with pytest.raises(ValueError, match="blur_kernel"):
        BatchPreprocessor(crop_size=8, color_aug={"blur_p": 0.5, "blur_kernel": 4})


def test_depth_augmentation_corrupts_depth_only_and_only_in_training(device):
    batch = make_batch(B=6, device=device)
    plain = BatchPreprocessor(crop_size=(24, 32), encoding="mnd").to(device)
    aug = BatchPreprocessor(crop_size=(24, 32), encoding="mnd",
                            depth_aug=dict(hole_p=1.0, hole_scale=[0.1, 0.2], occluder_p=1.0,
                                           occluder_depth=[0.6, 0.7], dropout=0.05)).to(device)
    torch.manual_seed(5)
    d = aug.corrupt_depth(batch["depth"])
    holes = (d == 0).float().mean().item()
    near = ((d >= 0.6) & (d <= 0.7)).float().mean().item()  # the frame's own depths are all >= 1 m
    assert 0.05 < holes < 0.35 and 0.05 < near < 0.25, (holes, near)
    kept = (d > 0) & (d < 0.6) | (d > 0.7)
    assert torch.equal(d[kept], batch["depth"][kept])  # everything else is the measured depth
    a = aug(batch, train=True)
    mean = torch.tensor(IMAGENET_MEAN, device=device).view(3, 1, 1)
    std = torch.tensor(IMAGENET_STD, device=device).view(3, 1, 1)
    lost = 0
    for k, (x0, y0, x1, y1) in enumerate(a["crop_box"].tolist()):  # colour is the plain crop, depth is not
        ref = (batch["color"][k, :, y0:y1, x0:x1].float() / 255 - mean) / std
        torch.testing.assert_close(a["color"][k], ref)
        lost += int((a["depth"][k] != batch["depth"][k, :, y0:y1, x0:x1]).sum())
    assert lost > 0
    for k in ("depth", "depth_enc", "color"):  # evaluation sees the frame as measured
        assert torch.equal(aug(batch, train=False)[k], plain(batch, train=False)[k])
    with pytest.raises(ValueError, match=r"depth_augment\.hole_p"):
        BatchPreprocessor(crop_size=8, depth_aug={"hole_p": 2})


def test_occluders_cover_the_same_pixels_in_colour_and_depth_and_only_in_training(device):
    """occlude p=1: every frame gets one upright box, at one depth in the range, whose colour is the fill; the
    pixels outside it are the frame's, in both modalities; evaluation sees the frame as measured."""
    batch = make_batch(B=6, device=device)
    pre = BatchPreprocessor(crop_size=(24, 32), encoding="mnd",
                            occlude=dict(p=1.0, scale=[0.1, 0.2], aspect=[0.3, 0.5], depth=[0.6, 0.7])).to(device)
    torch.manual_seed(7)
    color = batch["color"].float() / 255
    c, d = pre.occlude_frames(color, batch["depth"])
    H_, W_ = color.shape[-2:]
    for k in range(6):
        box = (d[k, 0] >= 0.6) & (d[k, 0] <= 0.7)  # the frame's own depths are all >= 1 m
        assert 0.1 * H_ * W_ - H_ - W_ <= box.sum() <= 0.2 * H_ * W_ + H_ + W_  # the area, within a pixel row/column
        ys, xs = box.nonzero().unbind(1)
        h, w = int(ys.max() - ys.min() + 1), int(xs.max() - xs.min() + 1)
        assert box.sum() == h * w  # one axis-aligned box
        assert 0.3 - 2 / h <= w / h <= 0.5 + 2 / h, (w, h)  # upright: narrower than it is tall
        assert torch.unique(d[k, 0][box]).numel() == 1  # one surface at one depth
        changed = (c[k] != color[k]).any(0)
        assert not changed[~box].any() and torch.equal(d[k, 0][~box], batch["depth"][k, 0][~box])
        assert changed[box].float().mean() > 0.9  # its colour is the fill's, not the scene's
    torch.manual_seed(7)
    a = pre(batch, train=True)
    assert ((a["depth"] >= 0.6) & (a["depth"] <= 0.7)).any()  # the crops see it, and the encoding is of it
    plain = BatchPreprocessor(crop_size=(24, 32), encoding="mnd").to(device)
    for k in ("depth", "depth_enc", "color"):
        assert torch.equal(pre(batch, train=False)[k], plain(batch, train=False)[k])
    with pytest.raises(ValueError, match=r"occlude: unknown keys \['size'\]"):
        BatchPreprocessor(crop_size=8, occlude={"size": 0.3})
    with pytest.raises(ValueError, match=r"occlude\.scale"):
        BatchPreprocessor(crop_size=8, occlude={"scale": [0.2, 1.5]})


def test_crop_pose_turns_the_label_towards_the_crops_centre(device):
    """crop_pose: the turned camera sees the point at the crop's centre where the centre crop's camera sees the
    centre of its crop; the label turns in training only, and the centre crop's turn is the identity."""
    from reloc.common.geometry import rotate_camera

    torch.manual_seed(0)
    batch = make_batch(B=8, device=device)
    batch["pose"] = torch.tensor([[0.5, -1.0, 2.0, 0.9, 0.1, -0.3, 0.2]], device=device).expand(8, 7).clone()
    batch["pose"][:, 3:] /= batch["pose"][:, 3:].norm(dim=1, keepdim=True)
    pre = BatchPreprocessor(crop_size=(24, 32), encoding=None, crop_pose=True).to(device)
    out = pre(batch, train=True)
    K = batch["K"].double()
    ch, cw = 24, 32
    centre = pre(batch, train=False)
    x0c, y0c = centre["crop_box"][0, :2].tolist()
    assert torch.equal(centre["pose"], batch["pose"])  # evaluation: the frame's pose
    torch.testing.assert_close(centre["crop_rotation"].double(), torch.eye(3, dtype=torch.float64).expand(8, 3, 3).to(device))
    assert len({tuple(b) for b in out["crop_box"].tolist()}) > 1  # the crops differ
    for i in range(8):
        x0, y0 = out["crop_box"][i, :2].tolist()
        ray = torch.linalg.solve(K[i], torch.tensor([x0 + (cw - 1) / 2, y0 + (ch - 1) / 2, 1.0], dtype=torch.float64,
                                                    device=device))
        ref = torch.linalg.solve(K[i], torch.tensor([x0c + (cw - 1) / 2, y0c + (ch - 1) / 2, 1.0], dtype=torch.float64,
                                                    device=device))
        R = out["crop_rotation"][i].double()
        seen = R.T @ ray  # the crop-centre point in the turned camera's axes: on the centre crop's central ray
        torch.testing.assert_close(seen / seen.norm(), ref / ref.norm(), atol=1e-6, rtol=0)
    # hand-computed yaw: crops on the centre crop's row, shifted by dx pixels, turn about the camera's y axis by
    # atan((u - cx) / fx) - atan((u_ref - cx) / fx), and not about the others
    xs = torch.arange(0, batch["color"].shape[-1] - cw + 1, device=device)
    Kf = batch["K"][:1].expand(len(xs), 3, 3).float()
    R = pre.crop_rotation(Kf, xs, torch.full_like(xs, y0c), tuple(batch["color"].shape[-2:])).double()
    fx, cx = K[0, 0, 0].item(), K[0, 0, 2].item()
    for x, Ri in zip(xs.tolist(), R):
        yaw = math.atan((x + (cw - 1) / 2 - cx) / fx) - math.atan((x0c + (cw - 1) / 2 - cx) / fx)
        c, s = math.cos(yaw), math.sin(yaw)
        torch.testing.assert_close(Ri, torch.tensor([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=torch.float64,
                                                    device=device), atol=1e-6, rtol=0)
    assert abs(math.degrees(math.asin(R[0, 0, 2].item()))) > 1  # the end crops turn by degrees
    torch.testing.assert_close(out["pose"], rotate_camera(batch["pose"], out["crop_rotation"]).to(out["pose"].dtype))
    assert torch.equal(out["pose"][:, :3], batch["pose"][:, :3])  # the position stays
    off = BatchPreprocessor(crop_size=(24, 32), encoding=None).to(device)(batch, train=True)
    assert "crop_rotation" not in off and torch.equal(off["pose"], batch["pose"])
