"""Depth encodings against analytic depth maps (planes, holes) and the jet colormap."""

import numpy as np
import pytest
import torch

from reloc.data.encodings import CHANNELS, METHODS, DepthEncoder, channels, encode_depth

H, W = 48, 64


def make_K(fx=500.0, fy=480.0, cx=31.5, cy=23.5, B=1, dtype=torch.float32, device="cpu"):
    K = torch.tensor([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=dtype, device=device)
    return K.expand(B, 3, 3).clone()


def rays(K: torch.Tensor, h=H, w=W) -> torch.Tensor:
    """(B, 3, h, w) rays K^-1 [u, v, 1] (z = 1) through the pixel centres."""
    u = torch.arange(w, dtype=K.dtype, device=K.device).view(1, 1, w)
    v = torch.arange(h, dtype=K.dtype, device=K.device).view(1, h, 1)
    fx, fy = K[:, 0, 0].view(-1, 1, 1), K[:, 1, 1].view(-1, 1, 1)
    cx, cy = K[:, 0, 2].view(-1, 1, 1), K[:, 1, 2].view(-1, 1, 1)
    x = ((u - cx) / fx).expand(-1, h, w)
    y = ((v - cy) / fy).expand(-1, h, w)
    return torch.stack([x, y, torch.ones_like(x)], dim=1)


def plane_depth(K: torch.Tensor, n, c: float, h=H, w=W) -> torch.Tensor:
    """Exact depth (B, 1, h, w) of the camera-frame plane n · X = c: z = c / (n · ray)."""
    n = torch.as_tensor(n, dtype=K.dtype, device=K.device).view(1, 3, 1, 1)
    return (c / (rays(K, h, w) * n).sum(1, keepdim=True)).contiguous()


def decode_normals(enc: torch.Tensor) -> torch.Tensor:
    return enc * 2 - 1


# ------------------------------------------------------------------------------------- API


def test_channels_and_methods():
    assert CHANNELS == {"single": 1, "triple": 3, "normals": 3, "jet": 3, "mnd": 3}
    assert METHODS == tuple(CHANNELS)
    for m in METHODS:
        assert channels(m) == CHANNELS[m]


def test_unknown_method_lists_valid_ones():
    d, K = torch.ones(1, 1, 8, 8), make_K()
    with pytest.raises(ValueError, match="single, triple, normals, jet, mnd"):
        encode_depth(d, K, "hha")
    with pytest.raises(ValueError, match="unknown depth encoding 'rgb'"):
        channels("rgb")
    with pytest.raises(ValueError):
        DepthEncoder("hha")


@pytest.mark.parametrize(
    "depth, K, err, msg",
    [
        (torch.ones(1, 8, 8), make_K(), ValueError, r"expected depth \(B, 1, H, W\), got \(1, 8, 8\)"),
        (torch.ones(1, 3, 8, 8), make_K(), ValueError, r"expected depth \(B, 1, H, W\), got \(1, 3, 8, 8\)"),
        (torch.ones(1, 1, 8, 8), torch.eye(3), ValueError, r"expected K \(B, 3, 3\)"),
        (torch.ones(2, 1, 8, 8), make_K(B=3), ValueError, r"expected K \(B, 3, 3\) with B = 2"),
        (torch.ones(1, 1, 8, 8, dtype=torch.int32), make_K(), TypeError, "floating tensor in metres"),
        (torch.ones(1, 1, 2, 8), make_K(), ValueError, "H, W >= 3"),
    ],
)
def test_shape_and_dtype_errors(depth, K, err, msg):
    with pytest.raises(err, match=msg):
        encode_depth(depth, K, "mnd")


def test_bad_max_depth():
    with pytest.raises(ValueError, match="max_depth"):
        encode_depth(torch.ones(1, 1, 8, 8), make_K(), "single", max_depth=0)


@pytest.mark.parametrize("method", METHODS)
def test_shapes_dtype_range(method, device):
    g = torch.Generator().manual_seed(0)
    d = (torch.rand(3, 1, H, W, generator=g) * 12).to(device)  # some beyond max_depth
    d[:, :, 5:9, 7:12] = 0
    K = make_K(B=3, device=device)
    for dtype in (torch.float32, torch.float64):
        out = encode_depth(d.to(dtype), K, method)
        assert out.shape == (3, CHANNELS[method], H, W)
        assert out.dtype == dtype and out.device.type == device
        assert torch.isfinite(out).all()
        assert out.min() >= 0 and out.max() <= 1


def test_module_form(device):
    enc = DepthEncoder("mnd", max_depth=5.0)
    assert enc.out_channels == 3 and "mnd" in repr(enc)
    d, K = torch.full((2, 1, 16, 16), 2.0, device=device), make_K(B=2, device=device)
    torch.testing.assert_close(enc(d, K), encode_depth(d, K, "mnd", 5.0))


# ---------------------------------------------------------------------------- depth channels


def test_single_triple_exact_and_clamped(device):
    vals = torch.tensor([0.5, 2.0, 2.5, 7.25, 10.0, 13.0, 100.0], device=device)
    d = vals.view(1, 1, 1, -1).expand(1, 1, 4, -1).contiguous()
    K = make_K(device=device)
    single = encode_depth(d, K, "single")
    expected = torch.tensor([0.05, 0.2, 0.25, 0.725, 1.0, 1.0, 1.0], device=device)
    assert single.shape == (1, 1, 4, 7)
    torch.testing.assert_close(single[0, 0, 0], expected, rtol=0, atol=1e-7)
    assert torch.equal(single[0, 0], (d[0, 0] / 10.0).clamp(max=1.0))
    triple = encode_depth(d, K, "triple")
    assert triple.shape == (1, 3, 4, 7)
    for c in range(3):
        assert torch.equal(triple[:, c], single[:, 0])
    # another max_depth
    torch.testing.assert_close(encode_depth(d, K, "single", max_depth=4.0)[0, 0, 0, :3], vals[:3] / 4.0)


def test_fronto_parallel_plane(device):
    K = make_K(device=device)
    d = torch.full((1, 1, H, W), 2.0, device=device)
    normals = encode_depth(d, K, "normals")
    mnd = encode_depth(d, K, "mnd")
    exp_n = torch.tensor([0.5, 0.5, 0.0], device=device).view(1, 3, 1, 1).expand_as(normals)
    exp_m = torch.tensor([0.5, 0.5, 0.2], device=device).view(1, 3, 1, 1).expand_as(mnd)
    # a plane: exact everywhere, image border included (the border is not a hole)
    torch.testing.assert_close(normals, exp_n, rtol=0, atol=1e-5)
    torch.testing.assert_close(mnd, exp_m, rtol=0, atol=1e-5)


@pytest.mark.parametrize("slopes", [(0.5, 0.0), (0.0, -0.7), (0.4, 0.3), (-1.2, 0.6)])
def test_tilted_plane_normal(slopes, device):
    """z = a + b·X + c·Y, i.e. n · X = a with n ∝ (-b, -c, 1); facing the camera: (b, c, -1)/|·|."""
    b, c = slopes
    K = make_K(device=device, dtype=torch.float64)
    a = 2.0
    d = plane_depth(K, (-b, -c, 1.0), a)
    assert (d > 0).all()
    n_exp = torch.tensor([b, c, -1.0], dtype=torch.float64, device=device)
    n_exp = n_exp / n_exp.norm()
    for dtype in (torch.float32, torch.float64):
        n = decode_normals(encode_depth(d.to(dtype), K.to(dtype), "normals"))[0, :, 2:-2, 2:-2]
        err = (n - n_exp.to(dtype).view(3, 1, 1)).abs().max().item()
        assert err < 1e-3, (dtype, err)
        m = encode_depth(d.to(dtype), K.to(dtype), "mnd")[0]
        nxy = decode_normals(m[:2, 2:-2, 2:-2])
        torch.testing.assert_close(nxy, n_exp[:2].to(dtype).view(2, 1, 1).expand_as(nxy), rtol=0, atol=1e-3)
        torch.testing.assert_close(m[2], (d[0, 0].to(dtype) / 10).clamp(max=1), rtol=0, atol=1e-6)


def test_normals_face_camera_and_are_unit(device):
    """A curved surface (a bump): every valid normal has n · ray < 0 and unit length."""
    K = make_K(device=device)
    v, u = torch.meshgrid(torch.arange(H, device=device), torch.arange(W, device=device), indexing="ij")
    bump = 2.0 - 0.4 * torch.exp(-(((u - 30.0) / 9) ** 2 + ((v - 20.0) / 7) ** 2))
    d = (bump + 0.004 * u).view(1, 1, H, W).float()
    n = decode_normals(encode_depth(d, K, "normals"))
    assert ((n * rays(K)).sum(1) < 0).all()
    torch.testing.assert_close(n.norm(dim=1), torch.ones(1, H, W, device=device), rtol=0, atol=1e-5)


def test_batch_with_different_K(device):
    """Each sample uses its own intrinsics: a tilted plane rendered with K_b gives the same normal for each b."""
    Ks = torch.cat(
        [make_K(500, 480, 31.5, 23.5, device=device), make_K(300, 320, 20.0, 30.0, device=device),
         make_K(800, 800, 40.0, 10.0, device=device)]
    )
    n_true = torch.tensor([0.3, -0.2, 1.0], device=device)
    d = torch.cat([plane_depth(Ks[i : i + 1], n_true, 2.5) for i in range(3)])
    n = decode_normals(encode_depth(d, Ks, "normals"))[:, :, 2:-2, 2:-2]
    exp = -n_true / n_true.norm()  # facing the camera
    torch.testing.assert_close(n, exp.view(1, 3, 1, 1).expand_as(n), rtol=0, atol=1e-3)
    # using the wrong K for a sample gives a different normal: K really is per sample
    wrong = decode_normals(encode_depth(d, Ks.flip(0), "normals"))[:, :, 2:-2, 2:-2]
    assert (wrong[0] - exp.view(3, 1, 1)).abs().max() > 1e-2


# ------------------------------------------------------------------------------ invalid depth


@pytest.mark.parametrize("method", METHODS)
def test_holes_are_zero_in_every_channel(method, device):
    K = make_K(device=device)
    d = plane_depth(K, (0.2, 0.1, 1.0), 2.0).float()
    d[:, :, 10:16, 20:30] = 0.0  # a hole
    d[:, :, 30, 40] = float("nan")  # non-finite depth is invalid too
    d[:, :, 35, 50] = -1.0  # so is negative depth
    out = encode_depth(d, K, method)
    hole = torch.zeros(1, 1, H, W, dtype=torch.bool, device=device)
    hole[:, :, 10:16, 20:30] = True
    hole[:, :, 30, 40] = hole[:, :, 35, 50] = True
    rim = torch.nn.functional.max_pool2d(hole.float(), 3, 1, 1).bool()  # hole + its 1-pixel rim
    zero = (out == 0).all(dim=1, keepdim=True)
    if method in ("normals", "mnd"):
        assert torch.equal(zero, rim), "hole and its 1-pixel rim must be 0 in every channel, nothing else"
        # just outside the rim the normal is the plane's again
        n_exp = -torch.tensor([0.2, 0.1, 1.0], device=device)
        n_exp = n_exp / n_exp.norm()
        n = decode_normals(out[:, :2]) if method == "mnd" else decode_normals(out)
        ring = (torch.nn.functional.max_pool2d(rim.float(), 3, 1, 1).bool() & ~rim)[0, 0]
        got = n[0][:, ring]
        torch.testing.assert_close(got, n_exp[: got.shape[0], None].expand_as(got), rtol=0, atol=1e-3)
    else:
        assert torch.equal(zero, hole), "exactly the invalid pixels are 0 in every channel"


def test_image_border_is_not_a_hole(device):
    K = make_K(device=device)
    d = torch.full((1, 1, H, W), 3.0, device=device)
    out = encode_depth(d, K, "mnd")
    assert (out.amax(dim=1) > 0).all()


def test_all_invalid_gives_zeros():
    d = torch.zeros(2, 1, 8, 8)
    for m in METHODS:
        assert torch.equal(encode_depth(d, make_K(B=2), m), torch.zeros(2, CHANNELS[m], 8, 8))


def test_beyond_max_depth_is_clamped(device):
    K = make_K(device=device)
    d = torch.full((1, 1, 16, 16), 15.0, device=device)
    assert torch.equal(encode_depth(d, K, "single"), torch.ones(1, 1, 16, 16, device=device))
    m = encode_depth(d, K, "mnd")
    assert torch.equal(m[:, 2], torch.ones(1, 16, 16, device=device))
    torch.testing.assert_close(m[:, :2], torch.full((1, 2, 16, 16), 0.5, device=device), rtol=0, atol=1e-5)
    jet = encode_depth(d, K, "jet")
    torch.testing.assert_close(jet[0, :, 0, 0], torch.tensor([0.5, 0.0, 0.0], device=device), rtol=0, atol=1e-4)


# ---------------------------------------------------------------------------------------- jet


def test_jet_colours(device):
    K = make_K(device=device)
    vals = torch.tensor([1e-4, 10.0, 5.0, 0.0, 12.0], device=device)  # 0 is invalid
    d = vals.view(1, 1, 1, -1).expand(1, 1, 3, -1).contiguous()
    jet = encode_depth(d, K, "jet")[0, :, 0]  # (3, 5)
    exp = torch.tensor(
        [[0.0, 0.0, 0.5], [0.5, 0.0, 0.0], [0.49, 1.0, 0.48], [0.0, 0.0, 0.0], [0.5, 0.0, 0.0]], device=device
    ).T
    torch.testing.assert_close(jet, exp, rtol=0, atol=0.02)
    # invalid → black, a valid near-zero depth → dark blue (not black)
    assert torch.equal(jet[:, 3], torch.zeros(3, device=device))
    assert jet[2, 0] > 0.4


def test_jet_matches_matplotlib():
    cm = pytest.importorskip("matplotlib").colormaps["jet"]
    x = np.array([0.001, 0.06, 0.125, 0.2, 0.37, 0.5, 0.63, 0.8, 0.875, 0.94, 0.999])
    d = torch.tensor(x * 10, dtype=torch.float32).view(1, 1, 1, -1).expand(1, 1, 3, -1).contiguous()
    jet = encode_depth(d, make_K(), "jet")[0, :, 0].T.numpy()
    np.testing.assert_allclose(jet, cm(x)[:, :3], atol=0.02)


def test_jet_small_depth_map_not_misread():
    """apply_colormap reads a float channel with max <= 1 as [0, 1], one with max > 1 as [0, 255]: an all-near map
    (max 0.5 m) and an all-far one (max 9 m) must both use depth / max_depth."""
    K = make_K()
    near = torch.full((1, 1, 4, 4), 0.5)
    near[..., 0, 0] = 0.2
    far = torch.full((1, 1, 4, 4), 9.0)
    far[..., 0, 0] = 0.2
    pal = pytest.importorskip("matplotlib").colormaps["jet"]
    for d in (near, far):
        jet = encode_depth(d, K, "jet")[0]
        for (i, j) in [(0, 0), (2, 2)]:
            exp = pal(float(d[0, 0, i, j]) / 10)[:3]
            np.testing.assert_allclose(jet[:, i, j].numpy(), exp, atol=0.02)
    # the same depth gives the same colour in both maps
    torch.testing.assert_close(encode_depth(near, K, "jet")[..., 0, 0], encode_depth(far, K, "jet")[..., 0, 0])


# ------------------------------------------------------------------------------- smoothing, dtypes


def test_normal_smoothing(device):
    """normal_sigma smooths only the depth used for normals, keeps planes planar and holes black."""
    K = make_K(device=device, dtype=torch.float64)
    n_true = torch.tensor([0.3, -0.2, 1.0], dtype=torch.float64, device=device)
    d = plane_depth(K, n_true, 2.5)
    noisy = d + 0.003 * torch.randn(d.shape, generator=torch.Generator().manual_seed(0), dtype=d.dtype).to(device)
    noisy[:, :, 20:26, 30:36] = 0
    exp = (-n_true / n_true.norm()).view(3, 1, 1)
    raw = decode_normals(encode_depth(noisy, K, "normals"))[0]
    smooth = decode_normals(encode_depth(noisy, K, "normals", normal_sigma=2.0))[0]
    ok = torch.ones(H, W, dtype=torch.bool, device=device)
    ok[17:29, 27:39] = False
    ok[:4] = ok[-4:] = False
    ok[:, :4] = ok[:, -4:] = False
    err_raw = (raw - exp).norm(dim=0)[ok].mean()
    err_smooth = (smooth - exp).norm(dim=0)[ok].mean()
    assert err_smooth < 0.5 * err_raw
    assert err_smooth < 0.05
    # holes and rims stay zero, depth channel unchanged
    m = encode_depth(noisy, K, "mnd", normal_sigma=2.0)
    assert (m[0, :, 19:27, 29:37] == 0).all()
    torch.testing.assert_close(m[0, 2, ok], (noisy[0, 0, ok] / 10).clamp(max=1))
    with pytest.raises(ValueError, match="normal_sigma"):
        encode_depth(d, K, "mnd", normal_sigma=-1)


def test_half_precision(device):
    K = make_K(device=device)
    d = torch.full((1, 1, 16, 16), 2.0, device=device)
    for m in METHODS:
        out = encode_depth(d.half(), K, m)
        assert out.dtype == torch.float16
        torch.testing.assert_close(out.float(), encode_depth(d, K, m), rtol=0, atol=2e-3)


# ----------------------------------------------------------------------------------- figure


def test_encoding_figure_cli(tmp_path):
    pytest.importorskip("matplotlib")
    from PIL import Image

    from reloc.report.encoding_figure import default_intrinsics, main

    h, w = 48, 64
    v, u = np.mgrid[0:h, 0:w]
    color = np.stack([u * 3, v * 4, np.full_like(u, 90)], -1).astype(np.uint8)
    depth_mm = (1500 + 10 * u).astype(np.uint16)
    depth_mm[10:20, 10:20] = 0
    depth_mm[30:35, 40:50] = 65535
    Image.fromarray(color).save(tmp_path / "c.png")
    Image.fromarray(depth_mm).save(tmp_path / "d.png")
    out = tmp_path / "fig" / "fig3.png"
    assert main(["--color", str(tmp_path / "c.png"), "--depth", str(tmp_path / "d.png"), "--out", str(out)]) == 0
    assert out.is_file() and Image.open(out).format == "PNG"
    assert [p.name for p in out.parent.iterdir()] == ["fig3.png"]  # no temporary file left behind
    (tmp_path / "K.txt").write_text("585 0 320\n0 585 240\n0 0 1\n")
    assert main(["--color", str(tmp_path / "c.png"), "--depth", str(tmp_path / "d.png"),
                 "--K-file", str(tmp_path / "K.txt"), "--max-depth", "4", "--out", str(out)]) == 0
    Kd = default_intrinsics(240, 320)
    np.testing.assert_allclose(Kd, [[292.5, 0, 159.75], [0, 292.5, 119.75], [0, 0, 1]])
    np.testing.assert_allclose(default_intrinsics(480, 640), [[585, 0, 320], [0, 585, 240], [0, 0, 1]])
