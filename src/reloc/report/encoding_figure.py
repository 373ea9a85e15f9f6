"""Fig. 3 of the paper: one frame's colour image and every depth encoding, as a 2x3 PNG grid.

::

    python -m reloc.report.encoding_figure \\
        --color frame-000150.color.png --depth frame-000150.depth.png \\
        [--intrinsics FX FY CX CY | --K-file camera-intrinsics.txt] \\
        [--depth-scale 1000] [--max-depth 10] [--normal-sigma 0] --out fig3.png

Panels: (a) colour, (b) single-layer scaled depth, (c) triple-layer scaled depth, (d) surface normals,
(e) jet-colourised depth, (f) minimised normal + depth (MND), each computed by
:func:`reloc.data.encodings.encode_depth`; invalid depth is black in every panel. Without intrinsics the
7-Scenes depth camera is assumed (fx = fy = 585, cx = 320, cy = 240 at 640x480), scaled to the depth
image's size. The PNG is written atomically (a temporary file, then ``os.replace``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

from reloc.data.encodings import encode_depth
from reloc.report.figures import pyplot, save_figure

__all__ = ["DEFAULT_INTRINSICS", "PANELS", "default_intrinsics", "encode_all", "make_figure", "main"]

#: (fx, fy, cx, cy) of the 7-Scenes depth camera at 640x480
DEFAULT_INTRINSICS = (585.0, 585.0, 320.0, 240.0)
_DEFAULT_SIZE = (480, 640)  # (H, W) the defaults are given for

#: (key, title) of the six panels, in grid order
PANELS = (
    ("color", "(a) Colour image"),
    ("single", "(b) Single-layer scaled depth"),
    ("triple", "(c) Triple-layer scaled depth"),
    ("normals", "(d) Surface normals"),
    ("jet", "(e) Jet colourised depth"),
    ("mnd", "(f) Minimised normal + depth (MND)"),
)


def default_intrinsics(h: int, w: int) -> np.ndarray:
    """The 7-Scenes depth intrinsics scaled (half-pixel grid) from 640x480 to ``w`` x ``h``."""
    fx, fy, cx, cy = DEFAULT_INTRINSICS
    sy, sx = h / _DEFAULT_SIZE[0], w / _DEFAULT_SIZE[1]
    return np.array(
        [[fx * sx, 0.0, (cx + 0.5) * sx - 0.5], [0.0, fy * sy, (cy + 0.5) * sy - 0.5], [0.0, 0.0, 1.0]],
        dtype=np.float64,
    )


def encode_all(
    depth: np.ndarray, K: np.ndarray, max_depth: float = 10.0, normal_sigma: float = 0.0
) -> dict[str, np.ndarray]:
    """Every encoding of ``depth`` (float32 ``(1, H, W)`` or ``(H, W)`` metres) as ``(H, W, 3)`` float arrays.

    ``single`` is replicated to three channels for display (it then looks like ``triple``, as in the paper).
    """
    d = torch.as_tensor(np.asarray(depth, np.float32)).reshape(1, 1, *np.shape(depth)[-2:])
    k = torch.as_tensor(np.asarray(K, np.float32)).reshape(1, 3, 3)
    out = {}
    for key, _ in PANELS[1:]:
        enc = encode_depth(d, k, key, max_depth, normal_sigma)[0]
        if enc.shape[0] == 1:
            enc = enc.expand(3, -1, -1)
        out[key] = enc.permute(1, 2, 0).numpy()
    return out


def make_figure(
    color: np.ndarray,
    depth: np.ndarray,
    K: np.ndarray,
    out: str | Path,
    max_depth: float = 10.0,
    normal_sigma: float = 0.0,
    title: str | None = None,
    dpi: int = 100,
) -> Path:
    """Write the 2x3 figure of ``color`` (uint8 ``(3, H, W)``) and the encodings of ``depth`` to ``out``."""
    plt = pyplot()
    color = np.asarray(color)
    if color.ndim != 3 or color.shape[0] != 3 or color.dtype != np.uint8:
        raise ValueError(f"expected color uint8 (3, H, W), got {color.dtype} {color.shape}")
    images = {"color": color.transpose(1, 2, 0)}
    images.update(encode_all(depth, K, max_depth, normal_sigma))

    h, w = images["single"].shape[:2]
    fig, axes = plt.subplots(2, 3, figsize=(3 * w / 100 * 0.9 + 0.3, 2 * h / 100 * 0.9 + 0.9), dpi=dpi)
    for ax, (key, label) in zip(axes.flat, PANELS):
        ax.imshow(np.clip(images[key], 0.0, 1.0) if key != "color" else images[key], interpolation="nearest")
        ax.set_title(label, fontsize=10)
        ax.set_axis_off()
    if title:
        fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    return save_figure(fig, out, dpi)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m reloc.report.encoding_figure",
        description="Fig. 3: a frame's colour image and its depth encodings (single, triple, normals, jet, MND).",
    )
    p.add_argument("--color", required=True, type=Path, help="colour image (PNG/JPEG)")
    p.add_argument("--depth", required=True, type=Path, help="16-bit depth PNG (0 and 65535 = invalid)")
    k = p.add_mutually_exclusive_group()
    k.add_argument("--intrinsics", nargs=4, type=float, metavar=("FX", "FY", "CX", "CY"),
                   help="depth-camera intrinsics at the depth image's resolution")
    k.add_argument("--K-file", type=Path, help="3x3 intrinsics text file (tsdf-fusion camera-intrinsics.txt)")
    p.add_argument("--depth-scale", type=float, default=1000.0, help="stored units per metre (default 1000: mm)")
    p.add_argument("--max-depth", type=float, default=10.0, help="metres mapped to 1 (default 10)")
    p.add_argument("--normal-sigma", type=float, default=0.0,
                   help="Gaussian smoothing (pixels) of the depth used for normals (default 0: raw)")
    p.add_argument("--title", default=None, help="figure title (default: the colour file's name)")
    p.add_argument("--out", required=True, type=Path, help="output PNG")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    from reloc.data.io import load_color, load_depth, load_intrinsics_txt

    color = load_color(args.color)
    depth = load_depth(args.depth, scale=args.depth_scale)
    h, w = depth.shape[-2:]
    if args.intrinsics is not None:
        fx, fy, cx, cy = args.intrinsics
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    elif args.K_file is not None:
        K = load_intrinsics_txt(args.K_file)
    else:
        K = default_intrinsics(h, w)
    title = args.title if args.title is not None else args.color.name
    out = make_figure(color, depth, K, args.out, max_depth=args.max_depth,
                      normal_sigma=args.normal_sigma, title=title)
    valid = float((depth > 0).mean())
    print(f"wrote {out} ({w}x{h}, {100 * valid:.1f}% valid depth, max_depth {args.max_depth:g} m)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
