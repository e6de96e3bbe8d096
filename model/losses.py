"""Loss terms of the self-supervised framework (seed paper section 3.4).

* :func:`photometric_error` -- the image-synthesis error ``alpha * (1 - SSIM) / 2 + (1 - alpha) * |I* - I|``
  per pixel (``alpha = 0.85``); :func:`masked_mean` averages it over valid pixels.
* :func:`left_right_consistency` -- monodepth's left-right disparity consistency.
* :func:`edge_aware_smoothness` -- first-order disparity smoothness, down-weighted at image edges.
* :func:`disparity_regularisation` -- ``L_reg``: the paper names a depth regulariser without defining it;
  ours is the mean width-normalised disparity (an L1 pull towards far depth where the photometric terms
  are silent, e.g. occluded or textureless pixels).
* :func:`pose_consistency` -- ``L_pc = sum_N ||T' - T||_1`` between TAPE's and F2FPE's pose vectors.
* :func:`gated_pose_consistency` -- not in the paper: ``L_pc`` with, per pair, the estimator whose pose
  explains the images better as the teacher.
* :func:`flow_consistency` -- not in the paper: the distance between the rigid flow of (depth, pose) and the
  measured flow (``LossConfig.rigid_flow``, off by default).
* :func:`log_disparity_l1` -- not in the paper: the relative distance of a disparity to a stereo hint
  (``LossConfig.stereo_hints``, off by default).

All inputs are float tensors; images in [0,1], shapes in each docstring.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from model.warping import warp_by_disparity

SSIM_C1 = 0.01**2
SSIM_C2 = 0.03**2


def ssim(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Structural similarity map ``(B,C,H,W)`` of two images ``(B,C,H,W)`` over 3x3 windows (reflection padded).

    Equals 1 where the images agree.
    """
    x = F.pad(x, (1, 1, 1, 1), mode="reflect")
    y = F.pad(y, (1, 1, 1, 1), mode="reflect")
    mu_x = F.avg_pool2d(x, 3, 1)
    mu_y = F.avg_pool2d(y, 3, 1)
    sigma_x = F.avg_pool2d(x * x, 3, 1) - mu_x**2
    sigma_y = F.avg_pool2d(y * y, 3, 1) - mu_y**2
    sigma_xy = F.avg_pool2d(x * y, 3, 1) - mu_x * mu_y
    numerator = (2 * mu_x * mu_y + SSIM_C1) * (2 * sigma_xy + SSIM_C2)
    denominator = (mu_x**2 + mu_y**2 + SSIM_C1) * (sigma_x + sigma_y + SSIM_C2)
    return numerator / denominator


def photometric_error(synthesised: torch.Tensor, target: torch.Tensor, alpha: float = 0.85) -> torch.Tensor:
    """Per-pixel image-synthesis error ``(B,1,H,W)`` between ``(B,C,H,W)`` images, averaged over channels."""
    synthesised, target = synthesised.float(), target.float()
    structure = ((1.0 - ssim(synthesised, target)) / 2.0).clamp(0.0, 1.0)
    appearance = (synthesised - target).abs()
    return (alpha * structure + (1.0 - alpha) * appearance).mean(dim=1, keepdim=True)


def masked_mean(values: torch.Tensor, mask: torch.Tensor | None = None, per_item: bool = False) -> torch.Tensor:
    """Mean of ``values (B,1,H,W)`` over pixels where ``mask (B,1,H,W)`` is 1 (all pixels when None): a
    scalar, or with ``per_item`` one mean per batch item ``(B,)``."""
    dims = (1, 2, 3) if per_item else tuple(range(values.dim()))
    if mask is None:
        return values.mean(dim=dims)
    return (values * mask).sum(dim=dims) / mask.sum(dim=dims).clamp_min(1.0)


def left_right_consistency(disp_left: torch.Tensor, disp_right: torch.Tensor) -> torch.Tensor:
    """Monodepth's left-right consistency of width-normalised disparities ``(B,1,H,W)`` (scalar).

    The right disparity seen from the left view, ``d_R(x - d_L(x))``, should equal ``d_L(x)``, and the left
    disparity seen from the right view, ``d_L(x + d_R(x))``, should equal ``d_R(x)``.
    """
    width = disp_left.shape[-1]
    right_in_left, _ = warp_by_disparity(disp_right, -disp_left * width)
    left_in_right, _ = warp_by_disparity(disp_left, disp_right * width)
    return (right_in_left - disp_left).abs().mean() + (left_in_right - disp_right).abs().mean()


def edge_aware_smoothness(disp: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
    """Edge-aware smoothness of ``disp (B,1,H,W)`` given ``image (B,3,H,W)`` at the same size (scalar).

    The disparity is divided by its per-image mean first (monodepth2) so the term cannot be lowered by
    shrinking the disparity; gradients are weighted by ``exp(-|dI|)``.
    """
    disp = disp / disp.mean(dim=(2, 3), keepdim=True).clamp_min(1e-7)
    dx = (disp[..., :, 1:] - disp[..., :, :-1]).abs()
    dy = (disp[..., 1:, :] - disp[..., :-1, :]).abs()
    ix = (image[..., :, 1:] - image[..., :, :-1]).abs().mean(1, keepdim=True)
    iy = (image[..., 1:, :] - image[..., :-1, :]).abs().mean(1, keepdim=True)
    return (dx * torch.exp(-ix)).mean() + (dy * torch.exp(-iy)).mean()


def disparity_regularisation(disp: torch.Tensor) -> torch.Tensor:
    """``L_reg``: mean width-normalised disparity of ``disp (B,C,H,W)`` (scalar)."""
    return disp.mean()


def pose_consistency(poses_tape: torch.Tensor, poses_pair: torch.Tensor, reduction: str = "sum") -> torch.Tensor:
    """``L_pc``: L1 norm of the pose-vector difference between TAPE and F2FPE.

    Both inputs ``(B,N,6)`` are ``T_t_t1`` vectors for the same pairs. ``reduction="sum"`` is the paper's
    ``sum_N ||T' - T||_1`` (mean over the batch); ``"mean"`` also divides by the ``6 N`` elements.
    """
    per_window = (poses_tape - poses_pair).abs().sum(dim=(1, 2))
    if reduction == "mean":
        per_window = per_window / (poses_tape.shape[1] * poses_tape.shape[2])
    elif reduction != "sum":
        raise ValueError(f"reduction must be 'sum' or 'mean', got {reduction!r}")
    return per_window.mean()


def gated_pose_consistency(poses_tape: torch.Tensor, poses_pair: torch.Tensor, tape_better: torch.Tensor,
                           reduction: str = "sum") -> torch.Tensor:
    """:func:`pose_consistency` with a teacher per pair (beyond the paper): where ``tape_better (B,N)`` is
    True, F2FPE's pose is pulled towards TAPE's and TAPE's side carries no gradient; elsewhere TAPE's pose is
    pulled towards F2FPE's. The value equals the ungated term's; only the gradients differ."""
    if tape_better.shape != poses_tape.shape[:2]:
        raise ValueError(f"tape_better must be (B,N) = {tuple(poses_tape.shape[:2])}, got {tuple(tape_better.shape)}")
    better = tape_better.unsqueeze(-1)
    tape_side = torch.where(better, poses_tape.detach(), poses_tape)
    pair_side = torch.where(better, poses_pair, poses_pair.detach())
    return pose_consistency(tape_side, pair_side, reduction)


def flow_consistency(rigid: torch.Tensor, measured: torch.Tensor, valid: torch.Tensor,
                     norm_px: float) -> torch.Tensor:
    """Mean end-point distance between a rigid flow (from depth and pose) and a measured flow, both
    ``(B,2,H,W)`` pixels, over ``valid (B,1,H,W)`` pixels, in units of ``norm_px`` pixels (scalar)."""
    distance = (rigid.float() - measured.float()).norm(dim=1, keepdim=True) / norm_px
    return masked_mean(distance, valid)


def log_disparity_l1(disp: torch.Tensor, hint: torch.Tensor, use: torch.Tensor) -> torch.Tensor:
    """Mean over all pixels of ``use * |log disp - log hint|``: the pixels where ``use`` is 0 count as 0, so the
    term weighs as much as the share of pixels it is used on. All ``(B,C,H,W)``; disparities positive where
    used (any common unit); ``use`` carries no gradient (scalar)."""
    used = use.detach() > 0
    safe_hint = torch.where(used, hint, torch.ones_like(hint))
    distance = (disp.float().clamp_min(1e-7).log() - safe_hint.float().log()).abs()
    return torch.where(used, distance, torch.zeros_like(distance)).mean()
