"""Tiny fake datasets in the real on-disk layouts, for tests.

Everything is deterministic (seeded). Images are small (64x48 by default) but textured; depth is
random-but-valid millimetres (7-Scenes) or 1/5000 m units (TUM) with some invalid pixels stored as
both ``0`` and ``65535``; poses are random rigid camera-to-world transforms.

Writers (each returns the dataset folder it wrote):

- :func:`write_seven_scenes`: a 7-Scenes scene (``seq-XX/`` folders, split files, optional
  ``ValSplit.txt`` / ``camera-intrinsics.txt`` / ``condition.txt`` / INF poses)
- :func:`write_flat_seven_scenes`: a tsdf-fusion style flat folder of frames
- :func:`write_tum`: a TUM RGB-D sequence with chosen timestamps
- :func:`write_posenet_txt`: a PoseNet/Cambridge scene with ``dataset_train.txt`` / ``dataset_test.txt``

Building blocks for hand-made bad inputs: :func:`fake_color`, :func:`fake_depth`,
:func:`random_pose`, :func:`quat_to_matrix`, :func:`write_color`, :func:`write_depth_png`,
:func:`write_pose_txt`, :func:`write_intrinsics_txt`, :func:`truncate_file`.
"""

from __future__ import annotations

import zlib
from pathlib import Path

import numpy as np
from PIL import Image

__all__ = [
    "DEFAULT_SIZE",
    "seven_scenes_K",
    "fake_color",
    "fake_depth",
    "random_quaternion",
    "quat_to_matrix",
    "random_pose",
    "write_color",
    "write_depth_png",
    "write_pose_txt",
    "write_intrinsics_txt",
    "truncate_file",
    "write_seven_scenes",
    "write_flat_seven_scenes",
    "write_tum",
    "tum_default_times",
    "write_posenet_txt",
]

DEFAULT_SIZE = (64, 48)  # (W, H)


def _rng(*key) -> np.random.Generator:
    return np.random.default_rng(zlib.crc32(repr(key).encode()))


def seven_scenes_K(size: tuple[int, int] = DEFAULT_SIZE) -> np.ndarray:
    """The 7-Scenes depth K (f=585, c=(320, 240) at 640x480) scaled to ``size = (W, H)`` (pixel centres on the
    half-pixel grid: ``c' = (c + 0.5)·s − 0.5``)."""
    sx, sy = size[0] / 640, size[1] / 480
    return np.array([[585 * sx, 0, 320.5 * sx - 0.5], [0, 585 * sy, 240.5 * sy - 0.5], [0, 0, 1]], dtype=np.float64)


# ------------------------------------------------------------------------------- content


def fake_color(size: tuple[int, int] = DEFAULT_SIZE, seed=0) -> np.ndarray:
    """A textured uint8 ``(H, W, 3)`` image: gradients, a checkerboard and noise."""
    W, H = size
    rng = _rng("color", seed)
    y, x = np.mgrid[0:H, 0:W].astype(np.float64)
    phase = rng.uniform(0, 2 * np.pi, 3)
    checker = ((x // 8 + y // 8) % 2) * 60
    chans = [
        110 + 60 * np.sin(x / (3 + c) + phase[c]) * np.cos(y / (4 + c)) + checker + rng.normal(0, 12, (H, W))
        for c in range(3)
    ]
    return np.clip(np.stack(chans, -1), 0, 255).astype(np.uint8)


def fake_depth(
    size: tuple[int, int] = DEFAULT_SIZE,
    seed=0,
    lo: int = 500,
    hi: int = 4000,
    invalid_zero: float = 0.06,
    invalid_max: float = 0.04,
) -> np.ndarray:
    """uint16 ``(H, W)`` depth in [lo, hi] with about ``invalid_zero`` 0s and ``invalid_max`` 65535s.

    At least one pixel of each invalid kind is always present (when the fractions are > 0).
    """
    W, H = size
    rng = _rng("depth", seed)
    y, x = np.mgrid[0:H, 0:W].astype(np.float64)
    base = lo + (hi - lo) * (0.5 + 0.3 * np.sin(x / 7.0 + rng.uniform(0, 6.3)) * np.cos(y / 5.0))
    d = np.clip(base + rng.normal(0, 40, (H, W)), lo, hi).astype(np.uint16)
    u = rng.uniform(size=(H, W))
    if invalid_zero > 0:
        d[u < invalid_zero] = 0
        d[0, 0] = 0
    if invalid_max > 0:
        d[u > 1 - invalid_max] = 65535
        d[-1, -1] = 65535
    return d


def random_quaternion(rng: np.random.Generator) -> np.ndarray:
    """A random unit quaternion (w, x, y, z); may have w < 0."""
    q = rng.normal(size=4)
    return q / np.linalg.norm(q)


def quat_to_matrix(q) -> np.ndarray:
    """Rotation matrix of a quaternion (w, x, y, z) (normalised first)."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def random_pose(seed=0) -> np.ndarray:
    """A random rigid 4x4 camera-to-world transform (translation within ±2 m)."""
    rng = _rng("pose", seed)
    T = np.eye(4)
    T[:3, :3] = quat_to_matrix(random_quaternion(rng))
    T[:3, 3] = rng.uniform(-2, 2, 3)
    return T


# -------------------------------------------------------------------------------- files


def write_color(path: Path | str, rgb: np.ndarray) -> Path:
    """Write a uint8 ``(H, W, 3)`` image; PNG or JPEG by the file suffix."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    im = Image.fromarray(np.asarray(rgb, dtype=np.uint8))
    if path.suffix.lower() in (".jpg", ".jpeg"):
        im.save(path, format="JPEG", quality=90)
    else:
        im.save(path, format="PNG")
    return path


def write_depth_png(path: Path | str, depth: np.ndarray) -> Path:
    """Write a uint16 ``(H, W)`` array as a 16-bit greyscale PNG."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.asarray(depth, dtype=np.uint16)).save(path, format="PNG")
    return path


def write_pose_txt(path: Path | str, T: np.ndarray) -> Path:
    """Write a 4x4 matrix the way 7-Scenes does (tab separated, CRLF line ends)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = ["\t".join(f"{v: .10e}" for v in row) + "\t" for row in np.asarray(T, dtype=np.float64)]
    path.write_bytes(("\r\n".join(lines) + "\r\n").encode())
    return path


def write_intrinsics_txt(path: Path | str, K: np.ndarray) -> Path:
    """Write a 3x3 K as tsdf-fusion's ``camera-intrinsics.txt``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join("\t".join(f"{v: .8e}" for v in row) + "\t" for row in np.asarray(K)) + "\n")
    return path


def truncate_file(path: Path | str, keep: float = 0.5) -> Path:
    """Cut a file to a fraction of its bytes (for truncated-image tests)."""
    path = Path(path)
    data = path.read_bytes()
    path.write_bytes(data[: max(1, int(len(data) * keep))])
    return path


def _write_frame(folder: Path, num: int, size, fmt: str, seed, pose: np.ndarray) -> None:
    stem = folder / f"frame-{num:06d}"
    write_color(f"{stem}.color.{fmt}", fake_color(size, seed))
    write_depth_png(f"{stem}.depth.png", fake_depth(size, seed))
    write_pose_txt(f"{stem}.pose.txt", pose)


# ------------------------------------------------------------------------------ datasets


def write_seven_scenes(
    root: Path | str,
    sequences: dict[str, int] | None = None,
    train: list[int] | None = (1,),
    test: list[int] | None = (2,),
    val: list[int] | None = None,
    size: tuple[int, int] = DEFAULT_SIZE,
    conditions: dict[str, str] | None = None,
    fmt: str = "png",
    scene: str = "chess",
    intrinsics: np.ndarray | None = None,
    inf_poses: dict[str, list[int]] | None = None,
    comments: bool = True,
    seed=0,
) -> Path:
    """Write a 7-Scenes scene folder ``root/scene`` and return it.

    ``sequences`` maps folder names to frame counts (default ``{"seq-01": 5, "seq-02": 3}``);
    ``train`` / ``test`` / ``val`` are sequence numbers written to ``TrainSplit.txt`` /
    ``TestSplit.txt`` / ``ValSplit.txt`` (``None``: no such file). ``conditions`` maps sequence
    folders to the word in their ``condition.txt``. ``intrinsics`` writes a scene-level
    ``camera-intrinsics.txt``. ``inf_poses`` maps sequence folders to frame numbers whose pose file
    is written with INF entries. ``comments`` puts ``#`` comments and blank lines in the split files.
    Frame ``i`` of sequence ``s`` gets pose :func:`random_pose` ``((seed, s, i))``.
    """
    sequences = {"seq-01": 5, "seq-02": 3} if sequences is None else sequences
    out = Path(root) / scene
    out.mkdir(parents=True, exist_ok=True)
    for seq, n in sequences.items():
        folder = out / seq
        folder.mkdir(parents=True, exist_ok=True)
        bad = set((inf_poses or {}).get(seq, ()))
        for i in range(n):
            T = random_pose((seed, seq, i))
            if i in bad:
                T = np.full((4, 4), np.inf)
                T[3] = [0, 0, 0, 1]
            _write_frame(folder, i, size, fmt, (seed, seq, i), T)
        if conditions and seq in conditions:
            (folder / "condition.txt").write_text(conditions[seq] + "\n")
    for name, nums in (("TrainSplit.txt", train), ("TestSplit.txt", test), ("ValSplit.txt", val)):
        if nums is None:
            continue
        lines = ["# fake split file", ""] if comments else []
        lines += [f"sequence{n}" for n in nums]
        if comments:
            lines += ["", "   # trailing comment"]
        (out / name).write_text("\r\n".join(lines) + "\r\n")
    if intrinsics is not None:
        write_intrinsics_txt(out / "camera-intrinsics.txt", intrinsics)
    return out


def write_flat_seven_scenes(
    root: Path | str,
    n: int = 5,
    start: int = 150,
    size: tuple[int, int] = DEFAULT_SIZE,
    fmt: str = "png",
    name: str = "7scenes-flat-frames",
    intrinsics: np.ndarray | None | bool = None,
    seed=0,
) -> Path:
    """Write a tsdf-fusion style flat folder ``root/name`` of frames ``start .. start+n-1``.

    ``intrinsics``: the K written to ``camera-intrinsics.txt`` (default :func:`seven_scenes_K`
    at ``size``); ``False`` writes no intrinsics file.
    """
    out = Path(root) / name
    out.mkdir(parents=True, exist_ok=True)
    for i in range(start, start + n):
        _write_frame(out, i, size, fmt, (seed, name, i), random_pose((seed, name, i)))
    if intrinsics is not False:
        write_intrinsics_txt(out / "camera-intrinsics.txt", seven_scenes_K(size) if intrinsics is None else intrinsics)
    return out


def tum_default_times(n: int = 6, t0: float = 1305031102.175304) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Default ``(rgb, depth, groundtruth)`` timestamps: 30 Hz colour, depth a few ms off, 100 Hz poses."""
    rgb = t0 + np.arange(n) / 30.0
    depth = rgb + 0.004 * np.cos(np.arange(n))
    gt = np.arange(t0 - 0.05, rgb[-1] + 0.05, 0.01)
    return rgb, depth, gt


def write_tum(
    root: Path | str,
    name: str = "rgbd_dataset_freiburg1_xyz",
    rgb_times=None,
    depth_times=None,
    gt_times=None,
    n: int = 6,
    size: tuple[int, int] = DEFAULT_SIZE,
    seed=0,
) -> Path:
    """Write a TUM RGB-D sequence folder ``root/name`` and return it.

    Timestamps default to :func:`tum_default_times` ``(n)``. Colour ``rgb/<t>.png``, depth
    ``depth/<t>.png`` (uint16, 5000 units per metre, with 0 and 65535 invalid pixels),
    ``groundtruth.txt`` lines ``t tx ty tz qx qy qz qw`` (random poses; about half of them are
    written with ``qw < 0`` to exercise the hemisphere flip). The three list files start with TUM's
    three ``#`` comment lines.
    """
    d_rgb, d_depth, d_gt = tum_default_times(n)
    rgb_times = d_rgb if rgb_times is None else np.asarray(rgb_times, dtype=np.float64)
    depth_times = d_depth if depth_times is None else np.asarray(depth_times, dtype=np.float64)
    gt_times = d_gt if gt_times is None else np.asarray(gt_times, dtype=np.float64)
    out = Path(root) / name
    (out / "rgb").mkdir(parents=True, exist_ok=True)
    (out / "depth").mkdir(parents=True, exist_ok=True)

    rgb_lines = ["# color images", f"# file: '{name}.bag'", "# timestamp filename"]
    for i, t in enumerate(rgb_times):
        rel = f"rgb/{t:.6f}.png"
        write_color(out / rel, fake_color(size, (seed, "rgb", i)))
        rgb_lines.append(f"{t:.6f} {rel}")
    depth_lines = ["# depth maps", f"# file: '{name}.bag'", "# timestamp filename"]
    for i, t in enumerate(depth_times):
        rel = f"depth/{t:.6f}.png"
        write_depth_png(out / rel, fake_depth(size, (seed, "depth", i), lo=2500, hi=20000))
        depth_lines.append(f"{t:.6f} {rel}")
    gt_lines = ["# ground truth trajectory", f"# file: '{name}.bag'", "# timestamp tx ty tz qx qy qz qw"]
    rng = _rng("tum-gt", seed)
    for t in gt_times:
        q = random_quaternion(rng)  # w, x, y, z, either sign
        p = rng.uniform(-2, 2, 3)
        gt_lines.append(f"{t:.4f} {p[0]:.4f} {p[1]:.4f} {p[2]:.4f} {q[1]:.4f} {q[2]:.4f} {q[3]:.4f} {q[0]:.4f}")
    (out / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (out / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    (out / "groundtruth.txt").write_text("\n".join(gt_lines) + "\n")
    return out


def write_posenet_txt(
    root: Path | str,
    name: str = "ShopFacade",
    train: dict[str, int] | None = None,
    test: dict[str, int] | None = None,
    size: tuple[int, int] = DEFAULT_SIZE,
    fmt: str = "png",
    seed=0,
) -> Path:
    """Write a PoseNet/Cambridge scene ``root/name`` with ``dataset_train.txt`` / ``dataset_test.txt``.

    ``train`` / ``test`` map sequence folders to image counts (defaults ``{"seq1": 4}`` and
    ``{"seq2": 2}``; ``{}`` writes a file that lists no images). Each line
    is ``seqN/frameXXXXX.png x y z w p q r`` with ``(x, y, z)`` the camera centre and ``(w, p, q, r)``
    the world-to-camera rotation, i.e. the conjugate of the camera-to-world quaternion of
    :func:`random_pose` ``((seed, seq, i))``.
    """
    train = {"seq1": 4} if train is None else train
    test = {"seq2": 2} if test is None else test
    out = Path(root) / name
    out.mkdir(parents=True, exist_ok=True)
    for split, seqs in (("train", train), ("test", test)):
        lines = [
            "Visual Landmark Dataset V1",
            "ImageFile, Camera Position [X Y Z W P Q R]",
            "",
        ]
        for seq, n in seqs.items():
            for i in range(1, n + 1):
                rel = f"{seq}/frame{i:05d}.{fmt}"
                write_color(out / rel, fake_color(size, (seed, seq, i)))
                T = random_pose((seed, seq, i))
                q_wc = _matrix_to_quat(T[:3, :3].T)  # world-to-camera rotation
                c = T[:3, 3]
                lines.append(f"{rel} {c[0]:.6f} {c[1]:.6f} {c[2]:.6f} {q_wc[0]:.6f} {q_wc[1]:.6f} {q_wc[2]:.6f} {q_wc[3]:.6f}")
        (out / f"dataset_{split}.txt").write_text("\n".join(lines) + "\n")
    return out


def _matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """Quaternion (w, x, y, z) of a rotation matrix (Shepperd's method), sign arbitrary."""
    tr = np.trace(R)
    if tr > 0:
        s = 2 * np.sqrt(1 + tr)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2 * np.sqrt(1 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] > R[2, 2]:
        s = 2 * np.sqrt(1 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = 2 * np.sqrt(1 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    q = np.asarray(q)
    return q / np.linalg.norm(q)
