"""Differentiable inverse warps: synthesise a target view by bilinearly sampling a source image.

Every warp here answers "which source pixel does each target pixel see?" and samples the source there
(Jaderberg et al.'s spatial transformer sampling, ``grid_sample`` with ``align_corners=True`` so pixel
centres are at integer coordinates ``0..W-1``). Each returns the synthesised image and a validity mask
``(B,1,H,W)`` that is 1 where the sample point lies inside the source image (and in front of the camera).

Three ways to find the source pixel:
  * :func:`warp_by_pose` -- target depth + relative pose ``T_source_target`` + intrinsics K;
  * :func:`warp_by_disparity` -- rectified stereo: a horizontal shift by the disparity;
  * :func:`warp_by_flow` -- optical flow from target to source.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def pixel_grid(height: int, width: int, like: torch.Tensor) -> torch.Tensor:
    """Pixel coordinates ``(1,2,H,W)`` (x then y), on ``like``'s device and dtype."""
    ys, xs = torch.meshgrid(torch.arange(height, device=like.device, dtype=like.dtype),
                            torch.arange(width, device=like.device, dtype=like.dtype), indexing="ij")
    return torch.stack([xs, ys]).unsqueeze(0)


def sample_at(source: torch.Tensor, pixels: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Bilinearly sample ``source (B,C,H,W)`` at pixel coordinates ``pixels (B,2,H',W')`` (x, y).

    Returns ``(sampled (B,C,H',W'), valid (B,1,H',W'))``; outside the image the border value is used and
    ``valid`` is 0.
    """
    h, w = source.shape[-2:]
    source, pixels = source.float(), pixels.float()  # sampling in fp32: bf16 cannot hold pixel coordinates
    x = pixels[:, 0]
    y = pixels[:, 1]
    grid = torch.stack([2.0 * x / max(w - 1, 1) - 1.0, 2.0 * y / max(h - 1, 1) - 1.0], dim=-1)
    sampled = F.grid_sample(source, grid, mode="bilinear", padding_mode="border",
                            align_corners=True)
    valid = ((x >= 0) & (x <= w - 1) & (y >= 0) & (y <= h - 1)).unsqueeze(1).to(source.dtype)
    return sampled, valid


def warp_by_flow(source: torch.Tensor, flow: torch.Tensor) -> torch.Tensor:
    """Synthesise the target from ``source (B,C,H,W)`` with flow ``flow (B,2,H,W)`` pixels, target -> source.

    ``out(x) = source(x + flow(x))``. With ``flow = F_{0->1}`` and ``source = I_1`` this reconstructs
    ``I_0``. Returns only the image; use :func:`warp_by_flow_masked` for the validity mask.
    """
    return warp_by_flow_masked(source, flow)[0]


def warp_by_flow_masked(source: torch.Tensor, flow: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`warp_by_flow` plus the validity mask ``(B,1,H,W)``."""
    grid = pixel_grid(flow.shape[-2], flow.shape[-1], flow)
    return sample_at(source, grid + flow)


def warp_by_disparity(source: torch.Tensor, shift_px: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Rectified-stereo warp: ``out(x, y) = source(x + shift_px(x, y), y)``, ``shift_px (B,1,H,W)`` pixels.

    Left view from the right image: ``shift = -disparity_left``; right view from the left image:
    ``shift = +disparity_right`` (disparity = left x minus right x, > 0).
    """
    flow = torch.cat([shift_px, torch.zeros_like(shift_px)], dim=1)
    return warp_by_flow_masked(source, flow)


def scale_intrinsics(K: torch.Tensor, factor: float) -> torch.Tensor:
    """``K (P,3,3)`` of an image resized by ``factor`` (pixel centres at integers, as in ``scaled_to``)."""
    if factor == 1.0:
        return K
    K = K.clone()
    K[:, :2, :2] *= factor
    K[:, :2, 2] = (K[:, :2, 2] + 0.5) * factor - 0.5
    return K


def backproject(depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Pixels with depth ``depth (B,1,H,W)`` metres -> camera points ``(B,3,H*W)`` metres, ``K (B,3,3)``."""
    depth = depth.float()
    b, _, h, w = depth.shape
    grid = pixel_grid(h, w, depth).reshape(1, 2, -1)
    ones = torch.ones_like(grid[:, :1])
    rays = torch.linalg.inv(K.float()) @ torch.cat([grid, ones], dim=1).expand(b, -1, -1)
    return rays * depth.reshape(b, 1, -1)


def project(points: torch.Tensor, K: torch.Tensor, height: int, width: int,
            eps: float = 1e-3) -> tuple[torch.Tensor, torch.Tensor]:
    """Camera points ``(B,3,H*W)`` -> pixel coordinates ``(B,2,H,W)`` and an in-front mask ``(B,1,H,W)``."""
    cam = K.float() @ points
    z = cam[:, 2:3]
    in_front = (z > eps).to(points.dtype)
    pixels = cam[:, :2] / z.clamp_min(eps)
    b = points.shape[0]
    return pixels.reshape(b, 2, height, width), in_front.reshape(b, 1, height, width)


def reproject(depth: torch.Tensor, T_other_this: torch.Tensor, K: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Where each pixel of a view with depth ``depth (B,1,H,W)`` metres lands in another camera.

    ``T_other_this (B,4,4)`` maps this view's camera points into the other camera; ``K (B,3,3)`` is shared.
    Returns ``(pixels (B,2,H,W), in_front (B,1,H,W))``, computed in fp32.
    """
    h, w = depth.shape[-2:]
    with torch.autocast(device_type=depth.device.type, enabled=False):
        points = backproject(depth, K)
        T = T_other_this.float()
        return project(T[:, :3, :3] @ points + T[:, :3, 3:], K, h, w)


def warp_by_pose(source: torch.Tensor, target_depth: torch.Tensor, T_source_target: torch.Tensor,
                 K: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Synthesise the target view from ``source (B,C,H,W)`` using the target's depth and the relative pose.

    Args:
        source: the source image.
        target_depth: ``(B,1,H,W)`` metric depth of the target view.
        T_source_target: ``(B,4,4)`` maps target-camera points into the source camera.
        K: ``(B,3,3)`` intrinsics at this resolution (both views share them).

    Each target pixel is back-projected with its depth, moved into the source camera and projected:
    ``p_s ~ K T_source_target D_t(p_t) K^-1 p_t``. To synthesise frame t+1 from frame t, pass
    ``source = I_t``, the depth of t+1 and ``T_t_t1``.
    """
    pixels, in_front = reproject(target_depth, T_source_target, K)
    warped, valid = sample_at(source, pixels)
    return warped, valid * in_front


def rigid_flow(depth: torch.Tensor, T_target_source: torch.Tensor,
               K: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The optical flow a static scene makes when the camera moves: source pixels -> target pixels.

    Args:
        depth: ``(B,1,H,W)`` metric depth of the *source* view (the flow's first image).
        T_target_source: ``(B,4,4)`` maps source-camera points into the target camera; for the flow
            ``F_{t->t+1}`` of a pair whose pose is ``T_t_t1``, that is ``inv(T_t_t1)``.
        K: ``(B,3,3)`` intrinsics at this resolution.

    Returns ``(flow (B,2,H,W) pixels, valid (B,1,H,W))``: ``valid`` is 1 where the point lands in front of
    the target camera and inside its image.
    """
    h, w = depth.shape[-2:]
    pixels, in_front = reproject(depth, T_target_source, K)
    x, y = pixels[:, :1], pixels[:, 1:]
    inside = ((x >= 0) & (x <= w - 1) & (y >= 0) & (y <= h - 1)).to(pixels.dtype)
    return pixels - pixel_grid(h, w, pixels), in_front * inside


def resize_flow(flow: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Bilinearly resize a pixel flow ``(B,2,h,w)`` to ``size`` and rescale its vectors to the new pixels."""
    h, w = flow.shape[-2:]
    if (h, w) == tuple(size):
        return flow
    out = F.interpolate(flow, size=size, mode="bilinear", align_corners=False)
    scale = torch.tensor([size[1] / w, size[0] / h], dtype=flow.dtype, device=flow.device).reshape(1, 2, 1, 1)
    return out * scale
