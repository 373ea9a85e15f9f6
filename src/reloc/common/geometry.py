"""Pose conventions, used everywhere in reloc.

A pose is a ``(..., 7)`` tensor ``(x, y, z, qw, qx, qy, qz)``: camera-to-world, metres,
unit quaternion on the hemisphere ``qw >= 0``. Camera axes follow OpenCV / 7-Scenes
(x right, y down, z forward). Rotation conversions are Kornia's.
"""

from __future__ import annotations

import math

import torch
from kornia.geometry.conversions import (
    axis_angle_to_rotation_matrix,
    quaternion_to_rotation_matrix,
    rotation_matrix_to_quaternion,
)

__all__ = [
    "canonical_quaternion",
    "normalize_pose",
    "matrix_to_pose",
    "pose_to_matrix",
    "pose_errors",
    "rotate_camera",
    "rotation_between",
    "mean_pose",
    "check_rigid",
]


def canonical_quaternion(q: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    """Normalise ``(..., 4)`` quaternions (w, x, y, z) and put them on the ``w >= 0`` hemisphere."""
    if q.shape[-1] != 4:
        raise ValueError(f"expected quaternions of shape (..., 4), got {tuple(q.shape)}")
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(eps)
    sign = torch.where(q[..., :1] < 0, -torch.ones_like(q[..., :1]), torch.ones_like(q[..., :1]))
    return q * sign


def normalize_pose(pose: torch.Tensor) -> torch.Tensor:
    """Return ``pose`` (..., 7) with its quaternion normalised onto ``qw >= 0``."""
    _check_pose(pose, "pose")
    return torch.cat([pose[..., :3], canonical_quaternion(pose[..., 3:])], dim=-1)


def matrix_to_pose(T: torch.Tensor) -> torch.Tensor:
    """``(..., 4, 4)`` camera-to-world matrices to ``(..., 7)`` pose vectors."""
    if T.shape[-2:] != (4, 4):
        raise ValueError(f"expected (..., 4, 4) matrices, got {tuple(T.shape)}")
    batch = T.shape[:-2]
    T = T.reshape(-1, 4, 4)
    q = rotation_matrix_to_quaternion(T[:, :3, :3].contiguous())
    pose = torch.cat([T[:, :3, 3], canonical_quaternion(q)], dim=-1)
    return pose.reshape(*batch, 7)


def pose_to_matrix(pose: torch.Tensor) -> torch.Tensor:
    """``(..., 7)`` pose vectors to ``(..., 4, 4)`` camera-to-world matrices."""
    _check_pose(pose, "pose")
    batch = pose.shape[:-1]
    pose = pose.reshape(-1, 7)
    R = quaternion_to_rotation_matrix(canonical_quaternion(pose[:, 3:]))
    T = torch.zeros(pose.shape[0], 4, 4, dtype=pose.dtype, device=pose.device)
    T[:, :3, :3] = R
    T[:, :3, 3] = pose[:, :3]
    T[:, 3, 3] = 1
    return T.reshape(*batch, 4, 4)


def rotation_between(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``(N, 3, 3)``: the smallest rotation that turns direction ``a`` into direction ``b`` (each ``(N, 3)``)."""
    a = a / a.norm(dim=-1, keepdim=True)
    b = b / b.norm(dim=-1, keepdim=True)
    axis = torch.linalg.cross(a, b, dim=-1)
    s = axis.norm(dim=-1, keepdim=True)
    angle = torch.atan2(s, (a * b).sum(-1, keepdim=True))
    return axis_angle_to_rotation_matrix(axis / s.clamp_min(1e-12) * angle)


def rotate_camera(pose: torch.Tensor, R: torch.Tensor) -> torch.Tensor:
    """The ``(N, 7)`` poses of cameras turned by ``R`` ``(N, 3, 3)`` about their centres, in their own axes
    (camera-to-world rotation ``R_wc · R``; the position stays)."""
    T = pose_to_matrix(pose)
    T[:, :3, :3] = T[:, :3, :3] @ R.to(T)
    return matrix_to_pose(T)


def pose_errors(pred: torch.Tensor, gt: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Position error in metres and orientation error in degrees, each ``(N,)``.

    ``pred`` and ``gt`` are ``(N, 7)``. The orientation error is ``2·acos(|<q̂, q>|)`` after
    normalising both quaternions, so q and -q count as the same rotation.
    """
    _check_pose(pred, "pred")
    _check_pose(gt, "gt")
    if pred.shape != gt.shape:
        raise ValueError(f"pred {tuple(pred.shape)} and gt {tuple(gt.shape)} differ in shape")
    pos = (pred[..., :3] - gt[..., :3]).norm(dim=-1)
    q1 = canonical_quaternion(pred[..., 3:])
    q2 = canonical_quaternion(gt[..., 3:])
    return pos, _angle_between(q1, q2)


def _angle_between(q1: torch.Tensor, q2: torch.Tensor) -> torch.Tensor:
    """``2·acos(|<q1, q2>|)`` in degrees for unit quaternions, computed stably.

    The relative rotation ``conj(q1)·q2`` has scalar part ``<q1, q2>``; taking the angle as
    ``2·atan2(|vec|, |w|)`` gives the same value as ``2·acos(|w|)`` without acos's loss of
    precision near 0° (float32 acos alone is off by ~0.04° for identical rotations).
    """
    w1, v1 = q1[..., :1], q1[..., 1:]
    w2, v2 = q2[..., :1], q2[..., 1:]
    w = (q1 * q2).sum(dim=-1)
    vec = w1 * v2 - w2 * v1 - torch.linalg.cross(v1, v2, dim=-1)
    return torch.rad2deg(2.0 * torch.atan2(vec.norm(dim=-1), w.abs()))


def mean_pose(poses: torch.Tensor, dim: int = -2) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Mean of several poses along ``dim`` (default: ``(..., S, 7)`` → ``(..., 7)``).

    Positions are averaged arithmetically. Quaternions are averaged after aligning every
    sample's sign with the first sample's (q and -q are the same rotation, so a plain mean
    of mixed signs would cancel out), then renormalised.

    Returns ``(mean, position_std_m, angular_std_deg)``: the mean pose, the RMS distance of the
    sampled positions from their mean, and the RMS angle of the sampled rotations from the mean
    rotation, the per-frame uncertainty of Bayesian sampling.
    """
    poses = poses.movedim(dim, -2)
    _check_pose(poses, "poses")
    t = poses[..., :3]
    q = canonical_quaternion(poses[..., 3:])
    ref = q[..., :1, :]
    sign = torch.where((q * ref).sum(-1, keepdim=True) < 0, -1.0, 1.0).to(q.dtype)
    q_mean = canonical_quaternion((q * sign).mean(dim=-2))
    t_mean = t.mean(dim=-2)
    mean = torch.cat([t_mean, q_mean], dim=-1)
    pos_std = ((t - t_mean.unsqueeze(-2)) ** 2).sum(-1).mean(-1).sqrt()
    ang_std = _angle_between(q, q_mean.unsqueeze(-2).expand_as(q)).pow(2).mean(-1).sqrt()
    return mean, pos_std, ang_std


def check_rigid(T: torch.Tensor, tol: float = 1e-3) -> str | None:
    """Return ``None`` if ``T`` (4, 4) is a finite rigid transform, else a reason string."""
    if T.shape != (4, 4):
        return f"expected a 4x4 matrix, got shape {tuple(T.shape)}"
    if not torch.isfinite(T).all():
        return "matrix contains INF or NaN"
    T = T.double()
    R = T[:3, :3]
    if (T[3] - torch.tensor([0, 0, 0, 1], dtype=T.dtype)).abs().max() > tol:
        return f"last row is {T[3].tolist()}, expected [0, 0, 0, 1]"
    ortho = (R @ R.T - torch.eye(3, dtype=T.dtype)).abs().max().item()
    if ortho > max(tol, 10 * tol * math.sqrt(3)):
        return f"rotation block is not orthonormal (max |R·Rᵀ - I| = {ortho:.3g})"
    det = torch.linalg.det(R).item()
    if abs(det - 1) > 10 * tol:
        return f"rotation block has determinant {det:.4f}, expected +1"
    return None


def _check_pose(p: torch.Tensor, name: str) -> None:
    if not isinstance(p, torch.Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor, got {type(p).__name__}")
    if p.shape[-1] != 7:
        raise ValueError(f"{name}: expected poses of shape (..., 7) = (x, y, z, qw, qx, qy, qz), got {tuple(p.shape)}")
