"""reloc.data.io: image/depth decoding, header checks, pose and intrinsics text files."""

from __future__ import annotations

import math

import numpy as np
import pytest
from PIL import Image

from fakedata import (
    fake_color,
    fake_depth,
    random_pose,
    truncate_file,
    write_color,
    write_depth_png,
    write_intrinsics_txt,
    write_pose_txt,
)
from reloc.data.io import (
    DataError,
    check_depth_header,
    image_info,
    image_size,
    load_color,
    load_depth,
    load_intrinsics_txt,
    load_pose_txt,
    parse_number,
)


def test_data_error_is_value_error():
    assert issubclass(DataError, ValueError)


# ----------------------------------------------------------------------------------- colour


@pytest.mark.parametrize("suffix", ["png", "jpg"])
def test_load_color_rgb(tmp_path, suffix):
    rgb = fake_color((40, 30), seed=1)
    p = write_color(tmp_path / f"c.{suffix}", rgb)
    out = load_color(p)
    assert out.dtype == np.uint8 and out.shape == (3, 30, 40)
    if suffix == "png":
        np.testing.assert_array_equal(out, rgb.transpose(2, 0, 1))
    else:  # lossy, but close
        assert np.abs(out.astype(int) - rgb.transpose(2, 0, 1)).mean() < 12


@pytest.mark.parametrize("mode", ["L", "RGBA", "P", "LA"])
def test_load_color_converts_to_rgb(tmp_path, mode):
    rgb = fake_color((20, 10), seed=2)
    im = Image.fromarray(rgb)
    im = im.convert(mode)
    p = tmp_path / "c.png"
    im.save(p)
    out = load_color(p)
    assert out.shape == (3, 10, 20) and out.dtype == np.uint8
    if mode == "L":
        np.testing.assert_array_equal(out[0], out[1])
        np.testing.assert_array_equal(out[0], np.asarray(im))
    if mode == "RGBA":
        np.testing.assert_array_equal(out, rgb.transpose(2, 0, 1))


def test_load_color_truncated(tmp_path):
    p = write_color(tmp_path / "frame.color.png", fake_color((64, 48), seed=3))
    truncate_file(p, 0.5)
    assert image_size(p) == (64, 48)  # the header is still fine
    with pytest.raises(DataError, match=r"frame\.color\.png.*(truncated|unreadable)"):
        load_color(p)


def test_load_color_garbage_and_missing(tmp_path):
    p = tmp_path / "junk.png"
    p.write_bytes(b"this is not an image at all")
    with pytest.raises(DataError, match=r"junk\.png.*unreadable"):
        load_color(p)
    with pytest.raises(DataError, match=r"nothere\.png.*does not exist"):
        load_color(tmp_path / "nothere.png")


def test_image_size_and_info(tmp_path):
    p = write_color(tmp_path / "c.png", fake_color((33, 17)))
    assert image_size(p) == (33, 17)
    assert image_info(p) == ((33, 17), "RGB")
    d = write_depth_png(tmp_path / "d.png", fake_depth((33, 17)))
    assert image_info(d)[1] in ("I;16", "I")
    assert check_depth_header(d) == (33, 17)


# ------------------------------------------------------------------------------------ depth


def test_load_depth_values(tmp_path):
    raw = fake_depth((40, 30), seed=4)
    assert (raw == 0).any() and (raw == 65535).any()
    p = write_depth_png(tmp_path / "d.png", raw)
    d = load_depth(p, scale=1000)
    assert d.dtype == np.float32 and d.shape == (1, 30, 40)
    valid = (raw != 0) & (raw != 65535)
    np.testing.assert_allclose(d[0][valid], raw[valid] / 1000.0, rtol=1e-6)
    assert (d[0][~valid] == 0).all()
    d5 = load_depth(p, scale=5000)
    np.testing.assert_allclose(d5[0][valid], raw[valid] / 5000.0, rtol=1e-6)


@pytest.mark.parametrize("mode", ["L", "RGB"])
def test_load_depth_rejects_8bit_and_colour(tmp_path, mode):
    p = tmp_path / "bad.depth.png"
    Image.fromarray((fake_depth((16, 12)) // 256).astype(np.uint8)).convert(mode).save(p)
    for fn in (lambda: load_depth(p, 1000), lambda: check_depth_header(p)):
        with pytest.raises(DataError) as e:
            fn()
        msg = str(e.value)
        assert "bad.depth.png" in msg and repr(mode) in msg and "16-bit" in msg


def test_load_depth_truncated(tmp_path):
    p = write_depth_png(tmp_path / "d.png", fake_depth((64, 48)))
    truncate_file(p, 0.4)
    assert check_depth_header(p) == (64, 48)
    with pytest.raises(DataError, match=r"d\.png.*(truncated|unreadable)"):
        load_depth(p, 1000)


# ------------------------------------------------------------------------------------ poses


def test_load_pose_txt_roundtrip(tmp_path):
    T = random_pose(7)
    p = write_pose_txt(tmp_path / "frame-000000.pose.txt", T)
    out = load_pose_txt(p)
    assert out.dtype == np.float64 and out.shape == (4, 4)
    np.testing.assert_allclose(out, T, atol=1e-9)


def test_load_pose_txt_trailing_blank_lines(tmp_path):
    T = random_pose(8)
    p = tmp_path / "p.txt"
    p.write_text("\n".join(" ".join(f"{v:.12f}" for v in row) for row in T) + "\n\n\n  \n")
    np.testing.assert_allclose(load_pose_txt(p), T, atol=1e-9)


def test_load_pose_txt_wrong_count(tmp_path):
    p = tmp_path / "frame-000003.pose.txt"
    rows = random_pose(1)
    p.write_text("\n".join(" ".join(str(v) for v in row) for row in rows[:3]) + "\n0 0 0\n")
    with pytest.raises(DataError, match=r"frame-000003\.pose\.txt.*4 lines of 4 numbers"):
        load_pose_txt(p)


def test_load_pose_txt_not_a_number(tmp_path):
    p = tmp_path / "p.txt"
    p.write_text("1 0 0 0\n0 1 0 0\n0 0 1 x\n0 0 0 1\n")
    with pytest.raises(DataError, match=r"p\.txt.*not a number"):
        load_pose_txt(p)


def test_load_pose_txt_not_rigid(tmp_path):
    T = random_pose(2)
    T[:3, :3] *= 2.0
    p = write_pose_txt(tmp_path / "scaled.pose.txt", T)
    with pytest.raises(DataError, match=r"scaled\.pose\.txt.*not a rigid.*orthonormal"):
        load_pose_txt(p)
    T = random_pose(2)
    T[3] = [0, 0, 1, 1]
    p = write_pose_txt(tmp_path / "row.pose.txt", T)
    with pytest.raises(DataError, match=r"row\.pose\.txt.*last row"):
        load_pose_txt(p)


def test_load_pose_txt_inf_is_returned(tmp_path):
    p = tmp_path / "p.txt"
    p.write_text("-inf -inf -inf -inf\nnan nan nan nan\n-1.#INF 1.#INF -1.#IND 1.#QNAN\n0 0 0 1\n")
    T = load_pose_txt(p)
    assert not np.isfinite(T[:3]).any()
    assert T[2, 0] == -math.inf and T[2, 1] == math.inf and math.isnan(T[2, 2])
    np.testing.assert_array_equal(T[3], [0, 0, 0, 1])


def test_parse_number():
    assert parse_number("1.5e-3") == 1.5e-3
    assert parse_number("-1.#INF") == -math.inf
    assert math.isnan(parse_number("-1.#IND"))
    with pytest.raises(ValueError):
        parse_number("abc")


# ------------------------------------------------------------------------------- intrinsics


def test_load_intrinsics_txt(tmp_path):
    K = np.array([[585.0, 0, 320], [0, 585, 240], [0, 0, 1]])
    p = write_intrinsics_txt(tmp_path / "camera-intrinsics.txt", K)
    np.testing.assert_allclose(load_intrinsics_txt(p), K)


def test_load_intrinsics_txt_bad(tmp_path):
    p = tmp_path / "camera-intrinsics.txt"
    p.write_text("585 0 320\n0 585 240\n")
    with pytest.raises(DataError, match=r"camera-intrinsics\.txt.*3 lines of 3 numbers"):
        load_intrinsics_txt(p)
    p.write_text("585 0 320\n0 585 240\n0 1 1\n")
    with pytest.raises(DataError, match=r"camera-intrinsics\.txt"):
        load_intrinsics_txt(p)
    p.write_text("-5 0 320\n0 585 240\n0 0 1\n")
    with pytest.raises(DataError, match=r"camera-intrinsics\.txt.*positive"):
        load_intrinsics_txt(p)
