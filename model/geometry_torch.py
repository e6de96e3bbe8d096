"""Batched, differentiable torch counterparts of :mod:`model.geometry` for the networks and losses.

Same conventions as the numpy module:
  * ``T_a_b`` (``(...,4,4)``) maps points in frame b into frame a; ``T_a_c = T_a_b @ T_b_c``.
  * Pose vectors are ``[rx, ry, rz, tx, ty, tz]`` (radians, metres) with ``R = Rz(rz) @ Ry(ry) @ Rx(rx)``.

Pose direction of the networks: every pose network predicts, for a frame pair ``(t, t+1)``, the vector of
``T_t_t1`` -- the transform mapping points of frame t+1 into frame t, i.e. the camera motion from t to
t+1 that :meth:`model.trajectory.Trajectory.from_relative` integrates. The seed paper writes the same
transform as ``T_{1->0}`` ("from frame 1 to frame 0", as in SfMLearner's ``T_{t->s}`` which takes
target-frame points into the source frame), so ``T_{1->0}`` (paper) = ``T_0_1`` (ours) = ``T_t_t1``.
"""

from __future__ import annotations

import torch


def euler_to_matrix(angles: torch.Tensor) -> torch.Tensor:
    """Euler angles ``(...,3)`` ``[rx, ry, rz]`` radians -> rotations ``(...,3,3)``, ``R = Rz Ry Rx``."""
    if angles.shape[-1] != 3:
        raise ValueError(f"expected (...,3) Euler angles, got {tuple(angles.shape)}")
    cx, cy, cz = torch.cos(angles).unbind(-1)
    sx, sy, sz = torch.sin(angles).unbind(-1)
    rows = [
        cz * cy, cz * sy * sx - sz * cx, cz * sy * cx + sz * sx,
        sz * cy, sz * sy * sx + cz * cx, sz * sy * cx - cz * sx,
        -sy, cy * sx, cy * cx,
    ]
    return torch.stack(rows, dim=-1).reshape(angles.shape[:-1] + (3, 3))


def matrix_to_euler(R: torch.Tensor) -> torch.Tensor:
    """Rotations ``(...,3,3)`` -> Euler angles ``(...,3)`` ``[rx, ry, rz]``; inverse of :func:`euler_to_matrix`
    for ``|ry| < pi/2``."""
    rx = torch.atan2(R[..., 2, 1], R[..., 2, 2])
    ry = torch.asin((-R[..., 2, 0]).clamp(-1.0, 1.0))
    rz = torch.atan2(R[..., 1, 0], R[..., 0, 0])
    return torch.stack([rx, ry, rz], dim=-1)


def make_transform(R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Rotations ``(...,3,3)`` and translations ``(...,3)`` -> transforms ``(...,4,4)``."""
    top = torch.cat([R, t.unsqueeze(-1)], dim=-1)
    bottom = torch.zeros(top.shape[:-2] + (1, 4), dtype=top.dtype, device=top.device)
    bottom[..., 0, 3] = 1.0
    return torch.cat([top, bottom], dim=-2)


def pose_vector_to_matrix(pose: torch.Tensor) -> torch.Tensor:
    """Pose vectors ``(...,6)`` ``[rx, ry, rz, tx, ty, tz]`` -> transforms ``(...,4,4)`` (same direction)."""
    if pose.shape[-1] != 6:
        raise ValueError(f"expected (...,6) pose vectors, got {tuple(pose.shape)}")
    return make_transform(euler_to_matrix(pose[..., :3]), pose[..., 3:])


def matrix_to_pose_vector(T: torch.Tensor) -> torch.Tensor:
    """Transforms ``(...,4,4)`` -> pose vectors ``(...,6)`` ``[rx, ry, rz, tx, ty, tz]``."""
    return torch.cat([matrix_to_euler(T[..., :3, :3]), T[..., :3, 3]], dim=-1)


def se3_inverse(T_a_b: torch.Tensor) -> torch.Tensor:
    """Invert rigid transforms ``T_a_b (...,4,4) -> T_b_a (...,4,4)`` exactly (uses ``R^T``)."""
    R_inv = T_a_b[..., :3, :3].transpose(-1, -2)
    t_inv = -(R_inv @ T_a_b[..., :3, 3:]).squeeze(-1)
    return make_transform(R_inv, t_inv)


def se3_compose(T_a_b: torch.Tensor, T_b_c: torch.Tensor) -> torch.Tensor:
    """Chain transforms ``T_a_c = T_a_b @ T_b_c`` (broadcasting over leading dimensions)."""
    return T_a_b @ T_b_c


def rotation_angle(R: torch.Tensor) -> torch.Tensor:
    """Angle ``(...)`` radians of rotations ``(...,3,3)``: ``atan2(sin, cos)`` with ``cos = (trace - 1) / 2``
    and ``sin`` the norm of the antisymmetric part's axis vector, exact at small angles (where ``arccos`` of
    a clamped cosine floors them) and finite everywhere."""
    cos = 0.5 * (R.diagonal(dim1=-2, dim2=-1).sum(-1) - 1.0)
    axis = torch.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    return torch.atan2(0.5 * axis.norm(dim=-1), cos)
