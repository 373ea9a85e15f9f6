"""Scenes to render: triangle geometry with materials and lights, and the procedural room.

World frame of the procedural room: metres, ``z`` up, floor at ``z = 0``, the room spanning
``[0, Lx] × [0, Ly] × [0, Lz]``. Every solid in it is an oriented box (furniture parts) or one
of the room's six planes, which makes exact geometric checks possible
(:meth:`Scene.surface_distance`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from itertools import product

import numpy as np

from reloc.data.synth import textures as tx
from reloc.data.synth.config import SynthConfig
from reloc.data.synth.sensor import srgb_decode

__all__ = ["Material", "Geometry", "Box", "Light", "Lighting", "Scene", "GeometryBuilder", "build_room", "plane_scene"]


@dataclass(eq=False)
class Material:
    """A texture (``(H, W, 3)`` uint8 sRGB, row 0 at the top) and how it is shaded."""

    name: str
    image: np.ndarray
    repeat: bool = True
    lit: bool = True


@dataclass(eq=False)
class Geometry:
    """Triangles sharing one material; per-vertex ``uv`` and a linear RGB ``tint`` (× texture)."""

    material: Material
    positions: np.ndarray  # (N, 3) float32, world metres
    uv: np.ndarray  # (N, 2) float32, v up (v = 1 is the image's top row)
    tint: np.ndarray  # (N, 3) float32, linear RGB multiplier of the texture's albedo
    faces: np.ndarray  # (M, 3) uint32

    def vertex_data(self) -> np.ndarray:
        """Interleaved ``(N, 8)`` float32: position, uv, tint (the renderer's vertex format)."""
        return np.ascontiguousarray(np.concatenate([self.positions, self.uv, self.tint], 1), np.float32)


@dataclass(frozen=True)
class Box:
    """A solid box: centre, half extents along its own axes, rotation ``yaw`` about world z."""

    center: tuple[float, float, float]
    half: tuple[float, float, float]
    yaw: float = 0.0


@dataclass(frozen=True)
class Light:
    """A point light: position (m) and linear RGB intensity (irradiance × m² at normal incidence)."""

    position: tuple[float, float, float]
    rgb: tuple[float, float, float]


@dataclass
class Lighting:
    """Ambient + point lights + a hemisphere ('sky') term along ``up``; Lambert shading."""

    ambient: tuple[float, float, float] = (1.0, 1.0, 1.0)
    lights: list[Light] = field(default_factory=list)
    sky: float = 0.0
    softening: float = 0.3  # m², added to r² so lamps have no singular hot spot


@dataclass
class Scene:
    """Everything the renderer draws, plus what trajectories and moving people need to know."""

    name: str
    geometries: list[Geometry]
    lighting: Lighting
    up: np.ndarray  # (3,) world up
    floor_height: float  # along ``up``
    camera_region: tuple[np.ndarray, np.ndarray] | None = None  # (lo, hi) free space for the camera
    walk_bounds: tuple[np.ndarray, np.ndarray] | None = None  # (lo, hi) where people may walk
    boxes: list[Box] = field(default_factory=list)
    room_size: np.ndarray | None = None  # (Lx, Ly, Lz) of a procedural room
    info: dict = field(default_factory=dict)

    def surface_distance(self, points: np.ndarray) -> np.ndarray:
        """Distance (m) from each ``(N, 3)`` point to the nearest surface of a procedural room.

        Only defined for scenes made of the room's planes and :class:`Box` solids (``build_room``,
        ``plane_scene``); every drawn triangle lies on one of them.
        """
        p = np.asarray(points, np.float64).reshape(-1, 3)
        d = np.full(len(p), np.inf)
        if self.room_size is not None:
            L = np.asarray(self.room_size, np.float64)
            d = np.minimum(d, np.minimum(np.abs(p), np.abs(p - L)).min(1))
        for b in self.boxes:
            c, s = math.cos(b.yaw), math.sin(b.yaw)
            q = p - np.asarray(b.center)
            local = np.stack([c * q[:, 0] + s * q[:, 1], -s * q[:, 0] + c * q[:, 1], q[:, 2]], 1)
            e = np.abs(local) - np.asarray(b.half)
            outside = np.linalg.norm(np.maximum(e, 0), axis=1)
            inside = np.minimum(e.max(1), 0)
            d = np.minimum(d, np.abs(outside + inside))
        return d


# -- geometry building ---------------------------------------------------------------------------
_FACES = (  # (normal axis, sign): the six faces of a box
    (0, -1), (0, 1), (1, -1), (1, 1), (2, -1), (2, 1)
)
_UNIT_UV = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float32)  # a quad's corners, as texture coordinates


class GeometryBuilder:
    """Collects boxes and quads per material and merges them into one :class:`Geometry` each."""

    def __init__(self) -> None:
        self._parts: dict[int, tuple[Material, list]] = {}
        self.boxes: list[Box] = []

    def _add(self, mat: Material, pos: np.ndarray, uv: np.ndarray, tint, faces: np.ndarray) -> None:
        tint = np.broadcast_to(np.asarray(tint, np.float32), (len(pos), 3))
        self._parts.setdefault(id(mat), (mat, []))[1].append((pos, uv, tint, faces))

    def add_quad(self, mat: Material, corners: np.ndarray, tint=(1.0, 1.0, 1.0), uv: np.ndarray | None = None) -> None:
        """A quad: corners bottom-left, bottom-right, top-right, top-left (as seen), uv 0..1."""
        uv = _UNIT_UV if uv is None else uv
        self._add(mat, np.asarray(corners, np.float32), uv, tint, np.array([[0, 1, 2], [0, 2, 3]], np.uint32))

    def add_box(
        self,
        mat: Material,
        center,
        size,
        yaw: float = 0.0,
        tint=(1.0, 1.0, 1.0),
        tile: float | None = 1.0,
        uv_offset=(0.0, 0.0),
        solid: bool = True,
        rotation: np.ndarray | None = None,
    ) -> None:
        """A box of full extents ``size`` centred at ``center``, rotated by ``yaw`` about z.

        Texture coordinates: ``tile`` metres per texture repeat along each face's axes, or the
        whole texture stretched over every face when ``tile`` is ``None``. Side faces keep the
        texture's v along z. ``solid`` boxes are recorded in :attr:`boxes` (static scenery for
        :meth:`Scene.surface_distance`); a ``rotation`` (3x3) replaces ``yaw`` for moving parts.
        """
        half = np.asarray(size, np.float64) / 2
        c = np.asarray(center, np.float64)
        if rotation is not None:
            R = np.asarray(rotation, np.float64)
        else:
            R = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]])
            if solid:
                self.boxes.append(Box(tuple(c), tuple(half), yaw))
        pos, uvs = [], []
        for axis, sign in _FACES:
            a, b = [k for k in range(3) if k != axis]
            if axis != 2:  # side face: u along the horizontal axis, v along z
                a, b = (b, a) if b != 2 else (a, b)
            quad = np.zeros((4, 3))
            quad[:, axis] = sign * half[axis]
            for i, (sa, sb) in enumerate(((-1, -1), (1, -1), (1, 1), (-1, 1))):
                quad[i, a], quad[i, b] = sa * half[a], sb * half[b]
            pos.append(quad @ R.T + c)
            if tile is None:
                uvs.append(_UNIT_UV)
            else:
                uvs.append(np.stack([quad[:, a] + half[a], quad[:, b] + half[b]], 1) / tile + np.asarray(uv_offset))
        faces = np.concatenate([np.array([[0, 1, 2], [0, 2, 3]]) + 4 * i for i in range(6)]).astype(np.uint32)
        self._add(mat, np.concatenate(pos).astype(np.float32), np.concatenate(uvs).astype(np.float32), tint, faces)

    def build(self) -> list[Geometry]:
        """One geometry per material: its parts' vertices concatenated, their faces re-indexed to match."""
        out = []
        for mat, parts in self._parts.values():
            pos, uv, tint, faces = zip(*parts)
            starts = np.cumsum([0] + [len(p) for p in pos[:-1]])
            faces = np.concatenate([f + start for f, start in zip(faces, starts)]).astype(np.uint32)
            out.append(Geometry(mat, *(np.concatenate(a).astype(np.float32) for a in (pos, uv, tint)), faces))
        return out


# -- the procedural room --------------------------------------------------------------------------
@dataclass
class _Wall:
    """A wall seen from inside: left corner at floor level, unit vector to the right, inward normal."""

    origin: np.ndarray
    right: np.ndarray
    normal: np.ndarray
    length: float
    reserved: list[tuple[float, float, float]] = field(default_factory=list)  # (s0, s1, max height) kept free

    def point(self, s: float, d: float, z: float) -> np.ndarray:
        return self.origin + self.right * s + self.normal * d + np.array([0.0, 0.0, z])

    @property
    def yaw(self) -> float:
        """Yaw of a piece whose local x runs along the wall and local y into the room."""
        return math.atan2(self.right[1], self.right[0])


def _walls(L: np.ndarray) -> list[_Wall]:
    Lx, Ly = float(L[0]), float(L[1])
    return [
        _Wall(np.array([Lx, 0.0, 0.0]), np.array([-1.0, 0, 0]), np.array([0, 1.0, 0]), Lx),  # y = 0
        _Wall(np.array([Lx, Ly, 0.0]), np.array([0, -1.0, 0]), np.array([-1.0, 0, 0]), Ly),  # x = Lx
        _Wall(np.array([0.0, Ly, 0.0]), np.array([1.0, 0, 0]), np.array([0, -1.0, 0]), Lx),  # y = Ly
        _Wall(np.array([0.0, 0.0, 0.0]), np.array([0, 1.0, 0]), np.array([1.0, 0, 0]), Ly),  # x = 0
    ]


class _Furnisher:
    """Places furniture made of boxes; keeps footprints from overlapping."""

    def __init__(self, rng: np.random.Generator, b: GeometryBuilder, L: np.ndarray, tpm: float):
        self.rng, self.b, self.L = rng, b, L
        self.footprints: list[tuple[float, float, float, float]] = []  # x0, y0, x1, y1
        self.woods = [Material(f"wood{i}", tx.wood_board(rng, 1.0, 1.0, tpm)) for i in range(3)]
        self.fabric = Material("fabric", tx.fabric(rng))
        self.paper = Material("paper", tx.paper(rng))
        self.metal = Material("metal", tx.metal(rng))
        self.screens = [Material(f"screen{i}", tx.poster(rng, 0.5, 0.3, 256), repeat=False) for i in range(2)]

    def claim(self, x0: float, y0: float, x1: float, y1: float, gap: float = 0.05) -> bool:
        """Reserve a footprint if it lies in the room, ``gap`` away from every other; False if it cannot."""
        if x0 < 0 or y0 < 0 or x1 > self.L[0] or y1 > self.L[1]:
            return False
        if not all(x1 + gap <= a0 or a1 + gap <= x0 or y1 + gap <= b0 or b1 + gap <= y0 for a0, b0, a1, b1 in self.footprints):
            return False
        self.footprints.append((x0, y0, x1, y1))
        return True

    def wood(self) -> Material:
        return self.woods[self.rng.integers(len(self.woods))]

    def tint(self, lo: float = 0.75, hi: float = 1.15) -> np.ndarray:
        return (self.rng.uniform(lo, hi) * (1 + self.rng.normal(0, 0.06, 3))).clip(0.2, 1.4)

    def color(self, s=(0.3, 0.8), v=(0.3, 0.9)) -> np.ndarray:
        return srgb_decode(tx.random_color(self.rng, s, v))

    # a local frame for wall pieces: x along the wall, y into the room, z up
    def placer(self, wall: _Wall, s: float, width: float):
        def put(mat, lx, ly, lz, sx, sy, sz, tint=(1, 1, 1), tile=1.0):
            center = wall.point(s + width / 2 + lx, ly, lz)
            off = self.rng.uniform(0, 1, 2)
            self.b.add_box(mat, center, (sx, sy, sz), yaw=wall.yaw, tint=tint, tile=tile, uv_offset=off)

        return put

    def try_wall_piece(self, walls: list[_Wall], kind: str) -> bool:
        rng = self.rng
        dims = {
            "shelf": ((0.7, 1.4), (0.28, 0.4), (1.5, 2.1)),
            "cabinet": ((0.6, 1.4), (0.4, 0.55), (0.7, 1.1)),
            "wardrobe": ((0.8, 1.5), (0.5, 0.6), (1.8, 2.2)),
            "sofa": ((1.4, 2.2), (0.75, 0.9), (0.8, 0.9)),
            "desk": ((1.0, 1.6), (0.55, 0.75), (0.72, 0.78)),
            "plant": ((0.35, 0.6), (0.35, 0.6), (0.8, 1.5)),
        }[kind]
        for _ in range(30):
            wall = walls[rng.integers(len(walls))]
            w, d, h = (rng.uniform(*r) for r in dims)
            h = min(h, float(self.L[2]) - 0.15)
            if w > wall.length - 0.2:
                continue
            s = rng.uniform(0.05, wall.length - w - 0.05)
            if any(not (s + w <= r0 or r1 <= s) and h > hmax for r0, r1, hmax in wall.reserved):
                continue
            p0, p1 = wall.point(s, 0, 0), wall.point(s + w, d, 0)
            x0, x1 = sorted((p0[0], p1[0]))
            y0, y1 = sorted((p0[1], p1[1]))
            if not self.claim(x0, y0, x1, y1):
                continue
            getattr(self, f"_{kind}")(self.placer(wall, s, w), w, d, h)
            return True
        return False

    def _shelf(self, put, w, d, h):
        rng, mat, t = self.rng, self.wood(), self.tint()
        th = 0.025
        put(mat, -w / 2 + th / 2, d / 2, h / 2, th, d, h, t)
        put(mat, w / 2 - th / 2, d / 2, h / 2, th, d, h, t)
        put(mat, 0, th / 2, h / 2, w - 2 * th, th, h, t * 0.9)
        n = int(rng.integers(3, 6))
        levels = np.linspace(0.05, h - th / 2, n + 1)
        for z in levels:
            put(mat, 0, d / 2, z, w - 2 * th, d - th, th, t)
        for z0, z1 in zip(levels[:-1], levels[1:]):
            x = -w / 2 + th + 0.01
            while x < w / 2 - th - 0.03:
                bw = rng.uniform(0.018, 0.06)
                if rng.random() < 0.12:
                    x += rng.uniform(0.05, 0.2)  # a gap
                    continue
                if x + bw > w / 2 - th:
                    break
                bh = min(rng.uniform(0.14, 0.3), z1 - z0 - th - 0.02)
                bd = min(rng.uniform(0.14, 0.24), d - th - 0.02)
                if bh > 0.05:
                    put(self.paper, x + bw / 2, th + bd / 2 + 0.005, z0 + th / 2 + bh / 2, bw, bd, bh, self.color(), None)
                x += bw + 0.002

    def _cabinet(self, put, w, d, h):
        rng, mat = self.rng, self.wood()
        put(mat, 0, d / 2, h / 2, w, d, h, self.tint())
        front = self.color((0.0, 0.5), (0.4, 0.95)) if rng.random() < 0.5 else self.tint()
        rows = int(rng.integers(2, 5))
        cols = 1 if w < 0.9 else 2
        dh, dw = (h - 0.08) / rows, (w - 0.04) / cols
        for i, j in product(range(rows), range(cols)):
            cx = -w / 2 + 0.02 + dw * (j + 0.5)
            cz = 0.06 + dh * (i + 0.5)
            put(mat, cx, d + 0.01, cz, dw - 0.02, 0.02, dh - 0.02, front)
            put(self.metal, cx, d + 0.03, cz + dh * 0.25, 0.1, 0.02, 0.02, (1, 1, 1))

    def _wardrobe(self, put, w, d, h):
        mat = self.wood()
        t = self.tint()
        put(mat, 0, d / 2, h / 2, w, d, h, t)
        for j in (-1, 1):
            put(mat, j * w / 4, d + 0.01, h / 2, w / 2 - 0.02, 0.02, h - 0.06, t * 1.1)
            put(self.metal, j * 0.04, d + 0.04, h * 0.5, 0.02, 0.03, 0.3, (1, 1, 1))

    def _sofa(self, put, w, d, h):
        c = self.color((0.2, 0.7), (0.25, 0.7))
        put(self.fabric, 0, d / 2, 0.22, w, d, 0.3, c, 0.4)
        put(self.fabric, 0, 0.1, h / 2 + 0.05, w, 0.2, h - 0.1, c, 0.4)
        for j in (-1, 1):
            put(self.fabric, j * (w / 2 - 0.1), d / 2, 0.32, 0.2, d, 0.5, c * 0.9, 0.4)
        n = 2 if w < 1.8 else 3
        cw = (w - 0.4) / n
        for i in range(n):
            put(self.fabric, -w / 2 + 0.2 + cw * (i + 0.5), d / 2 + 0.08, 0.43, cw - 0.02, d - 0.3, 0.12, c * 1.1, 0.4)
        put(self.fabric, -w / 2 + 0.4, 0.3, 0.62, 0.4, 0.14, 0.35, self.color((0.5, 0.9), (0.5, 0.9)), 0.4)
        for x, y in product((-w / 2 + 0.05, w / 2 - 0.05), (0.05, d - 0.05)):
            put(self.metal, x, y, 0.035, 0.05, 0.05, 0.07, (0.3, 0.3, 0.3))

    def _desk(self, put, w, d, h):
        rng, mat, t = self.rng, self.wood(), self.tint()
        put(mat, 0, d / 2, h - 0.015, w, d, 0.03, t)
        for x, y in product((-w / 2 + 0.03, w / 2 - 0.03), (0.03, d - 0.03)):
            put(self.metal, x, y, (h - 0.03) / 2, 0.04, 0.04, h - 0.03, (0.5, 0.5, 0.5))
        screen = self.screens[rng.integers(len(self.screens))]
        put(self.metal, 0, 0.15, h + 0.06, 0.2, 0.15, 0.12, (0.2, 0.2, 0.2))
        put(screen, 0, 0.12, h + 0.32, 0.55, 0.03, 0.34, (1, 1, 1), None)
        for _ in range(int(rng.integers(1, 4))):
            bw, bd, bh = rng.uniform(0.15, 0.3), rng.uniform(0.2, 0.3), rng.uniform(0.02, 0.06)
            put(self.paper, rng.uniform(-w / 2 + 0.2, w / 2 - 0.2), d * 0.6, h + bh / 2, bw, bd, bh, self.color(), None)

    def _plant(self, put, w, d, h):
        rng = self.rng
        pot = min(w, d) * 0.6
        put(self.fabric, 0, d / 2, 0.18, pot, pot, 0.36, self.color((0.1, 0.6), (0.3, 0.8)), 0.3)
        green = srgb_decode(np.array([0.25, 0.5, 0.2]))
        for i in range(int(rng.integers(3, 6))):
            s = rng.uniform(0.2, 0.4) * min(w, d) * 2
            put(self.fabric, rng.uniform(-0.1, 0.1), d / 2 + rng.uniform(-0.1, 0.1), 0.36 + (h - 0.36) * (i + 0.7) / 5,
                s, s, s * 0.8, green * rng.uniform(0.6, 1.2), 0.2)

    def try_table(self, region: tuple[np.ndarray, np.ndarray], max_height: float) -> bool:
        rng = self.rng
        for _ in range(30):
            w, d = rng.uniform(0.9, 1.6), rng.uniform(0.6, 0.9)
            yaw = rng.choice([0.0, math.pi / 2]) + rng.uniform(-0.15, 0.15)
            h = min(rng.uniform(0.72, 0.78), max_height)
            cx, cy = rng.uniform(region[0][0], region[1][0]), rng.uniform(region[0][1], region[1][1])
            ext = 0.5 * (abs(math.cos(yaw)) * w + abs(math.sin(yaw)) * d) + 0.5, 0.5 * (abs(math.sin(yaw)) * w + abs(math.cos(yaw)) * d) + 0.5
            if not self.claim(cx - ext[0], cy - ext[1], cx + ext[0], cy + ext[1], gap=0.1):
                continue
            c, s = math.cos(yaw), math.sin(yaw)

            def at(lx, ly):
                return cx + c * lx - s * ly, cy + s * lx + c * ly

            mat, t = self.wood(), self.tint()
            self.b.add_box(mat, (*at(0, 0), h - 0.02), (w, d, 0.04), yaw, t, 1.0, rng.uniform(0, 1, 2))
            for lx, ly in product((-w / 2 + 0.05, w / 2 - 0.05), (-d / 2 + 0.05, d / 2 - 0.05)):
                self.b.add_box(mat, (*at(lx, ly), (h - 0.04) / 2), (0.05, 0.05, h - 0.04), yaw, t * 0.9)
            chair_c = self.color((0.2, 0.8), (0.3, 0.8))
            for side in (-1, 1):
                if rng.random() < 0.3:
                    continue
                lx = rng.uniform(-w / 4, w / 4)
                sx, sy = at(lx, side * (d / 2 + 0.25))
                bx, by = at(lx, side * (d / 2 + 0.44))
                seat = min(0.45, max_height - 0.45)
                back_h = min(0.45, max_height - seat)
                self.b.add_box(self.fabric, (sx, sy, seat), (0.42, 0.42, 0.04), yaw, chair_c, 0.3)
                self.b.add_box(self.fabric, (bx, by, seat + back_h / 2), (0.4, 0.04, back_h), yaw, chair_c * 0.9, 0.3)
                for lx, ly in product((-0.18, 0.18), (-0.18, 0.18)):
                    px, py = sx + c * lx - s * ly, sy + s * lx + c * ly
                    self.b.add_box(self.metal, (px, py, (seat - 0.02) / 2), (0.03, 0.03, seat - 0.02), yaw, (0.4, 0.4, 0.4))
            return True
        return False


def build_room(cfg: SynthConfig, rng: np.random.Generator) -> Scene:
    """A furnished, textured, lit box room (seed-deterministic through ``rng``)."""
    rc, tpm = cfg.room, float(cfg.room.texels_per_metre)
    L = np.array([rng.uniform(a, b) for a, b in zip(rc.size_min, rc.size_max)])
    Lx, Ly, Lz = (float(v) for v in L)
    b = GeometryBuilder()
    walls = _walls(L)

    # lights: spread along the longer axis, just below the ceiling
    n_lights = max(1, rc.lights)
    lamps = []
    for i in range(n_lights):
        if Lx >= Ly:
            x = (i + rng.uniform(0.3, 0.7)) * Lx / n_lights
            y = rng.uniform(0.3, 0.7) * Ly
        else:
            x = rng.uniform(0.3, 0.7) * Lx
            y = (i + rng.uniform(0.3, 0.7)) * Ly / n_lights
        lamps.append((x, y))

    # floor with a rug, ceiling with lamp fittings
    kind = rng.choice(["planks", "tiles", "carpet"], p=[0.5, 0.3, 0.2])
    floor_img = {"planks": tx.wood_planks, "tiles": tx.tiles, "carpet": tx.carpet}[kind](rng, Lx, Ly, tpm)
    rw, rd = rng.uniform(1.4, min(2.6, Lx - 1.0)), rng.uniform(1.0, min(1.9, Ly - 1.0))
    rug = tx.rug(rng, rw, rd, tpm)
    tx.paste(floor_img, rug, int(rng.uniform(0.4, Ly - rd - 0.4) * tpm), int(rng.uniform(0.4, Lx - rw - 0.4) * tpm))
    floor = Material("floor", floor_img, repeat=False)
    b.add_quad(floor, [[0, 0, 0], [Lx, 0, 0], [Lx, Ly, 0], [0, Ly, 0]])
    ceil = Material("ceiling", tx.ceiling(rng, Lx, Ly, tpm, [(x, Ly - y) for x, y in lamps]), repeat=False)
    b.add_quad(ceil, [[0, 0, Lz], [Lx, 0, Lz], [Lx, Ly, Lz], [0, Ly, Lz]])

    # walls: each its own wallpaper, a door, a window and posters baked in
    styles = rng.permutation(list(tx.WALLPAPER_STYLES))[:4]
    door_wall, window_wall = rng.choice(4, size=2, replace=False)
    for i, (wall, style) in enumerate(zip(walls, styles)):
        img = tx.wallpaper(rng, str(style), wall.length, Lz, tpm)
        H = img.shape[0]
        if i == door_wall:
            dw, dh = 0.9, min(2.05, Lz - 0.15)
            s0 = rng.uniform(0.2, wall.length - dw - 0.2)
            tx.paste(img, tx.door(rng, dw, dh, tpm), H - int(round(dh * tpm)), int(round(s0 * tpm)))
            wall.reserved.append((s0 - 0.1, s0 + dw + 0.1, 0.0))
        if i == window_wall:
            ww = rng.uniform(1.0, min(1.6, wall.length - 0.6))
            z0, z1 = 0.9, min(2.1, Lz - 0.25)
            s0 = rng.uniform(0.3, wall.length - ww - 0.3)
            tx.paste(img, tx.window(rng, ww, z1 - z0, tpm), H - int(round(z1 * tpm)), int(round(s0 * tpm)))
            wall.reserved.append((s0 - 0.05, s0 + ww + 0.05, z0))
        n_posters = int(rng.integers(rc.posters_per_wall[0], rc.posters_per_wall[1] + 1))
        taken = [(r0, r1) for r0, r1, _ in wall.reserved]
        for _ in range(n_posters):
            for _try in range(20):
                pw, ph = rng.uniform(0.4, 1.0), rng.uniform(0.4, 0.9)
                s0 = rng.uniform(0.1, max(0.11, wall.length - pw - 0.1))
                if all(s0 + pw + 0.1 <= a or b_ + 0.1 <= s0 for a, b_ in taken) and s0 + pw < wall.length:
                    zc = rng.uniform(1.35, min(1.8, Lz - ph / 2 - 0.1))
                    tx.paste(img, tx.poster(rng, pw, ph, tpm), H - int(round((zc + ph / 2) * tpm)), int(round(s0 * tpm)))
                    taken.append((s0, s0 + pw))
                    break
        p0, p1 = wall.origin, wall.origin + wall.right * wall.length
        up = np.array([0, 0, Lz])
        b.add_quad(Material(f"wall{i}", img, repeat=False), [p0, p1, p1 + up, p0 + up])

    # furniture: a few tables in the middle (below camera height), the rest along the walls
    f = _Furnisher(rng, b, L, tpm)
    m = cfg.motion.wall_margin
    n_tables = min(2, cfg.room.furniture // 4) if cfg.motion.height[0] > 1.0 else 0
    inner = (np.array([m + 0.2, m + 0.2]), np.array([Lx - m - 0.2, Ly - m - 0.2]))
    for wall in walls:  # keep the door's swing area free
        for r0, r1, hmax in wall.reserved:
            if hmax == 0.0:
                p0, p1 = wall.point(r0, 0, 0), wall.point(r1, 0.8, 0)
                f.footprints.append((min(p0[0], p1[0]), min(p0[1], p1[1]), max(p0[0], p1[0]), max(p0[1], p1[1])))
    placed = 0
    for _ in range(n_tables):
        if inner[1][0] > inner[0][0] and inner[1][1] > inner[0][1]:
            placed += f.try_table(inner, max_height=cfg.motion.height[0] - 0.15)
    kinds = ["shelf", "cabinet", "wardrobe", "sofa", "desk", "plant"]
    weights = np.array([3, 2, 1, 1, 2, 1], float)
    attempts = 0
    while placed < cfg.room.furniture and attempts < 4 * cfg.room.furniture + 10:
        attempts += 1
        placed += f.try_wall_piece(walls, str(rng.choice(kinds, p=weights / weights.sum())))

    lighting = _room_lighting(rng, L, lamps, rc.ambient)
    half = np.minimum(np.asarray(cfg.motion.region, float) / 2, np.array([Lx / 2 - m, Ly / 2 - m]))
    region = (np.array([Lx / 2 - half[0], Ly / 2 - half[1], cfg.motion.height[0]]),
              np.array([Lx / 2 + half[0], Ly / 2 + half[1], cfg.motion.height[1]]))
    walk = (np.array([0.3, 0.3, 0.0]), np.array([Lx - 0.3, Ly - 0.3, Lz]))
    # furniture first, the room's shell last: the early depth test then skips shading the hidden
    # parts of walls and floor (about 15% faster on llvmpipe)
    geometries = sorted(b.build(), key=lambda g: g.material is floor or g.material is ceil or g.material.name.startswith("wall"))
    return Scene(
        name="room",
        geometries=geometries,
        lighting=lighting,
        up=np.array([0.0, 0.0, 1.0]),
        floor_height=0.0,
        camera_region=region,
        walk_bounds=walk,
        boxes=b.boxes,
        room_size=L,
        info={"kind": "room", "size_m": [round(v, 4) for v in L.tolist()], "floor": str(kind), "walls": [str(s) for s in styles],
              "furniture": placed, "lights": len(lamps)},
    )


def _room_lighting(rng: np.random.Generator, L: np.ndarray, lamps: list[tuple[float, float]], ambient: float) -> Lighting:
    """Lamps under the ceiling, scaled so the median irradiance on floor and walls is about 1."""
    z = float(L[2]) - 0.25
    colors = [np.array([1.0, 0.9, 0.75]), np.array([0.95, 0.97, 1.0]), np.array([1.0, 0.95, 0.88])]
    raw = [Light((x, y, z), tuple(colors[rng.integers(3)] * rng.uniform(0.7, 1.3))) for x, y in lamps]
    # sample points on the floor and the walls at mid-height
    g = np.linspace(0.1, 0.9, 7)
    pts, nrm = [], []
    for u in g:
        for v in g:
            pts.append((u * L[0], v * L[1], 0.0)); nrm.append((0, 0, 1))
        for h in (0.3, 0.6):
            pts += [(u * L[0], 0.0, h * L[2]), (u * L[0], L[1], h * L[2]), (0.0, u * L[1], h * L[2]), (L[0], u * L[1], h * L[2])]
            nrm += [(0, 1, 0), (0, -1, 0), (1, 0, 0), (-1, 0, 0)]
    pts, nrm = np.array(pts), np.array(nrm, float)
    soft = 0.3
    E = np.zeros(len(pts))
    for light in raw:
        d = np.asarray(light.position) - pts
        r2 = (d**2).sum(1)
        E += np.mean(light.rgb) * np.clip((d * nrm).sum(1) / np.sqrt(r2), 0, None) / (r2 + soft)
    scale = (1.0 - ambient) / max(np.median(E), 1e-6)
    lights = [Light(l.position, tuple(float(c) * scale for c in l.rgb)) for l in raw]
    return Lighting(ambient=(ambient, ambient, ambient * 0.97), lights=lights, sky=0.0, softening=soft)


def plane_scene(distance: float, normal=(0.0, 0.0, -1.0), size: float = 50.0, albedo: float = 0.5) -> Scene:
    """A test scene: one large unlit plane at perpendicular distance ``distance`` from the origin.

    The plane passes through ``-distance * normal``; its unit ``normal`` points back at the
    origin. With the camera at the identity pose (OpenCV axes) and ``normal = (0, 0, -1)`` the
    plane is fronto-parallel at depth ``distance``.
    """
    n = np.asarray(normal, np.float64)
    n = n / np.linalg.norm(n)
    c = -distance * n
    a = np.cross(n, [1.0, 0, 0] if abs(n[0]) < 0.9 else [0, 1.0, 0])
    a /= np.linalg.norm(a)
    bvec = np.cross(n, a)
    h = size / 2
    corners = [c - h * a - h * bvec, c + h * a - h * bvec, c + h * a + h * bvec, c - h * a + h * bvec]
    img = tx.to_uint8(np.full((4, 4, 3), albedo))
    b = GeometryBuilder()
    b.add_quad(Material("plane", img, lit=False), corners)
    return Scene("plane", b.build(), Lighting(), up=np.array([0.0, -1.0, 0.0]), floor_height=-10.0)
