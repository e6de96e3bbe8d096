"""Rigid-body geometry in numpy, vectorised over leading batch dimensions.

Conventions (see DESIGN.md):
  * ``T_a_b`` is a 4x4 homogeneous transform mapping points expressed in frame b into frame a:
    ``p_a = T_a_b @ p_b``. Composition chains frames: ``T_a_c = T_a_b @ T_b_c``.
  * Camera frame: x right, y down, z forward (KITTI).
  * The paper's 6-DoF pose vector is ``[rx, ry, rz, tx, ty, tz]``: three Euler angles in radians and a
    translation in metres. The rotation is ``R = Rz(rz) @ Ry(ry) @ Rx(rx)`` (rotate about x first, then y,
    then z, all about the fixed axes of the parent frame). For a forward-driving camera ``ry`` is the yaw.
  * Quaternions are ``[qx, qy, qz, qw]`` (TUM / ROS order), unit norm, with ``qw >= 0``.

The torch counterparts used by the networks live in :mod:`model.geometry_torch`.
"""

from __future__ import annotations

import numpy as np


def _check_transform(T: np.ndarray) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.shape[-2:] != (4, 4):
        raise ValueError(f"expected transforms of shape (...,4,4), got {T.shape}")
    return T


def se3_inverse(T_a_b: np.ndarray) -> np.ndarray:
    """Invert rigid transforms: ``T_a_b (...,4,4) -> T_b_a (...,4,4)`` (exact, uses R^T)."""
    T_a_b = _check_transform(T_a_b)
    R = T_a_b[..., :3, :3]
    t = T_a_b[..., :3, 3:]
    R_inv = np.swapaxes(R, -1, -2)
    out = np.zeros_like(T_a_b)
    out[..., :3, :3] = R_inv
    out[..., :3, 3:] = -R_inv @ t
    out[..., 3, 3] = 1.0
    return out


def se3_compose(T_a_b: np.ndarray, T_b_c: np.ndarray) -> np.ndarray:
    """Chain transforms: ``T_a_c = T_a_b @ T_b_c``, broadcasting over leading dimensions."""
    return _check_transform(T_a_b) @ _check_transform(T_b_c)


def make_transform(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Build ``(...,4,4)`` transforms from rotations ``(...,3,3)`` and translations ``(...,3)``."""
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    shape = np.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    T = np.zeros(shape + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def transform_points(T_a_b: np.ndarray, points_b: np.ndarray) -> np.ndarray:
    """Map points ``(N,3)`` in frame b to frame a with one transform ``(4,4)``."""
    T_a_b = _check_transform(T_a_b)
    points_b = np.asarray(points_b, dtype=np.float64)
    return points_b @ T_a_b[:3, :3].T + T_a_b[:3, 3]


def euler_to_matrix(angles: np.ndarray) -> np.ndarray:
    """Euler angles ``(...,3)`` = ``[rx, ry, rz]`` radians -> rotations ``(...,3,3)``, ``R = Rz Ry Rx``."""
    angles = np.asarray(angles, dtype=np.float64)
    if angles.shape[-1] != 3:
        raise ValueError(f"expected (...,3) Euler angles, got {angles.shape}")
    cx, cy, cz = np.cos(angles[..., 0]), np.cos(angles[..., 1]), np.cos(angles[..., 2])
    sx, sy, sz = np.sin(angles[..., 0]), np.sin(angles[..., 1]), np.sin(angles[..., 2])
    R = np.empty(angles.shape[:-1] + (3, 3))
    R[..., 0, 0] = cz * cy
    R[..., 0, 1] = cz * sy * sx - sz * cx
    R[..., 0, 2] = cz * sy * cx + sz * sx
    R[..., 1, 0] = sz * cy
    R[..., 1, 1] = sz * sy * sx + cz * cx
    R[..., 1, 2] = sz * sy * cx - cz * sx
    R[..., 2, 0] = -sy
    R[..., 2, 1] = cy * sx
    R[..., 2, 2] = cy * cx
    return R


def matrix_to_euler(R: np.ndarray) -> np.ndarray:
    """Rotations ``(...,3,3)`` -> Euler angles ``(...,3)`` ``[rx, ry, rz]`` with ``ry`` in [-pi/2, pi/2].

    Inverse of :func:`euler_to_matrix` away from the gimbal lock ``|ry| = pi/2``.
    """
    R = np.asarray(R, dtype=np.float64)
    rx = np.arctan2(R[..., 2, 1], R[..., 2, 2])
    ry = np.arcsin(np.clip(-R[..., 2, 0], -1.0, 1.0))
    rz = np.arctan2(R[..., 1, 0], R[..., 0, 0])
    return np.stack([rx, ry, rz], axis=-1)


def pose_vector_to_matrix(pose: np.ndarray) -> np.ndarray:
    """The paper's 6-DoF vectors ``(...,6)`` = ``[rx, ry, rz, tx, ty, tz]`` -> transforms ``(...,4,4)``."""
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape[-1] != 6:
        raise ValueError(f"expected (...,6) pose vectors, got {pose.shape}")
    return make_transform(euler_to_matrix(pose[..., :3]), pose[..., 3:])


def matrix_to_pose_vector(T: np.ndarray) -> np.ndarray:
    """Transforms ``(...,4,4)`` -> 6-DoF vectors ``(...,6)`` ``[rx, ry, rz, tx, ty, tz]``."""
    T = _check_transform(T)
    return np.concatenate([matrix_to_euler(T[..., :3, :3]), T[..., :3, 3]], axis=-1)


def matrix_to_quaternion(R: np.ndarray) -> np.ndarray:
    """Rotations ``(...,3,3)`` -> unit quaternions ``(...,4)`` ``[qx, qy, qz, qw]`` with ``qw >= 0``.

    Evaluates the four classic extraction formulas for every matrix and keeps, per matrix, the one whose
    pivot (trace or a diagonal element) is largest, which keeps the division well conditioned.
    """
    R = np.asarray(R, dtype=np.float64)
    m00, m01, m02 = R[..., 0, 0], R[..., 0, 1], R[..., 0, 2]
    m10, m11, m12 = R[..., 1, 0], R[..., 1, 1], R[..., 1, 2]
    m20, m21, m22 = R[..., 2, 0], R[..., 2, 1], R[..., 2, 2]
    pivots = np.stack([m00 + m11 + m22, m00, m11, m22], axis=-1)
    s = np.stack(
        [
            np.sqrt(np.maximum(1.0 + m00 + m11 + m22, 1e-300)),
            np.sqrt(np.maximum(1.0 + m00 - m11 - m22, 1e-300)),
            np.sqrt(np.maximum(1.0 - m00 + m11 - m22, 1e-300)),
            np.sqrt(np.maximum(1.0 - m00 - m11 + m22, 1e-300)),
        ],
        axis=-1,
    ) * 2.0
    candidates = np.stack(
        [
            np.stack([m21 - m12, m02 - m20, m10 - m01, 0.25 * s[..., 0] ** 2], -1) / s[..., 0:1],
            np.stack([0.25 * s[..., 1] ** 2, m01 + m10, m02 + m20, m21 - m12], -1) / s[..., 1:2],
            np.stack([m01 + m10, 0.25 * s[..., 2] ** 2, m12 + m21, m02 - m20], -1) / s[..., 2:3],
            np.stack([m02 + m20, m12 + m21, 0.25 * s[..., 3] ** 2, m10 - m01], -1) / s[..., 3:4],
        ],
        axis=-2,
    )
    choice = np.argmax(pivots, axis=-1)[..., None, None]
    q = np.take_along_axis(candidates, choice, axis=-2)[..., 0, :]
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., 3:4] < 0, -q, q)


def quaternion_to_matrix(q: np.ndarray) -> np.ndarray:
    """Quaternions ``(...,4)`` ``[qx, qy, qz, qw]`` (normalised here) -> rotations ``(...,3,3)``."""
    q = np.asarray(q, dtype=np.float64)
    if q.shape[-1] != 4:
        raise ValueError(f"expected (...,4) quaternions, got {q.shape}")
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(norm < 1e-12):
        raise ValueError("zero-norm quaternion")
    x, y, z, w = np.moveaxis(q / norm, -1, 0)
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - z * w)
    R[..., 0, 2] = 2 * (x * z + y * w)
    R[..., 1, 0] = 2 * (x * y + z * w)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - x * w)
    R[..., 2, 0] = 2 * (x * z - y * w)
    R[..., 2, 1] = 2 * (y * z + x * w)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def rotation_angle(R: np.ndarray) -> np.ndarray:
    """Angle in radians ``(...)`` of rotations ``(...,3,3)``: ``arccos((trace - 1) / 2)``, clipped to [0, pi].

    This is the angle the KITTI benchmark uses for its rotation error.
    """
    R = np.asarray(R, dtype=np.float64)
    cos = 0.5 * (R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1.0)
    return np.arccos(np.clip(cos, -1.0, 1.0))


def axis_angle_to_matrix(axis_angle: np.ndarray) -> np.ndarray:
    """Rotation vectors ``(...,3)`` (axis times angle, radians) -> rotations ``(...,3,3)`` (Rodrigues)."""
    v = np.asarray(axis_angle, dtype=np.float64)
    theta = np.linalg.norm(v, axis=-1, keepdims=True)
    small = theta[..., 0] < 1e-12
    k = np.where(theta > 1e-12, v / np.maximum(theta, 1e-12), 0.0)
    K = np.zeros(v.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2] = -k[..., 2], k[..., 1]
    K[..., 1, 0], K[..., 1, 2] = k[..., 2], -k[..., 0]
    K[..., 2, 0], K[..., 2, 1] = -k[..., 1], k[..., 0]
    s = np.sin(theta)[..., None]
    c = np.cos(theta)[..., None]
    R = np.eye(3) + s * K + (1 - c) * (K @ K)
    R[small] = np.eye(3)
    return R


def project_to_rotation(M: np.ndarray) -> np.ndarray:
    """Nearest rotation ``(...,3,3)`` to matrices ``(...,3,3)`` in the Frobenius norm (SVD, det = +1)."""
    U, _, Vt = np.linalg.svd(np.asarray(M, dtype=np.float64))
    d = np.sign(np.linalg.det(U @ Vt))
    D = np.ones(U.shape[:-1])
    D[..., -1] = d
    return (U * D[..., None, :]) @ Vt


def average_motions(T_a: np.ndarray, T_b: np.ndarray) -> np.ndarray:
    """Mean of two estimates of the same small motion ``(...,4,4)``: the rotation nearest the mean rotation
    matrix and the mean translation (exact to first order in the difference)."""
    T_a, T_b = np.asarray(T_a, dtype=np.float64), np.asarray(T_b, dtype=np.float64)
    R = project_to_rotation(0.5 * (T_a[..., :3, :3] + T_b[..., :3, :3]))
    return make_transform(R, 0.5 * (T_a[..., :3, 3] + T_b[..., :3, 3]))
