import math

import pytest
import torch

from reloc.common.geometry import (
    canonical_quaternion,
    check_rigid,
    matrix_to_pose,
    mean_pose,
    pose_errors,
    pose_to_matrix,
    rotate_camera,
    rotation_between,
)


def rot_z(deg: float) -> torch.Tensor:
    a = math.radians(deg)
    return torch.tensor(
        [[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64
    )


def test_pose_errors_hand_computed(device, dtype):
    # identity vs (3, 4, 0) m and a 90 deg turn about z: q = (cos45, 0, 0, sin45)
    gt = torch.tensor([[0.0, 0, 0, 1, 0, 0, 0], [1.0, 1, 1, 1, 0, 0, 0]], device=device, dtype=dtype)
    s = math.sqrt(0.5)
    pred = torch.tensor([[3.0, 4, 0, s, 0, 0, s], [1.0, 1, 2, 1, 0, 0, 0]], device=device, dtype=dtype)
    pos, ang = pose_errors(pred, gt)
    assert pos.tolist() == pytest.approx([5.0, 1.0])
    assert ang.tolist() == pytest.approx([90.0, 0.0], abs=1e-4)


def test_pose_errors_sign_and_scale_invariant(device, dtype):
    gt = torch.tensor([[0.0, 0, 0, 0.9, 0.1, -0.3, 0.2]], device=device, dtype=dtype)
    # -q, scaled by 3, is the same rotation
    pred = torch.cat([gt[:, :3], -3.0 * gt[:, 3:]], dim=1)
    pos, ang = pose_errors(pred, gt)
    assert pos.item() == 0.0
    assert ang.item() == pytest.approx(0.0, abs=1e-4)


def test_orientation_error_has_factor_two():
    # 10 degrees about x: q = (cos 5, sin 5, 0, 0) -> error must be 10, not 5
    a = math.radians(5)
    pred = torch.tensor([[0.0, 0, 0, math.cos(a), math.sin(a), 0, 0]], dtype=torch.float64)
    gt = torch.tensor([[0.0, 0, 0, 1, 0, 0, 0]], dtype=torch.float64)
    assert pose_errors(pred, gt)[1].item() == pytest.approx(10.0, abs=1e-6)


def test_matrix_roundtrip_and_hemisphere():
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3] = rot_z(200.0)  # a rotation whose kornia quaternion may have w < 0
    T[:3, 3] = torch.tensor([1.0, -2.0, 0.5])
    p = matrix_to_pose(T)
    assert p.shape == (7,)
    assert p[3] >= 0
    assert torch.allclose(pose_to_matrix(p), T, atol=1e-9)
    # 90 deg about z, by hand
    T2 = torch.eye(4, dtype=torch.float64)
    T2[:3, :3] = rot_z(90.0)
    s = math.sqrt(0.5)
    assert torch.allclose(matrix_to_pose(T2), torch.tensor([0, 0, 0, s, 0, 0, s], dtype=torch.float64), atol=1e-9)


def test_batched_conversions():
    Ts = torch.eye(4, dtype=torch.float64).repeat(5, 1, 1)
    for i in range(5):
        Ts[i, :3, :3] = rot_z(40.0 * i)
        Ts[i, :3, 3] = i
    assert matrix_to_pose(Ts).shape == (5, 7)
    assert torch.allclose(pose_to_matrix(matrix_to_pose(Ts)), Ts, atol=1e-9)


def test_canonical_quaternion(device, dtype):
    q = torch.tensor([[-2.0, 0, 0, 0], [0.0, 0, 3, 4]], device=device, dtype=dtype)
    assert torch.allclose(canonical_quaternion(q), torch.tensor([[1.0, 0, 0, 0], [0.0, 0, 0.6, 0.8]], device=device,
                                                                dtype=dtype))


def test_mean_pose_sign_aligned(device, dtype):
    # the same rotation given as q and -q must average to q, not cancel out
    s = math.sqrt(0.5)
    q = torch.tensor([s, 0, 0, s], device=device, dtype=dtype)
    samples = torch.stack(
        [
            torch.cat([torch.tensor([1.0, 0, 0], device=device, dtype=dtype), q]),
            torch.cat([torch.tensor([3.0, 0, 0], device=device, dtype=dtype), -q]),
        ]
    )
    mean, pos_std, ang_std = mean_pose(samples)
    assert torch.allclose(mean, torch.tensor([2.0, 0, 0, s, 0, 0, s], device=device, dtype=dtype), atol=1e-6)
    assert pos_std.item() == pytest.approx(1.0)
    assert ang_std.item() == pytest.approx(0.0, abs=1e-3)


def test_mean_pose_of_two_rotations_is_midway():
    # rotations of +10 and -10 deg about z average to identity with 10 deg angular spread
    a = math.radians(5)
    samples = torch.tensor(
        [[0, 0, 0, math.cos(a), 0, 0, math.sin(a)], [0, 0, 0, -math.cos(a), 0, 0, math.sin(a)]], dtype=torch.float64
    )
    # second sample is -(cos a, 0, 0, -sin a): rotation of -10 deg, written on the other hemisphere
    mean, _, ang_std = mean_pose(samples.unsqueeze(0))
    assert torch.allclose(mean[0], torch.tensor([0, 0, 0, 1, 0, 0, 0], dtype=torch.float64), atol=1e-9)
    assert ang_std.item() == pytest.approx(10.0, abs=1e-6)


def test_check_rigid():
    assert check_rigid(torch.eye(4)) is None
    bad = torch.eye(4)
    bad[0, 0] = 2.0
    assert "orthonormal" in check_rigid(bad)
    refl = torch.eye(4)
    refl[2, 2] = -1
    assert "determinant" in check_rigid(refl)
    inf = torch.eye(4)
    inf[0, 3] = float("inf")
    assert "INF" in check_rigid(inf)
    row = torch.eye(4)
    row[3, 0] = 1
    assert "last row" in check_rigid(row)


def test_shape_errors():
    with pytest.raises(ValueError, match=r"\(\.\.\., 7\)"):
        pose_errors(torch.zeros(3, 6), torch.zeros(3, 6))
    with pytest.raises(ValueError, match="differ"):
        pose_errors(torch.zeros(3, 7), torch.zeros(2, 7))


def test_rotation_between_turns_one_direction_into_the_other():
    a = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [1.0, 2.0, 3.0]], dtype=torch.float64)
    b = torch.tensor([[math.sin(0.1), 0.0, math.cos(0.1)], [0.0, 0.0, 2.0], [-3.0, 1.0, 0.5]], dtype=torch.float64)
    R = rotation_between(a, b)
    torch.testing.assert_close(R @ R.transpose(1, 2), torch.eye(3, dtype=torch.float64).expand(3, 3, 3))
    torch.testing.assert_close(torch.linalg.det(R), torch.ones(3, dtype=torch.float64))
    torch.testing.assert_close((R @ (a / a.norm(dim=1, keepdim=True)).unsqueeze(-1)).squeeze(-1),
                               b / b.norm(dim=1, keepdim=True))
    # a yaw of 0.1 rad about the camera's y axis (x right, y down, z forward), and no turn for equal directions
    c, s = math.cos(0.1), math.sin(0.1)
    torch.testing.assert_close(R[0], torch.tensor([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=torch.float64))
    torch.testing.assert_close(R[1], torch.eye(3, dtype=torch.float64))


def test_rotate_camera_turns_in_the_cameras_own_axes():
    """A camera looking along world +x (R_wc = rot_z(90) · [camera z → world x]) turned by a yaw of 30°: its
    optical axis (third column of R_wc) turns in the world, its position stays."""
    look_x = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]], dtype=torch.float64)  # z→x, x→-y, y→-z
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3], T[:3, 3] = look_x, torch.tensor([1.0, 2.0, 3.0])
    c, s = math.cos(math.radians(30)), math.sin(math.radians(30))
    yaw = torch.tensor([[[c, 0, s], [0, 1, 0], [-s, 0, c]]], dtype=torch.float64)
    out = pose_to_matrix(rotate_camera(matrix_to_pose(T[None]), yaw))[0]
    torch.testing.assert_close(out[:3, 3], torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64))
    # turning right (camera +x is world -y) moves the optical axis from +x towards -y
    torch.testing.assert_close(out[:3, 2], torch.tensor([c, -s, 0.0], dtype=torch.float64))
