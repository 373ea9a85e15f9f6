"""Procedural textures for the rendered rooms (numpy only, deterministic for a generator).

Every function returns an ``(H, W, 3)`` ``uint8`` sRGB image, row 0 at the top. Images are
sized in texels from physical sizes (metres × texels per metre) so that patterns keep their
real-world scale. They are meant to be *distinctive*: a camera must be able to tell one wall,
floor region or piece of furniture from another, as in a real indoor scene.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from matplotlib.colors import hsv_to_rgb

__all__ = [
    "fbm",
    "random_color",
    "to_uint8",
    "wood_planks",
    "wood_board",
    "tiles",
    "carpet",
    "wallpaper",
    "WALLPAPER_STYLES",
    "poster",
    "door",
    "window",
    "fabric",
    "paper",
    "metal",
    "ceiling",
    "rug",
    "paste",
]

WALLPAPER_STYLES = ("stripes", "damask", "dots", "diamonds", "bricks", "wainscot", "chevron")


# -- basics -------------------------------------------------------------------------------------
def to_uint8(img: np.ndarray) -> np.ndarray:
    """``[0, 1]`` float image → ``uint8``."""
    return np.clip(np.rint(img * 255.0), 0, 255).astype(np.uint8)


def random_color(rng: np.random.Generator, s: tuple[float, float] = (0.3, 0.8), v: tuple[float, float] = (0.4, 0.9)) -> np.ndarray:
    """A random RGB colour ``(3,)`` in ``[0, 1]``: any hue, saturation and value drawn from the given ranges."""
    return hsv_to_rgb([rng.random(), rng.uniform(*s), rng.uniform(*v)])


def fbm(rng: np.random.Generator, h: int, w: int, cells: float = 8.0, octaves: int = 4) -> np.ndarray:
    """Fractal value noise in about ``[0, 1]``, ``(h, w)`` float32; ``cells`` = features across the width."""
    out = np.zeros((h, w), np.float32)
    amp, total = 1.0, 0.0
    for o in range(octaves):
        cw = max(2, int(round(cells * 2**o)))
        ch = max(2, int(round(cw * h / max(w, 1))))
        grid = torch.from_numpy(rng.random((1, 1, ch + 1, cw + 1), dtype=np.float32))
        up = F.interpolate(grid, size=(h, w), mode="bicubic", align_corners=True)[0, 0].numpy()
        out += amp * up
        total += amp
        amp *= 0.5
    return np.clip(out / total, 0.0, 1.0)


def _px(metres: float, tpm: float) -> int:
    return max(1, int(round(metres * tpm)))


def _canvas(width_m: float, height_m: float, tpm: float) -> tuple[int, int, np.ndarray, np.ndarray]:
    """Texel counts ``h, w`` of an image of the given size and its texel-centre coordinates ``x, y`` in
    metres (``x`` along the width, ``y`` down from the top)."""
    h, w = _px(height_m, tpm), _px(width_m, tpm)
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    return h, w, (x + 0.5) / tpm, (y + 0.5) / tpm


def paste(dst: np.ndarray, src: np.ndarray, top: int, left: int) -> None:
    """Copy ``src`` into ``dst`` at ``(top, left)``, clipped to ``dst``."""
    h, w = src.shape[:2]
    t0, l0 = max(top, 0), max(left, 0)
    t1, l1 = min(top + h, dst.shape[0]), min(left + w, dst.shape[1])
    if t1 > t0 and l1 > l0:
        dst[t0:t1, l0:l1] = src[t0 - top : t1 - top, l0 - left : l1 - left]


# -- wood ---------------------------------------------------------------------------------------
_WOODS = (  # light oak, walnut, cherry, pine, grey-washed
    (0.72, 0.55, 0.36),
    (0.42, 0.28, 0.18),
    (0.60, 0.33, 0.22),
    (0.82, 0.67, 0.45),
    (0.60, 0.58, 0.54),
)


def _grain(rng: np.random.Generator, x: np.ndarray, y: np.ndarray, warp: np.ndarray, freq: float) -> np.ndarray:
    """Wood grain along ``x``: growth rings as a warped sine of ``y``."""
    phase = rng.uniform(0, 2 * np.pi)
    rings = 0.5 + 0.5 * np.sin(2 * np.pi * freq * (y + 0.05 * np.sin(2.0 * x + phase)) + 6.0 * warp + phase)
    return rings**3


def wood_planks(rng: np.random.Generator, width_m: float, height_m: float, tpm: float) -> np.ndarray:
    """A floor of wooden planks running along the width, staggered joints, per-plank tone."""
    h, w, x, y = _canvas(width_m, height_m, tpm)
    base = np.array(_WOODS[rng.integers(len(_WOODS))])
    plank_w = rng.uniform(0.12, 0.2)
    row = np.floor(y / plank_w).astype(np.int64)
    n_rows = int(row.max()) + 1
    plank_id = np.zeros((h, w), np.int64)
    joint = np.zeros((h, w), bool)
    for r in range(n_rows):
        lengths = rng.uniform(0.7, 2.0, size=int(width_m / 0.7) + 3)
        edges = np.cumsum(lengths) - rng.uniform(0, lengths[0])
        mask = row == r
        xs = x[mask]
        k = np.searchsorted(edges, xs)
        plank_id[mask] = r * 1000 + k
        d = np.minimum(np.abs(xs - edges[np.clip(k, 0, len(edges) - 1)]), np.abs(xs - edges[np.clip(k - 1, 0, len(edges) - 1)]))
        joint[mask] = d < 0.004
    ids, inv = np.unique(plank_id, return_inverse=True)
    tone = rng.uniform(0.75, 1.2, size=(len(ids), 1)) * (1 + rng.normal(0, 0.05, size=(len(ids), 3)))
    warp = fbm(rng, h, w, cells=width_m * 1.5, octaves=3)
    g = _grain(rng, x, y * 1.0, warp, freq=rng.uniform(12, 25))
    fine = fbm(rng, h, w, cells=width_m * 12, octaves=2)
    img = base * tone[inv.reshape(h, w)] * (0.78 + 0.22 * g[..., None]) * (0.9 + 0.2 * fine[..., None])
    gap = (np.abs(y - (row + 0.5) * plank_w) > plank_w / 2 - 0.004) | joint
    img[gap] *= 0.35
    return to_uint8(img)


def wood_board(rng: np.random.Generator, width_m: float, height_m: float, tpm: float) -> np.ndarray:
    """One wooden surface (table top, shelf board, cabinet front) with grain."""
    h, w, x, y = _canvas(width_m, height_m, tpm)
    base = np.array(_WOODS[rng.integers(len(_WOODS))]) * rng.uniform(0.85, 1.1)
    warp = fbm(rng, h, w, cells=max(2.0, width_m * 2), octaves=3)
    g = _grain(rng, x, y, warp, freq=rng.uniform(10, 30))
    fine = fbm(rng, h, w, cells=max(4.0, width_m * 16), octaves=2)
    return to_uint8(base * (0.75 + 0.25 * g[..., None]) * (0.9 + 0.2 * fine[..., None]))


# -- floors -------------------------------------------------------------------------------------
def tiles(rng: np.random.Generator, width_m: float, height_m: float, tpm: float) -> np.ndarray:
    """Square tiles with grout, per-tile shade and a few patterned tiles."""
    h, w, x, y = _canvas(width_m, height_m, tpm)
    size = rng.choice([0.3, 0.4, 0.5, 0.6])
    ix, iy = np.floor(x / size).astype(np.int64), np.floor(y / size).astype(np.int64)
    fx, fy = x / size - ix, y / size - iy
    c1, c2 = random_color(rng, (0.05, 0.35), (0.55, 0.95)), random_color(rng, (0.1, 0.5), (0.3, 0.7))
    nx, ny = int(ix.max()) + 1, int(iy.max()) + 1
    checker = rng.random() < 0.5
    shade = rng.uniform(0.88, 1.08, size=(ny, nx))
    special = rng.random((ny, nx)) < 0.08
    motif_color = random_color(rng, (0.5, 0.9), (0.3, 0.8))
    sel = ((ix + iy) % 2 == 1) if checker else np.zeros_like(ix, bool)
    img = np.where(sel[..., None], c2, c1) * shade[iy, ix][..., None]
    r = np.hypot(fx - 0.5, fy - 0.5)
    motif = special[iy, ix] & ((np.abs(r - 0.3) < 0.06) | (np.abs(np.abs(fx - 0.5) - np.abs(fy - 0.5)) < 0.04))
    img[motif] = motif_color
    img *= (0.92 + 0.16 * fbm(rng, h, w, cells=width_m * 6, octaves=3))[..., None]
    grout = (np.minimum(fx, 1 - fx) * size < 0.004) | (np.minimum(fy, 1 - fy) * size < 0.004)
    img[grout] = np.array([0.55, 0.53, 0.5]) * 0.8
    return to_uint8(img)


def carpet(rng: np.random.Generator, width_m: float, height_m: float, tpm: float) -> np.ndarray:
    """Wall-to-wall carpet: coloured, mottled fibres."""
    h, w = _px(height_m, tpm), _px(width_m, tpm)
    c = random_color(rng, (0.2, 0.6), (0.3, 0.7))
    n = fbm(rng, h, w, cells=width_m * 3, octaves=5)
    fibre = rng.random((h, w)).astype(np.float32)
    return to_uint8(c * (0.7 + 0.45 * n[..., None]) * (0.85 + 0.15 * fibre[..., None]))


def rug(rng: np.random.Generator, width_m: float, height_m: float, tpm: float) -> np.ndarray:
    """A patterned rug: field colour, bordered, with a central medallion and repeating motifs."""
    h, w, x, y = _canvas(width_m, height_m, tpm)
    u, v = x / width_m, y / height_m
    field_c, border_c, motif_c = (random_color(rng, (0.4, 0.9), (0.3, 0.8)) for _ in range(3))
    img = np.broadcast_to(field_c, (h, w, 3)).copy()
    edge = np.minimum(np.minimum(u, 1 - u) * width_m, np.minimum(v, 1 - v) * height_m)
    img[edge < 0.12] = border_c
    img[(edge > 0.15) & (edge < 0.18)] = motif_c
    k = rng.uniform(6, 14)
    pattern = np.sin(2 * np.pi * k * x) * np.sin(2 * np.pi * k * y) > 0.6
    img[pattern & (edge > 0.2)] = motif_c * 0.8 + 0.1
    med = np.hypot((u - 0.5) * width_m, (v - 0.5) * height_m)
    img[(med < min(width_m, height_m) * 0.22) & (edge > 0.2)] = border_c
    img[(np.abs(med - min(width_m, height_m) * 0.16) < 0.03)] = motif_c
    img *= (0.85 + 0.2 * fbm(rng, h, w, cells=width_m * 8, octaves=3))[..., None]
    return to_uint8(img)


# -- walls --------------------------------------------------------------------------------------
def wallpaper(rng: np.random.Generator, style: str, width_m: float, height_m: float, tpm: float) -> np.ndarray:
    """A wall covering of one of :data:`WALLPAPER_STYLES`, with a baseboard along the bottom."""
    h, w, x, y = _canvas(width_m, height_m, tpm)
    c1 = random_color(rng, (0.05, 0.4), (0.6, 0.95))
    c2 = random_color(rng, (0.3, 0.7), (0.35, 0.8))
    if style == "stripes":
        widths = rng.uniform(0.03, 0.25, size=int(width_m / 0.03) + 2)
        edges = np.cumsum(widths)
        k = np.searchsorted(edges, x[0])
        colors = np.stack([c1, c2, random_color(rng, (0.2, 0.6), (0.5, 0.9))])[rng.integers(0, 3, size=len(edges) + 1)]
        img = np.broadcast_to(colors[k][None], (h, w, 3)).copy()
    elif style == "damask":
        p = rng.uniform(0.25, 0.45)
        a, b = 2 * np.pi * x / p, 2 * np.pi * y / (p * 1.4)
        f = np.sin(a) * np.sin(b) + 0.5 * np.sin(2 * a + b) * np.cos(a - 2 * b)
        img = np.where((f > 0.45)[..., None], c2, c1)
    elif style == "dots":
        p = rng.uniform(0.12, 0.3)
        row = np.floor(y / p)
        fx = (x / p + 0.5 * (row % 2)) % 1.0 - 0.5
        fy = (y / p) % 1.0 - 0.5
        img = np.where((np.hypot(fx, fy) < rng.uniform(0.15, 0.35))[..., None], c2, c1)
    elif style == "diamonds":
        p = rng.uniform(0.2, 0.5)
        fx, fy = (x / p) % 1.0 - 0.5, (y / (1.5 * p)) % 1.0 - 0.5
        d = np.abs(fx) + np.abs(fy)
        img = np.where((d < 0.42)[..., None], c1, c2)
        img[np.abs(d - 0.46) < 0.02] = c1 * 0.5
    elif style == "bricks":
        bw, bh = rng.uniform(0.2, 0.3), rng.uniform(0.06, 0.09)
        row = np.floor(y / bh)
        bx = x / bw + 0.5 * (row % 2)
        ix = np.floor(bx).astype(np.int64)
        key = (row.astype(np.int64) * 7919 + ix) % 4096
        tone = rng.uniform(0.75, 1.15, size=4096)[key]
        brick = random_color(rng, (0.4, 0.7), (0.45, 0.7)) if rng.random() < 0.7 else c1
        img = brick * tone[..., None]
        mortar = ((bx % 1.0) * bw < 0.01) | (((y / bh) % 1.0) * bh < 0.01)
        img[mortar] = np.array([0.75, 0.73, 0.7])
    elif style == "chevron":
        p = rng.uniform(0.15, 0.35)
        f = ((y + np.abs((x % p) - p / 2)) / (p / 2)) % 2.0
        img = np.where((f < 1.0)[..., None], c1, c2)
    elif style == "wainscot":
        img = np.broadcast_to(c1, (h, w, 3)).copy()
        panel_top = height_m - rng.uniform(0.8, 1.1)
        lower = y > panel_top
        img[lower] = c2
        pw = rng.uniform(0.4, 0.7)
        fx = (x % pw) / pw
        frame = lower & ((np.abs(fx - 0.5) > 0.42) | (np.abs(y - panel_top) < 0.03) | (y > height_m - 0.15))
        img[frame] = c2 * 0.75
    else:
        raise ValueError(f"unknown wallpaper style {style!r}; known: {WALLPAPER_STYLES}")
    img = img * (0.93 + 0.1 * fbm(rng, h, w, cells=width_m * 4, octaves=3))[..., None]
    base_h = rng.uniform(0.07, 0.12)
    img[y > height_m - base_h] = random_color(rng, (0.0, 0.2), (0.6, 0.95)) if rng.random() < 0.6 else np.array(_WOODS[1])
    return to_uint8(img)


def poster(rng: np.random.Generator, width_m: float, height_m: float, tpm: float) -> np.ndarray:
    """A framed poster: coloured background with random shapes, a 'landscape' or text blocks."""
    h, w, x, y = _canvas(width_m, height_m, tpm)
    u, v = x / width_m, y / height_m
    kind = rng.integers(3)
    bg = random_color(rng, (0.2, 0.9), (0.4, 1.0))
    img = np.broadcast_to(bg, (h, w, 3)).copy()
    if kind == 0:  # abstract shapes
        for _ in range(rng.integers(4, 10)):
            c = random_color(rng, (0.5, 1.0), (0.3, 1.0))
            cx, cy, r = rng.uniform(0.1, 0.9), rng.uniform(0.1, 0.9), rng.uniform(0.05, 0.3)
            shape = rng.integers(3)
            if shape == 0:
                m = np.hypot((u - cx) * width_m, (v - cy) * height_m) < r * min(width_m, height_m)
            elif shape == 1:
                m = (np.abs(u - cx) < r) & (np.abs(v - cy) < r * rng.uniform(0.3, 1.5))
            else:
                m = (v - cy > -r) & (np.abs(u - cx) < (v - cy + r) * 0.6) & (v - cy < r)
            img[m] = c
    elif kind == 1:  # landscape: sky gradient, sun, mountain ridges
        top, bottom = random_color(rng, (0.3, 0.8), (0.6, 1.0)), random_color(rng, (0.2, 0.6), (0.7, 1.0))
        img = top * (1 - v[..., None]) + bottom * v[..., None]
        sx, sy = rng.uniform(0.2, 0.8), rng.uniform(0.15, 0.4)
        img[np.hypot((u - sx) * width_m, (v - sy) * height_m) < 0.06 * width_m + 0.02] = random_color(rng, (0.6, 1), (0.9, 1))
        for layer in range(3):
            ridge = np.cumsum(rng.normal(0, 0.03, size=w))
            ridge = 0.45 + 0.15 * layer + (ridge - ridge.mean()) * 0.8
            img[v > ridge[None, :]] = random_color(rng, (0.3, 0.8), (0.15 + 0.2 * layer, 0.4 + 0.2 * layer))
    else:  # text-like: title bar and lines of 'words'
        ink = random_color(rng, (0.0, 0.6), (0.0, 0.3))
        img[(v > 0.08) & (v < 0.22) & (u > 0.08) & (u < 0.92)] = random_color(rng, (0.6, 1), (0.4, 0.9))
        line_h = rng.uniform(0.04, 0.07)
        lines = np.floor((v - 0.3) / line_h)
        inline = (v > 0.3) & (v < 0.9) & (((v - 0.3) / line_h) % 1.0 < 0.55) & (u > 0.1) & (u < 0.9)
        word = np.sin(2 * np.pi * (u * rng.uniform(8, 15) + lines * 0.37)) > -0.3
        img[inline & word] = ink
    img *= (0.95 + 0.08 * fbm(rng, h, w, cells=4, octaves=2))[..., None]
    frame = np.minimum(np.minimum(u, 1 - u) * width_m, np.minimum(v, 1 - v) * height_m) < rng.uniform(0.015, 0.04)
    img[frame] = random_color(rng, (0.0, 0.4), (0.05, 0.9))
    return to_uint8(img)


def door(rng: np.random.Generator, width_m: float, height_m: float, tpm: float) -> np.ndarray:
    """A panelled door with a handle."""
    img = wood_board(rng, width_m, height_m, tpm).astype(np.float32) / 255.0
    _, _, x, y = _canvas(width_m, height_m, tpm)
    if rng.random() < 0.5:
        img[:] = random_color(rng, (0.0, 0.5), (0.5, 0.95)) * (0.95 + 0.05 * img.mean(-1, keepdims=True))
    for (y0, y1) in ((0.15, height_m * 0.45), (height_m * 0.52, height_m - 0.15)):
        for (x0, x1) in ((0.12, width_m / 2 - 0.05), (width_m / 2 + 0.05, width_m - 0.12)):
            edge = (np.abs(x - x0) < 0.012) | (np.abs(x - x1) < 0.012) | (np.abs(y - y0) < 0.012) | (np.abs(y - y1) < 0.012)
            inside = (x > x0 - 0.012) & (x < x1 + 0.012) & (y > y0 - 0.012) & (y < y1 + 0.012)
            img[edge & inside] *= 0.6
    img[np.hypot(x - (width_m - 0.1), y - height_m * 0.5) < 0.035] = np.array([0.8, 0.75, 0.5])
    frame = (x < 0.05) | (x > width_m - 0.05) | (y < 0.05)
    img[frame] = np.array([0.9, 0.9, 0.88])
    return to_uint8(img)


def window(rng: np.random.Generator, width_m: float, height_m: float, tpm: float) -> np.ndarray:
    """A window: white frame, panes showing a bright sky with clouds and a tree line."""
    h, w, x, y = _canvas(width_m, height_m, tpm)
    v = y / height_m
    sky = np.array([0.55, 0.72, 0.95]) * (1 - 0.3 * v[..., None]) + 0.15
    clouds = fbm(rng, h, w, cells=3, octaves=4)
    img = sky * (1 - np.clip((clouds - 0.5) * 3, 0, 1)[..., None]) + np.clip((clouds - 0.5) * 3, 0, 1)[..., None] * 0.97
    trees = 0.72 + 0.08 * np.sin(x[0] * rng.uniform(6, 12)) + 0.04 * np.sin(x[0] * rng.uniform(20, 40))
    img[v > trees[None, :]] = np.array([0.15, 0.35, 0.12]) * (0.7 + 0.6 * fbm(rng, h, w, cells=10, octaves=2))[v > trees[None, :]][:, None]
    bars = (np.abs(x - width_m / 2) < 0.025) | (np.abs(y - height_m / 2) < 0.025)
    frame = (x < 0.06) | (x > width_m - 0.06) | (y < 0.06) | (y > height_m - 0.06)
    img[bars | frame] = np.array([0.93, 0.93, 0.92])
    return to_uint8(np.clip(img, 0, 1))


def ceiling(rng: np.random.Generator, width_m: float, height_m: float, tpm: float, lamps: list[tuple[float, float]]) -> np.ndarray:
    """An off-white ceiling with round lamp fittings at ``lamps`` (metres from the top-left)."""
    h, w, x, y = _canvas(width_m, height_m, tpm)
    img = np.array([0.9, 0.89, 0.86]) * (0.93 + 0.1 * fbm(rng, h, w, cells=width_m * 2, octaves=3))[..., None]
    for lx, ly in lamps:
        r = np.hypot(x - lx, y - ly)
        img[r < 0.22] = np.array([0.6, 0.6, 0.62])
        img[r < 0.18] = np.array([1.0, 0.98, 0.92])
    return to_uint8(img)


# -- furniture materials -----------------------------------------------------------------------
def fabric(rng: np.random.Generator, size_px: int = 128) -> np.ndarray:
    """A woven fabric: fine weave plus mottling, near white (tinted per object)."""
    y, x = np.mgrid[0:size_px, 0:size_px].astype(np.float32)
    weave = 0.5 + 0.25 * np.sin(x * 1.6) * np.sin(y * 1.6)
    n = fbm(rng, size_px, size_px, cells=6, octaves=3)
    return to_uint8(np.repeat(((0.75 + 0.15 * weave + 0.2 * n) / 1.1)[..., None], 3, -1))


def paper(rng: np.random.Generator, size_px: int = 64) -> np.ndarray:
    """Book-cover cloth: light, slightly noisy, with a darker band (tinted per book)."""
    n = fbm(rng, size_px, size_px, cells=4, octaves=3)
    img = np.repeat((0.85 + 0.15 * n)[..., None], 3, -1)
    img[int(size_px * 0.2) : int(size_px * 0.28)] *= 0.5
    img[int(size_px * 0.7) : int(size_px * 0.74)] *= 0.6
    return to_uint8(img)


def metal(rng: np.random.Generator, size_px: int = 64) -> np.ndarray:
    """Brushed metal: horizontal streaks."""
    streak = rng.random((size_px, 1)).astype(np.float32)
    n = fbm(rng, size_px, size_px, cells=2, octaves=2)
    return to_uint8(np.repeat((0.6 + 0.15 * streak + 0.15 * n)[..., None], 3, -1))
