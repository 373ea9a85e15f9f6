"""Moving people for the ``dynamic`` condition: box-built walkers that cross the camera's view.

Each person walks in a straight line at constant speed (folded back at the walls of a room),
swinging legs and arms. Walks are planned from the camera path so that every person crosses
the view: at a chosen time the person passes a point ``distance`` metres ahead of the camera,
walking roughly across its line of sight. They are drawn in both colour and depth like any
other geometry.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from reloc.data.synth import textures as tx
from reloc.data.synth.config import DynamicConfig
from reloc.data.synth.scene import Geometry, GeometryBuilder, Material, Scene
from reloc.data.synth.sensor import srgb_decode
from reloc.data.synth.trajectory import PoseCurve

__all__ = ["Person", "Crowd"]

_SKIN = ((0.95, 0.8, 0.68), (0.84, 0.64, 0.5), (0.62, 0.43, 0.3), (0.4, 0.27, 0.18))


def _reflect(x: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Fold ``x`` back into ``[lo, hi]`` (mirror at the bounds)."""
    span = np.maximum(hi - lo, 1e-9)
    y = np.mod(x - lo, 2 * span)
    return lo + np.where(y > span, 2 * span - y, y)


@dataclass
class Person:
    """One walker: passes ``crossing`` (on the floor) at time ``t_cross`` (s), heading ``direction``."""

    crossing: np.ndarray
    direction: np.ndarray
    speed: float
    t_cross: float
    height: float
    phase: float
    colors: dict[str, np.ndarray]


class Crowd:
    """People walking through a scene; :meth:`geometry` gives their triangles at a time."""

    def __init__(self, people: list[Person], scene: Scene, material: Material):
        self.people = people
        self.up = scene.up / np.linalg.norm(scene.up)
        self.floor = scene.floor_height
        self.bounds = scene.walk_bounds
        self.material = material

    @classmethod
    def plan(
        cls,
        rng: np.random.Generator,
        scene: Scene,
        curve: PoseCurve,
        times: np.ndarray,
        cfg: DynamicConfig,
        fps: float,
        depth_probe: Callable[[np.ndarray], np.ndarray] | None = None,
        K: np.ndarray | None = None,
    ) -> Crowd:
        """Plan ``cfg.people`` walks crossing the view of the camera following ``curve`` at ``times``.

        Frame ``k`` is seen at curve time ``times[k]``; people live in real time
        ``times[0] + k / fps`` (the same unless the path is sped up). With a ``depth_probe``
        (camera-to-world pose → rendered depth image, intrinsics ``K``), each crossing point is
        chosen where the person stands in free space in front of the visible surfaces (not inside
        a wall or behind furniture); otherwise at a random distance.
        """
        up = scene.up / np.linalg.norm(scene.up)
        n = len(times)
        people = []
        for i in range(cfg.people):
            k_cross = min(n - 1, int((i + rng.uniform(0.25, 0.75)) / max(cfg.people, 1) * n))
            t_cross = float(times[0]) + k_cross / fps
            T = curve.poses(np.array([times[k_cross]]))[0]
            cam, fwd = T[:3, 3], T[:3, 2]
            fh = fwd - np.dot(fwd, up) * up
            if np.linalg.norm(fh) < 1e-3:  # looking straight down/up: use the camera's x axis
                fh = np.cross(up, T[:3, 0])
            fh /= np.linalg.norm(fh)
            height = rng.uniform(*cfg.height)
            candidates = np.linspace(cfg.distance[0], cfg.distance[1], 7)
            rng.shuffle(candidates)
            points = [cls._on_floor(cam + fh * d, scene) for d in candidates]
            if depth_probe is not None and K is not None:
                depth = depth_probe(T)
                margins = [cls._free_margin(p + up * 0.6 * height, T, depth, K) for p in points]
                free = [j for j, m in enumerate(margins) if m > 0.25]
                p = points[free[0] if free else int(np.argmax(margins))]  # else the least hidden
            else:
                p = points[0]
            side = np.cross(up, fh)
            ang = rng.uniform(-math.radians(30), math.radians(30))
            direction = (math.cos(ang) * side + math.sin(ang) * fh) * (1 if rng.random() < 0.5 else -1)
            shirt = srgb_decode(tx.random_color(rng, (0.3, 0.9), (0.3, 0.95)))
            pants = srgb_decode(tx.random_color(rng, (0.2, 0.7), (0.1, 0.5)))
            skin = srgb_decode(np.array(_SKIN[rng.integers(len(_SKIN))]))
            hair = srgb_decode(tx.random_color(rng, (0.3, 0.7), (0.05, 0.35)))
            people.append(
                Person(p, direction / np.linalg.norm(direction), rng.uniform(*cfg.speed), t_cross, height,
                       rng.uniform(0, 2 * np.pi), {"shirt": shirt, "pants": pants, "skin": skin, "hair": hair})
            )
        material = Material("people", tx.fabric(rng), repeat=True, lit=True)
        return cls(people, scene, material)

    @staticmethod
    def _on_floor(p: np.ndarray, scene: Scene) -> np.ndarray:
        up = scene.up / np.linalg.norm(scene.up)
        p = p - (np.dot(p, up) - scene.floor_height) * up
        return p if scene.walk_bounds is None else np.clip(p, *scene.walk_bounds)

    @staticmethod
    def _free_margin(x: np.ndarray, T: np.ndarray, depth: np.ndarray, K: np.ndarray) -> float:
        """How far (m) the visible surface lies behind world point ``x`` (negative: ``x`` is hidden)."""
        xc = T[:3, :3].T @ (x - T[:3, 3])
        if xc[2] < 0.3:
            return -np.inf
        u, v = (K @ (xc / xc[2]))[:2]
        H, W = depth.shape
        if not (0 <= u < W and 0 <= v < H):
            return -np.inf
        z = float(depth[int(v), int(u)])
        return np.inf if z <= 0 else z - float(xc[2])

    def _position(self, p: Person, t: float) -> tuple[np.ndarray, np.ndarray]:
        def at(tt: float) -> np.ndarray:
            x = p.crossing + p.direction * p.speed * (tt - p.t_cross)
            if self.bounds is not None:
                x = _reflect(x, *self.bounds)
                x -= (np.dot(x, self.up) - self.floor) * self.up
            return x

        pos = at(t)
        heading = at(t + 0.05) - at(t - 0.05)
        heading -= np.dot(heading, self.up) * self.up
        n = np.linalg.norm(heading)
        return pos, (heading / n if n > 1e-9 else p.direction)

    def geometry(self, t: float) -> Geometry:
        """All people at time ``t`` (seconds) as one geometry with a fixed topology."""
        b = GeometryBuilder()
        for p in self.people:
            pos, f = self._position(p, t)
            u = self.up
            left = np.cross(u, f)
            frame = np.stack([f, left, u], 1)  # local (forward, left, up) -> world
            H = p.height
            leg, torso, head, arm = 0.47 * H, 0.3 * H, 0.13 * H, 0.36 * H
            cycle = 2 * np.pi * p.speed / 1.4 * t + p.phase
            swing = math.radians(25) * math.sin(cycle)
            bob = 0.02 * abs(math.cos(cycle))

            def part(pivot, offset, size, angle, tint):
                c, s = math.cos(angle), math.sin(angle)
                Ry = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])  # about the local lateral axis
                R = frame @ Ry
                center = pos + frame @ np.asarray(pivot, float) + R @ np.asarray(offset, float) + u * bob
                b.add_box(self.material, center, size, tint=tint, tile=0.25, solid=False, rotation=R)

            for side, a in ((1, swing), (-1, -swing)):
                part((0, side * 0.09, leg), (0, 0, -leg / 2), (0.14, 0.13, leg), a, p.colors["pants"])
                part((0, side * 0.25, leg + torso - 0.04), (0, 0, -arm / 2), (0.09, 0.09, arm), -a * 0.8, p.colors["shirt"] * 0.9)
            part((0, 0, leg), (0, 0, torso / 2), (0.22, 0.4, torso), 0.0, p.colors["shirt"])
            part((0, 0, leg + torso + 0.03), (0, 0, head / 2), (0.2, 0.17, head), 0.0, p.colors["skin"])
            part((0, 0, leg + torso + 0.03 + head * 0.8), (-0.01, 0, head * 0.15), (0.22, 0.19, head * 0.3), 0.0, p.colors["hair"])
        geoms = b.build()
        if not geoms:
            return Geometry(self.material, np.zeros((0, 3), np.float32), np.zeros((0, 2), np.float32),
                            np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint32))
        return geoms[0]
