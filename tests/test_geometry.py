"""model.geometry: round trips between rotation forms, inverses, angles, projection onto SO(3)."""

from __future__ import annotations

import numpy as np
import pytest

from model.geometry import (
    axis_angle_to_matrix,
    euler_to_matrix,
    make_transform,
    matrix_to_euler,
    matrix_to_pose_vector,
    matrix_to_quaternion,
    pose_vector_to_matrix,
    project_to_rotation,
    quaternion_to_matrix,
    rotation_angle,
    se3_compose,
    se3_inverse,
    transform_points,
)

RNG = np.random.default_rng(1234)


def _random_rotations(n: int) -> np.ndarray:
    return axis_angle_to_matrix(RNG.uniform(-1, 1, (n, 3)) * RNG.uniform(0, np.pi, (n, 1)) / np.sqrt(3))


def _is_rotation(R: np.ndarray) -> bool:
    return bool(np.allclose(R @ np.swapaxes(R, -1, -2), np.eye(3), atol=1e-12)
                and np.allclose(np.linalg.det(R), 1.0, atol=1e-12))


def test_euler_round_trip_and_axis_order():
    angles = RNG.uniform([-np.pi, -1.5, -np.pi], [np.pi, 1.5, np.pi], (200, 3))
    R = euler_to_matrix(angles)
    assert _is_rotation(R)
    assert np.allclose(matrix_to_euler(R), angles, atol=1e-10)
    rx, ry, rz = 0.3, -0.2, 0.7

    def about(axis: int, a: float) -> np.ndarray:
        v = np.zeros(3)
        v[axis] = a
        return axis_angle_to_matrix(v)

    assert np.allclose(euler_to_matrix(np.array([rx, ry, rz])), about(2, rz) @ about(1, ry) @ about(0, rx))


def test_pose_vector_round_trip():
    pose = np.concatenate([RNG.uniform(-1, 1, (50, 3)), RNG.normal(0, 10, (50, 3))], axis=1)
    T = pose_vector_to_matrix(pose)
    assert np.allclose(T[:, 3], [0, 0, 0, 1]) and np.allclose(T[:, :3, 3], pose[:, 3:])
    assert np.allclose(matrix_to_pose_vector(T), pose, atol=1e-10)
    with pytest.raises(ValueError):
        pose_vector_to_matrix(np.zeros(5))


def test_quaternion_round_trip_including_large_angles():
    R = np.concatenate([_random_rotations(300), axis_angle_to_matrix(np.array([[np.pi, 0, 0], [0, np.pi, 0],
                                                                              [0, 0, np.pi], [0, 0, 0]]))])
    q = matrix_to_quaternion(R)
    assert np.allclose(np.linalg.norm(q, axis=-1), 1.0) and np.all(q[:, 3] >= 0)
    assert np.allclose(quaternion_to_matrix(q), R, atol=1e-12)
    # a known quaternion: 90 degrees about z, [qx, qy, qz, qw]
    assert np.allclose(quaternion_to_matrix(np.array([0, 0, np.sin(np.pi / 4), np.cos(np.pi / 4)])),
                       [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    assert np.allclose(quaternion_to_matrix(2.0 * q), R, atol=1e-12)  # normalised on the way in
    with pytest.raises(ValueError):
        quaternion_to_matrix(np.zeros(4))


def test_inverse_and_composition():
    T = make_transform(_random_rotations(20), RNG.normal(0, 5, (20, 3)))
    inv = se3_inverse(T)
    assert np.allclose(se3_compose(T, inv), np.eye(4), atol=1e-12)
    assert np.allclose(inv, np.linalg.inv(T), atol=1e-12)
    p = RNG.normal(size=(7, 3))
    assert np.allclose(transform_points(inv[0], transform_points(T[0], p)), p)
    # T_a_c = T_a_b @ T_b_c maps c points to a
    T_a_b, T_b_c = T[1], T[2]
    assert np.allclose(transform_points(se3_compose(T_a_b, T_b_c), p), transform_points(T_a_b, transform_points(T_b_c, p)))
    with pytest.raises(ValueError):
        se3_inverse(np.eye(3))


def test_rotation_angle_and_axis_angle():
    axis = RNG.normal(size=(100, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    theta = RNG.uniform(0, np.pi, 100)
    R = axis_angle_to_matrix(axis * theta[:, None])
    assert _is_rotation(R)
    assert np.allclose(rotation_angle(R), theta, atol=1e-7)
    assert np.allclose(R @ axis[:, :, None], axis[:, :, None])  # the axis is fixed
    assert np.allclose(axis_angle_to_matrix(np.zeros(3)), np.eye(3))
    assert rotation_angle(np.eye(3)) == 0.0
    assert rotation_angle(1.0000001 * np.eye(3)) == 0.0  # clipped, no NaN


def test_project_to_rotation():
    R = _random_rotations(30)
    noisy = R + RNG.normal(0, 1e-3, R.shape)
    P = project_to_rotation(noisy)
    assert _is_rotation(P)
    assert np.abs(P - R).max() < 1e-2
    assert np.allclose(project_to_rotation(R), R, atol=1e-12)
    reflection = np.diag([1.0, 1.0, -1.0])
    assert np.linalg.det(project_to_rotation(reflection)) == pytest.approx(1.0)
