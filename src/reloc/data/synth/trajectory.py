"""Camera trajectories: smooth hand-held paths through a room, and pose lists from files.

A trajectory is a :class:`PoseCurve`: ``poses(t)`` gives camera-to-world 4x4 matrices (OpenCV
camera axes) at times ``t`` in seconds. Continuous curves let the generator render sub-frames
inside the exposure (motion blur) and speed a path up (the ``fast`` condition).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
import torch

from reloc.data.synth.config import MotionConfig
from reloc.common.geometry import check_rigid, matrix_to_pose, pose_to_matrix

__all__ = [
    "PoseCurve",
    "HandShake",
    "SplineTrajectory",
    "PoseListTrajectory",
    "look_rotation",
    "random_room_trajectory",
    "load_trajectory",
]


class PoseCurve(Protocol):
    """Camera-to-world poses as a function of time (seconds)."""

    def poses(self, t: np.ndarray) -> np.ndarray:  # (N,) -> (N, 4, 4)
        ...


def look_rotation(forward: np.ndarray, up: np.ndarray, roll: np.ndarray | float = 0.0) -> np.ndarray:
    """Camera-to-world rotations ``(N, 3, 3)`` looking along ``forward`` with OpenCV axes.

    Columns are the camera's x (right), y (down), z (forward) axes in world coordinates; the
    camera is level (x horizontal) for ``roll = 0``, rolled by ``roll`` radians about z otherwise.
    """
    f = np.asarray(forward, np.float64).reshape(-1, 3)
    f = f / np.linalg.norm(f, axis=1, keepdims=True)
    right = np.cross(f, np.asarray(up, np.float64))
    n = np.linalg.norm(right, axis=1, keepdims=True)
    if (n < 1e-9).any():
        raise ValueError("look_rotation: forward is parallel to up")
    right /= n
    down = np.cross(f, right)
    roll = np.broadcast_to(np.asarray(roll, np.float64), (len(f),))
    c, s = np.cos(roll)[:, None], np.sin(roll)[:, None]
    x = c * right + s * down
    y = -s * right + c * down
    return np.stack([x, y, f], axis=2)


def _axis_angle_to_matrix(w: np.ndarray) -> np.ndarray:
    """Rodrigues: ``(N, 3)`` rotation vectors to ``(N, 3, 3)`` matrices."""
    w = np.asarray(w, np.float64).reshape(-1, 3)
    theta = np.linalg.norm(w, axis=1)[:, None, None]
    k = np.where(theta[..., 0] > 1e-12, w / np.maximum(theta[..., 0], 1e-12), 0.0)
    Kx = np.zeros((len(w), 3, 3))
    Kx[:, 0, 1], Kx[:, 0, 2], Kx[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    Kx[:, 1, 0], Kx[:, 2, 0], Kx[:, 2, 1] = k[:, 2], -k[:, 1], k[:, 0]
    return np.eye(3) + np.sin(theta) * Kx + (1 - np.cos(theta)) * (Kx @ Kx)


@dataclass
class HandShake:
    """Small tremor of a hand-held camera: sums of sinusoids, in the camera frame."""

    freq: np.ndarray  # (6, C) Hz for tx, ty, tz, rx, ry, rz
    phase: np.ndarray  # (6, C)
    amp: np.ndarray  # (6,) metres (translation) and radians (rotation), per channel

    @classmethod
    def random(cls, rng: np.random.Generator, translation: float, rotation_deg: float, freq: tuple[float, float], components: int = 3) -> HandShake:
        f = rng.uniform(freq[0], freq[1], size=(6, components))
        phase = rng.uniform(0, 2 * np.pi, size=(6, components))
        amp = np.array([translation] * 3 + [math.radians(rotation_deg)] * 3) / math.sqrt(components)
        return cls(f, phase, amp)

    def __call__(self, t: np.ndarray) -> np.ndarray:
        """``(N, 4, 4)`` perturbations to right-multiply onto camera-to-world poses."""
        t = np.asarray(t, np.float64).reshape(-1)
        s = np.sin(2 * np.pi * self.freq[None] * t[:, None, None] + self.phase[None]).sum(-1) * self.amp  # (N, 6)
        T = np.tile(np.eye(4), (len(t), 1, 1))
        T[:, :3, :3] = _axis_angle_to_matrix(s[:, 3:])
        T[:, :3, 3] = s[:, :3]
        return T


def _bspline(ctrl: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Uniform cubic B-spline through control rows ``ctrl`` (K, D) at parameters ``u`` in [0, K-3]."""
    K = len(ctrl)
    i = np.clip(np.floor(u).astype(np.int64), 0, K - 4)
    s = np.clip(u - i, 0.0, 1.0)[:, None]
    b0 = (1 - s) ** 3 / 6
    b1 = (3 * s**3 - 6 * s**2 + 4) / 6
    b2 = (-3 * s**3 + 3 * s**2 + 3 * s + 1) / 6
    b3 = s**3 / 6
    return b0 * ctrl[i] + b1 * ctrl[i + 1] + b2 * ctrl[i + 2] + b3 * ctrl[i + 3]


@dataclass
class SplineTrajectory:
    """Cubic B-spline through random waypoints: position and heading (yaw, pitch, roll).

    Control point ``k`` is associated with time ``t0 + (k - 1) * interval``; the curve is valid
    for ``t`` in ``[t0, t0 + (K - 3) * interval]``. B-splines are C² and stay in the convex hull
    of their control points, so a path whose waypoints are in the free space stays in it.
    """

    positions: np.ndarray  # (K, 3)
    angles: np.ndarray  # (K, 3): yaw (about up), pitch (up positive), roll; radians
    interval: float
    t0: float
    up: np.ndarray
    shake: HandShake | None = None

    def poses(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, np.float64).reshape(-1)
        u = (t - self.t0) / self.interval
        p = _bspline(self.positions, u)
        yaw, pitch, roll = _bspline(self.angles, u).T
        forward = np.stack([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)], 1)
        T = np.tile(np.eye(4), (len(t), 1, 1))
        T[:, :3, :3] = look_rotation(forward, self.up, roll)
        T[:, :3, 3] = p
        if self.shake is not None:
            T = T @ self.shake(t)
        return T


def random_room_trajectory(
    rng: np.random.Generator,
    region: tuple[np.ndarray, np.ndarray],
    t_start: float,
    t_end: float,
    motion: MotionConfig,
    up: np.ndarray = np.array([0.0, 0.0, 1.0]),
) -> SplineTrajectory:
    """A hand-held scan of a room from the box ``region`` (lo, hi), for times ``[t_start, t_end]``.

    The operator walks around the middle of the room while panning the camera over the walls,
    the way rooms are scanned: waypoints ``motion.waypoint_interval`` seconds apart go round the
    region's centre at ``turn_rate_deg`` per second (direction random per path) at a random
    fraction ``motion.radius`` of the region's half extents, and the camera looks outwards with
    ``yaw_jitter_deg`` of jitter. Every path thus sees the room from the same ring of places
    with view directions tied to them: different paths (train vs. test) overlap in what they see
    without repeating each other, so relocalization is learnable from the training paths. Pitch
    and roll jitter around their means; a tremor (:class:`HandShake`) is added on top.
    """
    lo, hi = np.asarray(region[0], np.float64), np.asarray(region[1], np.float64)
    centre, half = (lo + hi) / 2, (hi - lo) / 2
    dt = motion.waypoint_interval
    K = int(math.ceil((t_end - t_start) / dt)) + 4
    t_ctrl = t_start + (np.arange(K) - 1.5) * dt  # time at which the curve is closest to control point k
    direction = 1.0 if rng.random() < 0.5 else -1.0
    phase = rng.uniform(0, 2 * np.pi) + direction * math.radians(motion.turn_rate_deg) * t_ctrl + rng.normal(0, 0.15, K)
    r = rng.uniform(motion.radius[0], motion.radius[1], K)
    pos = np.stack(
        [centre[0] + r * half[0] * np.cos(phase), centre[1] + r * half[1] * np.sin(phase), rng.uniform(lo[2], hi[2], K)], 1
    )
    yaw = phase + rng.normal(0, math.radians(motion.yaw_jitter_deg), K)
    pitch = np.clip(rng.normal(math.radians(motion.pitch_mean_deg), math.radians(motion.pitch_std_deg), K), math.radians(-55), math.radians(35))
    roll = rng.normal(0, math.radians(motion.roll_std_deg), K)
    shake = None
    if motion.shake_translation > 0 or motion.shake_rotation_deg > 0:
        shake = HandShake.random(rng, motion.shake_translation, motion.shake_rotation_deg, tuple(motion.shake_frequency))
    return SplineTrajectory(pos, np.stack([yaw, pitch, roll], 1), dt, t_start - dt * 0.5, np.asarray(up, np.float64), shake)


class PoseListTrajectory:
    """Poses sampled at ``fps`` (pose ``i`` at ``t = i / fps``), interpolated in between.

    Positions are interpolated linearly, rotations by quaternion slerp; times outside the list
    are clamped to its ends.
    """

    def __init__(self, poses: np.ndarray, fps: float):
        self.T = np.asarray(poses, np.float64)
        self.fps = float(fps)
        q = matrix_to_pose(torch.from_numpy(self.T)).numpy()[:, 3:]
        # make consecutive quaternions agree in sign so slerp takes the short way
        for i in range(1, len(q)):
            if np.dot(q[i], q[i - 1]) < 0:
                q[i] = -q[i]
        self.q = q

    def poses(self, t: np.ndarray) -> np.ndarray:
        x = np.clip(np.asarray(t, np.float64).reshape(-1) * self.fps, 0, len(self.T) - 1)
        if len(self.T) == 1:
            return np.repeat(self.T, len(x), 0)
        x = np.where(np.abs(x - np.rint(x)) < 1e-9, np.rint(x), x)  # on a sample up to rounding
        i = np.minimum(np.floor(x).astype(np.int64), len(self.T) - 2)
        a = (x - i)[:, None]
        p = (1 - a) * self.T[i, :3, 3] + a * self.T[i + 1, :3, 3]
        q0, q1 = self.q[i], self.q[i + 1]
        dot = np.clip((q0 * q1).sum(1, keepdims=True), -1.0, 1.0)
        theta = np.arccos(dot)
        small = theta < 1e-6
        s0 = np.where(small, 1 - a, np.sin((1 - a) * theta) / np.where(small, 1, np.sin(theta)))
        s1 = np.where(small, a, np.sin(a * theta) / np.where(small, 1, np.sin(theta)))
        q = s0 * q0 + s1 * q1
        exact = a[:, 0] == 0  # on a sample: return it bit for bit
        out = pose_to_matrix(torch.from_numpy(np.concatenate([p, q], 1))).numpy()
        out[exact] = self.T[i[exact]]
        return out


def load_trajectory(path: str | Path) -> np.ndarray:
    """Read a trajectory file: one camera-to-world 4x4 matrix per line, 16 numbers, row-major.

    Blank lines and ``#`` comments are skipped. Raises ``FileNotFoundError`` / ``ValueError``
    naming the file and line for a missing file, a line that is not 16 numbers or a matrix that
    is not a rigid transform.
    """
    path = Path(path).expanduser()
    if not path.is_file():
        raise FileNotFoundError(f"trajectory file {path} does not exist (expected one row-major 4x4 camera-to-world matrix per line)")
    rows = []
    with open(path, encoding="utf-8", errors="replace") as fh:
        for lineno, line in enumerate(fh, 1):
            text = line.split("#", 1)[0].strip()
            if not text:
                continue
            tokens = text.replace(",", " ").split()
            if len(tokens) != 16:
                raise ValueError(
                    f"trajectory file {path}, line {lineno}: expected 16 numbers (a row-major 4x4 camera-to-world matrix), "
                    f"got {len(tokens)}"
                )
            try:
                M = np.array([float(v) for v in tokens], np.float64).reshape(4, 4)
            except ValueError:
                raise ValueError(f"trajectory file {path}, line {lineno}: expected 16 numbers, got {text[:80]!r}") from None
            reason = check_rigid(torch.from_numpy(M))
            if reason is not None:
                raise ValueError(f"trajectory file {path}, line {lineno}: not a rigid camera-to-world transform: {reason}")
            rows.append(M)
    if not rows:
        raise ValueError(f"trajectory file {path} contains no poses (expected one 4x4 matrix of 16 numbers per line)")
    T = np.stack(rows)
    # re-orthonormalise the rotations (text files carry ~1e-9 rounding) so interpolation stays exact
    U, _, Vt = np.linalg.svd(T[:, :3, :3])
    T[:, :3, :3] = U @ Vt
    return T
