"""Panda kinematics against an independent reference: the published modified-DH table."""

import numpy as np
import pytest
import torch

from viik.robot import (
    JOINT_LOWER,
    JOINT_UPPER,
    PANDA,
    Pose,
    matrix_to_quaternion,
    pose_errors,
    quaternion_to_matrix,
)
from viik.robot.torch_kinematics import TorchKinematics

# Franka's published modified (Craig) DH parameters: a_{i-1}, d_i, alpha_{i-1}.
DH = [(0, 0.333, 0), (0, 0, -np.pi / 2), (0, 0.316, np.pi / 2), (0.0825, 0, np.pi / 2),
      (-0.0825, 0.384, -np.pi / 2), (0, 0, np.pi / 2), (0.088, 0, np.pi / 2)]
FLANGE_D = 0.107
TCP_OFFSET = 0.1034


def _mdh(a, d, alpha, theta):
    ca, sa, ct, st = np.cos(alpha), np.sin(alpha), np.cos(theta), np.sin(theta)
    return np.array([[ct, -st, 0, a], [st * ca, ct * ca, -sa, -sa * d], [st * sa, ct * sa, ca, ca * d], [0, 0, 0, 1]])


def reference_tcp(q):
    T = np.eye(4)
    for (a, d, alpha), theta in zip(DH, q):
        T = T @ _mdh(a, d, alpha, theta)
    T = T @ _mdh(0, FLANGE_D, 0, 0)
    hand = np.eye(4)
    c, s = np.cos(-np.pi / 4), np.sin(-np.pi / 4)
    hand[:2, :2] = [[c, -s], [s, c]]
    tcp = np.eye(4)
    tcp[2, 3] = TCP_OFFSET
    return T @ hand @ tcp


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_fk_matches_published_dh(dtype):
    q = PANDA.sample_configurations(200, 0)
    T = TorchKinematics(PANDA, dtype).tcp_transform(q).numpy()
    ref = np.stack([reference_tcp(qi) for qi in q])
    # pytorch-kinematics parses URDF origins in float32, so float64 FK is exact to ~1e-7.
    tol = 1e-5 if dtype == torch.float32 else 1e-6
    np.testing.assert_allclose(T, ref, atol=tol)


def test_zero_configuration_tcp():
    T = TorchKinematics(PANDA, torch.float64).tcp_transform(np.zeros(7)).numpy()[0]
    np.testing.assert_allclose(T[:3, 3], [0.088, 0, 0.333 + 0.316 + 0.384 - FLANGE_D - TCP_OFFSET], atol=1e-12)


def test_jacobian_matches_finite_differences():
    kin = TorchKinematics(PANDA, torch.float64)
    q = PANDA.sample_configurations(5, 1)
    J = kin.jacobian(q).numpy()
    h = 1e-6
    for n in range(len(q)):
        T0 = kin.tcp_transform(q[n]).numpy()[0]
        for j in range(7):
            up, down = q[n].copy(), q[n].copy()
            up[j] += h
            down[j] -= h
            T1, Tm = kin.tcp_transform(up).numpy()[0], kin.tcp_transform(down).numpy()[0]
            v = (T1[:3, 3] - Tm[:3, 3]) / (2 * h)
            # Central differences: omega^ = dR/dq R^T.
            dR = (T1[:3, :3] - Tm[:3, :3]) / (2 * h) @ T0[:3, :3].T
            w = np.array([dR[2, 1], dR[0, 2], dR[1, 0]])
            np.testing.assert_allclose(J[n, :3, j], v, atol=1e-5)
            np.testing.assert_allclose(J[n, 3:, j], w, atol=1e-5)


def test_link_transforms_shape_and_tcp_consistency():
    kin = TorchKinematics(PANDA, torch.float64)
    q = PANDA.sample_configurations(4, 2)
    links = kin.link_transforms(q)
    assert links.shape == (4, 11, 4, 4)
    # panda_hand is link index 8; the TCP is 0.1034 m along its z axis.
    hand = links[:, 8].numpy()
    tcp = kin.tcp_transform(q).numpy()
    np.testing.assert_allclose(hand[:, :3, 3] + TCP_OFFSET * hand[:, :3, 2], tcp[:, :3, 3], atol=1e-12)


def test_quaternion_round_trip_and_pose():
    rng = np.random.default_rng(0)
    q = rng.normal(size=(100, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 0] < 0] *= -1
    np.testing.assert_allclose(matrix_to_quaternion(quaternion_to_matrix(q)), q, atol=1e-10)
    T = TorchKinematics(PANDA, torch.float64).tcp_transform(np.zeros(7)).numpy()[0]
    pose = Pose.from_matrix(T)
    np.testing.assert_allclose(pose.matrix(), T, atol=1e-12)
    dp, da = pose_errors(T[None], pose.matrix()[None])
    assert dp[0] < 1e-12 and da[0] < 1e-6


def test_joint_normalisation_round_trip_and_range():
    q = PANDA.sample_configurations(1000, 3)
    u = PANDA.normalize(q)
    assert u.min() >= -1 and u.max() <= 1
    np.testing.assert_allclose(PANDA.denormalize(u), q, atol=1e-12)
    np.testing.assert_allclose(PANDA.normalize(JOINT_LOWER), -1)
    np.testing.assert_allclose(PANDA.normalize(torch.tensor(JOINT_UPPER)).numpy(), 1)


def test_pose_matrices_of_many_poses_equal_each_pose_alone():
    """The request's targets, converted in one vectorised call, are bit for bit each pose's own
    matrix, for quaternions of every scale (normalised either way)."""
    from viik.robot.geometry import Orientation, Pose, pose_matrices

    rng = np.random.default_rng(0)
    poses = [Pose(position=tuple(rng.uniform(-1, 1, 3)),
                  orientation=Orientation(**dict(zip("wxyz", rng.normal(size=4) * 10 ** rng.uniform(-3, 3)))))
             for _ in range(300)]
    batched = pose_matrices(poses)
    assert batched.shape == (300, 4, 4) and np.array_equal(batched, np.stack([p.matrix() for p in poses]))
    assert pose_matrices([]).shape == (0, 4, 4)
