"""Analytic RGB-D scenes for the refinement tests: depth images ray-cast in an axis-aligned box room with boxes in it,
written as 16-bit PNGs with their poses as :class:`reloc.data.schema.Frame` records."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from PIL import Image

from reloc.data.schema import Frame

W, H, F = 160, 120, 120.0
K = np.array([[F, 0.0, (W - 1) / 2], [0.0, F, (H - 1) / 2], [0.0, 0.0, 1.0]])
ROOM = (np.zeros(3), np.array([4.0, 3.0, 2.5]))
#: boxes (lo, hi) that break the room's symmetries: furniture on the floor and against the walls
BOXES = [(np.array([0.5, 0.4, 0.0]), np.array([1.3, 1.0, 0.8])), (np.array([2.8, 2.0, 0.0]), np.array([3.6, 2.9, 1.6])),
         (np.array([1.8, 0.0, 0.9]), np.array([2.4, 0.3, 1.5])), (np.array([3.5, 0.2, 0.0]), np.array([4.0, 0.9, 1.1])),
         (np.array([0.0, 1.9, 0.6]), np.array([0.4, 2.6, 1.9])), (np.array([2.6, 1.2, 0.0]), np.array([2.9, 1.5, 0.5])),
         (np.array([1.0, 2.7, 0.0]), np.array([1.8, 3.0, 2.0])), (np.array([3.7, 1.4, 1.2]), np.array([4.0, 2.0, 1.8]))]


def rotation(yaw_deg: float, pitch_deg: float = 0.0, roll_deg: float = 0.0) -> np.ndarray:
    """Camera-to-world rotation of a camera looking along +x rotated by yaw about the world's up axis (+z); camera
    axes x right, y down, z forward."""
    base = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]).T  # columns: cam x, y, z in world
    def rz(a):
        c, s = math.cos(a), math.sin(a)
        return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    def rx(a):  # about the camera's x axis
        c, s = math.cos(a), math.sin(a)
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    def rzc(a):
        c, s = math.cos(a), math.sin(a)
        return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    return rz(math.radians(yaw_deg)) @ base @ rx(math.radians(pitch_deg)) @ rzc(math.radians(roll_deg))


def matrix(position, R) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, position
    return T


def pose_of(T: np.ndarray) -> np.ndarray:
    import torch

    from reloc.common.geometry import matrix_to_pose

    return matrix_to_pose(torch.from_numpy(T)).numpy()


def render_depth(T: np.ndarray, boxes=BOXES, room=ROOM) -> np.ndarray:
    """z-depth ``(H, W)`` metres of the camera ``T`` (camera-to-world) inside ``room`` with ``boxes``."""
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    rays = np.stack([(u - K[0, 2]) / F, (v - K[1, 2]) / F, np.ones_like(u, float)], -1).reshape(-1, 3)
    d = rays @ T[:3, :3].T
    o = T[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        lo, hi = room
        t_exit = np.min(np.where(d > 0, (hi - o) * inv, np.where(d < 0, (lo - o) * inv, np.inf)), axis=1)
        t = t_exit
        for blo, bhi in boxes:
            t1, t2 = (blo - o) * inv, (bhi - o) * inv
            tn, tf = np.max(np.minimum(t1, t2), axis=1), np.min(np.maximum(t1, t2), axis=1)
            hit = (tn <= tf) & (tn > 0)
            t = np.where(hit & (tn < t), tn, t)
    return t.reshape(H, W)  # rays have unit z in the camera frame: t is the z-depth


def write_frame(folder: Path, i: int, T: np.ndarray, scale: float = 5000.0, boxes=BOXES, room=ROOM,
                sequence: str = "seq-01") -> Frame:
    """A frame of the scene on disk: ``frame-i.depth.png`` (16-bit, ``scale`` units per metre) and a grey colour
    image of the depth's size; returns its Frame."""
    folder.mkdir(parents=True, exist_ok=True)
    depth = render_depth(T, boxes, room)
    raw = np.clip(np.round(depth * scale), 0, 65535).astype(np.uint16)
    dpath, cpath = folder / f"frame-{i:06d}.depth.png", folder / f"frame-{i:06d}.color.png"
    Image.fromarray(raw).save(dpath)
    Image.fromarray(np.full((H, W, 3), 128, np.uint8)).save(cpath)
    return Frame(color_path=cpath, depth_path=dpath, pose=pose_of(T), K=K.copy(), sequence=sequence,
                 depth_scale=scale)


def training_views(n: int = 24) -> list[np.ndarray]:
    """Cameras on a circle in the room's middle looking outwards all around."""
    out = []
    for j in range(n):
        a = 360.0 * j / n
        p = np.array([2.0, 1.5, 1.4]) + 0.5 * np.array([math.cos(math.radians(a)), math.sin(math.radians(a)), 0.0])
        out.append(matrix(p, rotation(a, pitch_deg=-15.0 if j % 2 else 5.0)))
    return out


def perturbed(T: np.ndarray, metres: float, degrees: float, rng: np.random.Generator) -> np.ndarray:
    """``T`` moved by ``metres`` in a random direction and turned by ``degrees`` about a random axis."""
    from scipy.spatial.transform import Rotation

    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    step = rng.normal(size=3)
    step /= np.linalg.norm(step)
    out = T.copy()
    out[:3, :3] = T[:3, :3] @ Rotation.from_rotvec(axis * math.radians(degrees)).as_matrix()
    out[:3, 3] = T[:3, 3] + metres * step
    return out


def write_room_scene(root: Path, test_yaws=(60, 150, 240, 330), scale: float = 1000.0) -> Path:
    """The furnished room as a 7-Scenes scene folder ``root/room``: ``seq-01`` the training views (TrainSplit),
    ``seq-02`` four test views from the room's middle (TestSplit), 16-bit depth in millimetres, textured colour
    (a per-pixel pattern of the depth, so ORB finds corners), ``camera-intrinsics.txt``."""
    out = Path(root) / "room"
    for seq, views in (("seq-01", training_views()),
                       ("seq-02", [matrix(np.array([1.9, 1.4, 1.3]), rotation(y, -10)) for y in test_yaws])):
        folder = out / seq
        folder.mkdir(parents=True, exist_ok=True)
        for i, T in enumerate(views):
            depth = render_depth(T)
            Image.fromarray(np.clip(np.round(depth * scale), 0, 65535).astype(np.uint16)).save(
                folder / f"frame-{i:06d}.depth.png")
            g = (127 + 120 * np.sin(depth * 40.0)).astype(np.uint8)
            Image.fromarray(np.stack([g, g, g], -1)).save(folder / f"frame-{i:06d}.color.png")
            (folder / f"frame-{i:06d}.pose.txt").write_text("\n".join(" ".join(f"{v:.9f}" for v in row) for row in T))
    (out / "TrainSplit.txt").write_text("sequence1\n")
    (out / "TestSplit.txt").write_text("sequence2\n")
    (out / "camera-intrinsics.txt").write_text("\n".join(" ".join(f"{v:.6f}" for v in row) for row in K))
    return out
