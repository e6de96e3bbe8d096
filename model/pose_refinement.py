"""Direct photometric refinement of a relative pose, from a learned pose and learned depth (beyond the paper).

F2FPE regresses ``T_t_t1`` from flow; the photometric pose-synthesis loss it is trained with is only a weak
pull on each pose, and a network trained on one rig compresses the range of speeds on another (measured on
malaga-like seed 2 after fine-tuning: the network's steps are 0.91 of the true step at 0.9 m/frame and 1.03 at
0.4 m/frame, while the synthesis error of those pairs, with the same DepthNet depth, is lowest at 0.98 and
1.02). :func:`refine_relative_poses` moves each pose to the minimum of that error itself: Gauss-Newton on the
per-pixel intensity residual of frame t+1 synthesised from frame t with frame t+1's metric depth (direct image
alignment, as in DSO's tracking or D3VO's use of a learned pose as the initial guess), coarse to fine.

Per pyramid level and iteration, over the target pixels whose point lands in front of the source camera and
inside its image:

* residual ``r = a I_s(pi(T P_t)) + b - I_t``, with the affine brightness ``a, b`` matched to the two images'
  means and standard deviations over those pixels (exposure changes between frames);
* Huber weights at ``huber_k`` robust standard deviations (1.4826 x the median absolute residual): moving
  objects and occlusions count less;
* the update ``T <- exp(delta^) T`` with ``delta = [v, w]`` (metres, radians) from the damped normal
  equations ``(J^T W J + lambda diag) delta = -J^T W r``; ``J`` is the chain of the source image's gradient,
  the pinhole projection and ``dP/d delta = [I | -[P]x]``.

A pair keeps its initial pose when the refined one does not lower the robust error at full resolution
(``accepted`` is False), so a failure (a blank wall, a flash) costs nothing. Images are gray ``(B,1,H,W)`` in
[0, 1]; depths metres; ``K (B,3,3)`` at the full-resolution level; poses ``T_source_target (B,4,4)``, which
maps target-camera points into the source camera (``T_t_t1`` to synthesise frame t+1 from frame t).

Measured (``tgvo bench finetune --seeds 1,2 --frames 600 --size 384x512``, README): after fine-tuning,
``length`` mode takes the scale error of malaga-like seeds 1 / 2 from -1.0 / -10.8 % (F2FPE alone) to -2.6 /
-1.7 % and t_err from 14.1 / 11.4 % to 12.7 / 8.7 %; ``se3`` mode (ad hoc) gives -2.5 / -0.7 % and 10.6 / 6.7 %
there, but on kitti-like seed 1 with the default model it raises r_err from 2.33 to 3.57 deg/100 m, where
``length`` leaves the rotation as it is (t_err 5.19 -> 4.31 %). A one-parameter fit of the length along the
network's translation, tried first, gave -2.8 % and 8.7 % on seed 2: the network's rotation error then biases
the fitted length, which the six-degree-of-freedom fit avoids. About 40 ms per pair at 96x320 on this
2-core machine (batches of 8).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F

from model.warping import backproject, sample_at, scale_intrinsics


LENGTH_RANGE = (0.5, 2.0)
"""In ``length`` mode the step length changes by at most these factors."""


@dataclass(frozen=True)
class RefinementConfig:
    """Settings of :func:`refine_relative_poses`.

    Attributes:
        mode: ``se3`` returns the refined pose; ``length`` returns the initial pose with its translation
            scaled to the refined pose's length (the network's rotation and direction of travel, the
            alignment's step length; see the module docstring).
        iterations: Gauss-Newton iterations per pyramid level, coarsest level first (its length is the number
            of levels; each level halves the resolution of the one below).
        huber_k: Huber threshold in robust standard deviations of the residual.
        damping: Levenberg-Marquardt ``lambda``, relative to the diagonal of ``J^T W J``.
        min_depth_m, max_depth_m: target pixels with depth outside this range are left out (the sky).
        border_px: points projecting closer than this to the source image's edge are left out.
        min_translation_m: in ``length`` mode, initial steps shorter than this keep their pose (no direction
            to scale).
    """

    mode: Literal["length", "se3"] = "length"
    iterations: tuple[int, ...] = (8, 6, 4)
    huber_k: float = 1.345
    damping: float = 1e-3
    min_depth_m: float = 0.5
    max_depth_m: float = 100.0
    border_px: float = 1.0
    min_translation_m: float = 0.01


@dataclass
class RefinedPoses:
    """Result of :func:`refine_relative_poses`.

    Attributes:
        T_source_target: ``(B,4,4)`` the refined pose where accepted, the initial one elsewhere.
        accepted: ``(B,)`` bool, the refinement lowered the robust error.
        error_before, error_after: ``(B,)`` robust photometric error at full resolution (Huber cost per pixel,
            scaled by the initial pose's robust standard deviation) of the initial and the refined pose (in
            ``length`` mode: of the six-degree-of-freedom pose whose length was taken).
    """

    T_source_target: torch.Tensor
    accepted: torch.Tensor
    error_before: torch.Tensor
    error_after: torch.Tensor


def rgb_to_gray(images: torch.Tensor) -> torch.Tensor:
    """RGB ``(B,3,H,W)`` -> luma ``(B,1,H,W)`` (ITU-R 601 weights), same range."""
    weights = torch.tensor([0.299, 0.587, 0.114], dtype=images.dtype, device=images.device).reshape(1, 3, 1, 1)
    return (images * weights).sum(dim=1, keepdim=True)


def se3_exp(delta: torch.Tensor) -> torch.Tensor:
    """Twist ``delta (B,6)`` = ``[v, w]`` (translation part first) -> ``(B,4,4)`` rigid transform."""
    b = delta.shape[0]
    twist = torch.zeros(b, 4, 4, dtype=delta.dtype, device=delta.device)
    v, w = delta[:, :3], delta[:, 3:]
    twist[:, 0, 1], twist[:, 0, 2], twist[:, 1, 2] = -w[:, 2], w[:, 1], -w[:, 0]
    twist[:, 1, 0], twist[:, 2, 0], twist[:, 2, 1] = w[:, 2], -w[:, 1], w[:, 0]
    twist[:, :3, 3] = v
    return torch.linalg.matrix_exp(twist)


def _image_gradients(image: torch.Tensor) -> torch.Tensor:
    """Central-difference gradients ``(B,2,H,W)`` (d/dx, d/dy per pixel) of ``image (B,1,H,W)``."""
    padded = F.pad(image, (1, 1, 1, 1), mode="replicate")
    gx = 0.5 * (padded[:, :, 1:-1, 2:] - padded[:, :, 1:-1, :-2])
    gy = 0.5 * (padded[:, :, 2:, 1:-1] - padded[:, :, :-2, 1:-1])
    return torch.cat([gx, gy], dim=1)


def _downsample_depth(depth: torch.Tensor) -> torch.Tensor:
    """Half-resolution depth by averaging inverse depth (keeps near surfaces near); 0 stays invalid."""
    inverse = torch.where(depth > 0, 1.0 / depth.clamp_min(1e-6), torch.zeros_like(depth))
    pooled = F.avg_pool2d(inverse, 2)
    return torch.where(pooled > 0, 1.0 / pooled.clamp_min(1e-9), torch.zeros_like(pooled))


class _Level:
    """One pyramid level: the source image and its gradients, the target image, the target's points."""

    def __init__(self, source: torch.Tensor, target: torch.Tensor, depth: torch.Tensor, K: torch.Tensor,
                 config: RefinementConfig) -> None:
        b, _, self.h, self.w = source.shape
        self.K = K
        self.source_and_gradients = torch.cat([source, _image_gradients(source)], dim=1)
        self.target = target.reshape(b, -1)
        self.points = backproject(depth, K)  # (B,3,N)
        self.depth_ok = ((depth > config.min_depth_m) & (depth < config.max_depth_m)).reshape(b, -1)
        self.border = config.border_px

    def residuals(self, T: torch.Tensor, with_jacobian: bool):
        """Residuals ``(B,N)``, validity ``(B,N)``, and the Jacobian ``(B,N,6)`` (or None) at pose ``T``."""
        b = T.shape[0]
        P = T[:, :3, :3] @ self.points + T[:, :3, 3:]
        X, Y, Z = P[:, 0], P[:, 1], P[:, 2].clamp_min(1e-3)
        fx, fy = self.K[:, 0, 0:1], self.K[:, 1, 1:2]
        u = fx * X / Z + self.K[:, 0, 2:3]
        v = fy * Y / Z + self.K[:, 1, 2:3]
        pixels = torch.stack([u, v], dim=1).reshape(b, 2, self.h, self.w)
        sampled, _ = sample_at(self.source_and_gradients, pixels)
        sampled = sampled.reshape(b, 3, -1)
        valid = (self.depth_ok & (P[:, 2] > 0.1) & (u >= self.border) & (u <= self.w - 1 - self.border)
                 & (v >= self.border) & (v <= self.h - 1 - self.border))
        weight = valid.to(P.dtype)
        count = weight.sum(dim=1).clamp_min(1.0)
        intensity = sampled[:, 0]

        def moments(x):
            mean = (x * weight).sum(1) / count
            std = (((x - mean[:, None]) ** 2 * weight).sum(1) / count).sqrt()
            return mean, std

        mean_s, std_s = moments(intensity)
        mean_t, std_t = moments(self.target)
        a = (std_t / std_s.clamp_min(1e-4)).clamp(0.5, 2.0)
        bias = mean_t - a * mean_s
        residual = a[:, None] * intensity + bias[:, None] - self.target
        if not with_jacobian:
            return residual, valid, None
        gx, gy = a[:, None] * sampled[:, 1], a[:, None] * sampled[:, 2]
        du = torch.stack([fx / Z, torch.zeros_like(Z), -fx * X / Z**2], dim=-1)  # (B,N,3) d u / d P
        dv = torch.stack([torch.zeros_like(Z), fy / Z, -fy * Y / Z**2], dim=-1)
        dI_dP = gx[..., None] * du + gy[..., None] * dv  # (B,N,3)
        # dP/d delta = [I | -[P]x]: the rotation part of dI/d delta is P x dI/dP
        rotation = torch.cross(P.transpose(1, 2), dI_dP, dim=-1)
        return residual, valid, torch.cat([dI_dP, rotation], dim=-1)


def _robust_sigma(residual: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Robust standard deviation ``(B,)`` of the valid residuals: 1.4826 x their median absolute value."""
    masked = torch.where(valid, residual.abs(), torch.full_like(residual, float("nan")))
    return (1.4826 * masked.nanmedian(dim=1).values).nan_to_num(1.0).clamp_min(1e-3)


def _huber_weights(residual: torch.Tensor, valid: torch.Tensor, huber_k: float) -> torch.Tensor:
    """Huber weights ``(B,N)`` at ``huber_k`` robust standard deviations, 0 where invalid."""
    threshold = huber_k * _robust_sigma(residual, valid)[:, None]
    weights = torch.where(residual.abs() <= threshold, torch.ones_like(residual),
                          threshold / residual.abs().clamp_min(1e-12))
    return weights * valid.to(residual.dtype)


def _robust_error(residual: torch.Tensor, valid: torch.Tensor, sigma: torch.Tensor, huber_k: float) -> torch.Tensor:
    """Mean Huber cost ``(B,)`` of the valid residuals, in units of ``sigma``."""
    x = (residual / sigma[:, None]).abs()
    cost = torch.where(x <= huber_k, 0.5 * x**2, huber_k * (x - 0.5 * huber_k))
    weight = valid.to(cost.dtype)
    return (cost * weight).sum(1) / weight.sum(1).clamp_min(1.0)


@torch.no_grad()
def refine_relative_poses(source: torch.Tensor, target: torch.Tensor, target_depth: torch.Tensor, K: torch.Tensor,
                          T_source_target: torch.Tensor, config: RefinementConfig = RefinementConfig()) -> RefinedPoses:
    """Refine ``T_source_target (B,4,4)`` by direct alignment of ``target (B,1,H,W)`` with ``source (B,1,H,W)``
    (gray, [0, 1]) given ``target_depth (B,1,H,W)`` metres and ``K (B,3,3)``; see the module docstring."""
    if source.ndim != 4 or source.shape[1] != 1 or source.shape != target.shape:
        raise ValueError(f"source and target must be gray (B,1,H,W) of one shape, got {tuple(source.shape)} "
                         f"and {tuple(target.shape)}")
    if target_depth.shape != target.shape:
        raise ValueError(f"target_depth must be (B,1,H,W) like the images, got {tuple(target_depth.shape)}")
    if T_source_target.shape != (source.shape[0], 4, 4) or K.shape != (source.shape[0], 3, 3):
        raise ValueError(f"need T_source_target (B,4,4) and K (B,3,3), got {tuple(T_source_target.shape)} and "
                         f"{tuple(K.shape)}")
    source, target, target_depth = source.float(), target.float(), target_depth.float()
    K, T_initial = K.float(), T_source_target.float()
    levels = [(source, target, target_depth)]
    for _ in range(1, len(config.iterations)):
        s, t, d = levels[-1]
        levels.append((F.avg_pool2d(s, 2), F.avg_pool2d(t, 2), _downsample_depth(d)))
    T = T_initial.clone()
    eye = torch.eye(6, dtype=T.dtype, device=T.device)
    for level_index in reversed(range(len(levels))):
        s, t, d = levels[level_index]
        level = _Level(s, t, d, scale_intrinsics(K, 0.5**level_index), config)
        for _ in range(config.iterations[level_index]):
            residual, valid, J = level.residuals(T, with_jacobian=True)
            weights = _huber_weights(residual, valid, config.huber_k)
            JW = J * weights[..., None]
            H = JW.transpose(1, 2) @ J
            g = (JW * residual[..., None]).sum(dim=1)
            diagonal = torch.diagonal(H, dim1=1, dim2=2)
            damped = H + config.damping * torch.diag_embed(diagonal) + 1e-9 * eye
            delta = -torch.linalg.solve(damped, g)
            T = se3_exp(delta) @ T
    finest = level  # the loop ends on the full-resolution level
    residual0, valid0, _ = finest.residuals(T_initial, with_jacobian=False)
    sigma = _robust_sigma(residual0, valid0)
    error_before = _robust_error(residual0, valid0, sigma, config.huber_k)
    residual1, valid1, _ = finest.residuals(T, with_jacobian=False)
    error_refined = _robust_error(residual1, valid1, sigma, config.huber_k)
    accepted = torch.isfinite(T).all(dim=(1, 2)) & (error_refined < error_before)
    if config.mode == "length":
        length_before = T_initial[:, :3, 3].norm(dim=1)
        factor = (T[:, :3, 3].norm(dim=1) / length_before.clamp_min(1e-9)).clamp(*LENGTH_RANGE)
        accepted &= length_before >= config.min_translation_m
        T = T_initial.clone()
        T[:, :3, 3] *= factor[:, None]
    T_out = torch.where(accepted[:, None, None], T, T_initial)
    error_after = torch.where(accepted, error_refined, error_before)
    return RefinedPoses(T_source_target=T_out, accepted=accepted, error_before=error_before, error_after=error_after)
