"""The training objective: one forward pass of the framework over a batch of windows and its losses.

For a window of ``n`` frames (``N = n - 1`` pairs) and a batch of ``B`` windows:

* DepthNet reads every left image; its left/right inverse depths give the **stereo** syntheses (left from
  right, right from left), the left-right consistency, smoothness and regularisation terms, at every scale
  (each scale against images area-downsampled to it, as in monodepth; the finer monodepth2 variant that
  upsamples every scale to the input costs three times as much on a CPU).
* The pair network (F2FPE or a Baseline) reads every pair in **both directions**, ``(t, t+1)`` and
  ``(t+1, t)`` (``backward_pairs``; else only forward, and the backward pose is the forward one inverted):
  its pose ``T_a_b`` and the depth of frame ``b`` synthesise frame ``b`` from frame ``a`` (**pose**
  synthesis); its final flow ``F_{a->b}`` synthesises frame ``a`` from frame ``b`` (**flow** synthesis).
  A trainable IFG (PWC-Net) gets the flow synthesis on its own flow too.
* TAPE reads the window's DF-Groups (left inverse depth of t and t+1, forward flow) and predicts the
  window's forward poses; ``L_pc`` ties them to the pair network's (``pose_consistency_gated``, beyond the
  paper: per pair, only the estimator whose pose explains the images worse is pulled), and
  (``tape_synthesis``) they also synthesise frame t+1 from frame t.
* Beyond the paper, off unless ``rigid_flow > 0``: the rigid flow of each pair's pose and its first frame's
  depth is pulled towards the IFG's flow (:func:`model.losses.flow_consistency`); with ``rigid_flow_tape``
  TAPE's poses get the same term.

``L_all = L_is + l_pc L_pc + l_sm L_sm + l_lr L_lr + l_reg L_reg`` with ``L_is`` the sum of the synthesis
terms (each averaged over its scales). Stage ``depth`` keeps only the stereo terms.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
import torch.nn.functional as F

from model.geometry_torch import pose_vector_to_matrix, rotation_angle, se3_inverse
from model.losses import (disparity_regularisation, edge_aware_smoothness, flow_consistency, gated_pose_consistency,
                          left_right_consistency, log_disparity_l1, masked_mean, photometric_error, pose_consistency)
from model.networks.depth_net import disparity_to_depth
from model.networks.framework import VOFramework, flow_scale_px
from model.networks.tape import make_df_groups
from model.training.config import LossConfig
from model.warping import resize_flow, rigid_flow, scale_intrinsics, warp_by_disparity, warp_by_flow, warp_by_pose


@dataclass
class Batch:
    """A batch of training windows (tensors on the training device).

    Attributes:
        left, right: ``(B,n,3,H,W)`` float images in [0,1] at the network input size.
        K: ``(B,3,3)`` intrinsics at the network input size, pixels.
        baseline_m: ``(B,)`` stereo baselines, metres.
        T_gt: ``(B,n-1,4,4)`` ground-truth ``T_t_t1`` of each pair, or ``None``.
        hints: ``(B,n,2,H,W)`` stereo hints of the left and right views (width-normalised disparity, NaN:
            none; :mod:`model.training.stereo_hints`), or ``None``.
        pose_hints: ``(B,n-1,4,4)`` the classical estimator's ``T_t_t1`` of each pair (metres, NaN: none;
            :mod:`model.training.pose_hints`), or ``None``.
    """

    left: torch.Tensor
    right: torch.Tensor
    K: torch.Tensor
    baseline_m: torch.Tensor
    T_gt: torch.Tensor | None = None
    hints: torch.Tensor | None = None
    pose_hints: torch.Tensor | None = None

    def to(self, device: torch.device) -> "Batch":
        move = (lambda t: None if t is None else t.to(device, non_blocking=True))
        return Batch(move(self.left), move(self.right), move(self.K), move(self.baseline_m), move(self.T_gt),
                     move(self.hints), move(self.pose_hints))


@dataclass
class ObjectiveOutput:
    """Result of :func:`framework_losses`.

    Attributes:
        total: the scalar loss to back-propagate.
        terms: each term's value (floats, for the log).
        poses: ``(B,N,6)`` the pair network's forward ``T_t_t1`` vectors (detached), ``None`` in stage depth.
    """

    total: torch.Tensor
    terms: dict[str, float] = field(default_factory=dict)
    poses: torch.Tensor | None = None


def synthesis_error(synthesised: torch.Tensor, target: torch.Tensor, unwarped: torch.Tensor | None,
                    cfg: LossConfig, valid: torch.Tensor | None = None) -> torch.Tensor:
    """Mean photometric error of a synthesis over ``valid (P,1,H,W)`` pixels (all when None); with
    ``automask``, pixels the unwarped source explains better than the synthesis are left out too (monodepth2's
    auto-mask)."""
    error = photometric_error(synthesised, target, cfg.alpha)
    mask = None if valid is None else valid.detach().to(error.dtype)
    if cfg.automask and unwarped is not None:
        identity = photometric_error(unwarped, target, cfg.alpha)
        better = (error < identity).to(error.dtype)
        mask = better if mask is None else mask * better
    return masked_mean(error, mask)


def image_pyramid(images: torch.Tensor, num_scales: int) -> list[torch.Tensor]:
    """``images (P,C,H,W)`` and their area-downsampled versions at ``1/2^s``, ``s = 0..num_scales-1``."""
    pyramid = [images]
    for _ in range(1, num_scales):
        pyramid.append(F.avg_pool2d(pyramid[-1], 2))
    return pyramid


FAR_FIELD_DEPTH_M = 1e5
"""Depth given to far-field pixels (``LossConfig.far_disparity_px``): a metre of camera motion moves them by
about 1e-5 of the focal length, so they move by the rotation alone."""


def with_far_field(depth: torch.Tensor, disparity: torch.Tensor, far_disparity: float | None) -> torch.Tensor:
    """``depth (P,1,h,w)`` metres with the pixels whose ``disparity`` (same shape and any unit) is below
    ``far_disparity`` (same unit; None: none) put at ``FAR_FIELD_DEPTH_M``; those pixels carry no gradient."""
    if far_disparity is None:
        return depth
    return torch.where(disparity.detach() < far_disparity, torch.full_like(depth, FAR_FIELD_DEPTH_M), depth)


def _warp_depth(disp: torch.Tensor, fx: torch.Tensor, baseline_m: torch.Tensor,
                far_disp: float | None) -> torch.Tensor:
    """Metric depth ``(P,1,h,w)`` of width-normalised disparity ``disp (P,1,h,w)`` (``fx (P,)`` pixels at this
    scale, ``baseline_m (P,)``) for the pose warps, with the pixels below ``far_disp`` (width-normalised; None:
    none) in the far field (:func:`with_far_field`)."""
    return with_far_field(disparity_to_depth(disp, fx, baseline_m, disp.shape[-1]), disp, far_disp)


def _far_disparity(cfg: LossConfig, width: int) -> float | None:
    """``LossConfig.far_disparity_px`` as a width-normalised disparity for a ``width``-pixel network input."""
    return None if cfg.far_disparity_px is None else cfg.far_disparity_px / width


def _pose_synthesis(sources: list[torch.Tensor], targets: list[torch.Tensor], target_disps: list[torch.Tensor],
                    T_source_target: torch.Tensor, K: torch.Tensor, baseline_m: torch.Tensor,
                    cfg: LossConfig, used: list[torch.Tensor] | None = None) -> torch.Tensor:
    """Pose synthesis term of the targets from the sources, averaged over the scales.

    ``sources``/``targets``: image pyramids (``(P,3,H/2^s,W/2^s)`` per scale); ``target_disps``: the
    target's left disparity ``(P,1,H/2^s,W/2^s)`` per scale; ``T_source_target (P,4,4)``; ``K`` at scale 0;
    ``used``: per scale, the target pixels the term is taken over (``(P,1,h,w)`` bool; None: all).
    """
    total = 0.0
    far_disp = _far_disparity(cfg, sources[0].shape[-1])
    for s, (source, target, disp) in enumerate(zip(sources, targets, target_disps)):
        K_s = scale_intrinsics(K, 0.5**s)
        depth = _warp_depth(disp, K_s[:, 0, 0], baseline_m, far_disp)
        synthesised, valid = warp_by_pose(source, depth, T_source_target, K_s)
        mask = valid if cfg.pose_in_view_only else None
        if used is not None:
            mask = used[s].to(valid.dtype) if mask is None else mask * used[s].to(valid.dtype)
        total = total + synthesis_error(synthesised, target, source, cfg, mask)
    return total / len(target_disps)


def first_pose_explains_better(source: torch.Tensor, target: torch.Tensor, target_disp: torch.Tensor,
                                T_first: torch.Tensor, T_second: torch.Tensor, K: torch.Tensor,
                                baseline_m: torch.Tensor, cfg: LossConfig,
                                used: torch.Tensor | None = None) -> torch.Tensor:
    """Per pair, whether pose ``T_first`` synthesises ``target`` from ``source`` with a lower mean photometric
    error than ``T_second`` (``(P,)`` bool, no gradient).

    ``source``/``target`` ``(P,3,H,W)`` scale-0 images, ``target_disp (P,1,H,W)`` the target's left
    disparity, both poses ``T_source_target (P,4,4)``, ``K (P,3,3)``, ``baseline_m (P,)``; both errors are
    taken over the same pixels: those both syntheses keep in view and ``used (P,1,H,W)`` (None: all).
    """
    with torch.no_grad():
        depth = _warp_depth(target_disp.detach(), K[:, 0, 0], baseline_m, _far_disparity(cfg, source.shape[-1]))
        errors, mask = [], None if used is None else used.float()
        for T in (T_first, T_second):
            synthesised, valid = warp_by_pose(source, depth, T.detach(), K)
            errors.append(photometric_error(synthesised, target, cfg.alpha))
            mask = valid.float() if mask is None else mask * valid.float()
        return masked_mean(errors[0], mask, per_item=True) < masked_mean(errors[1], mask, per_item=True)


def _flow_synthesis(flows: list[torch.Tensor], img0: list[torch.Tensor], img1: list[torch.Tensor],
                    cfg: LossConfig) -> torch.Tensor:
    """Flow synthesis term: ``img0`` from ``img1`` (pyramids) with each scale's ``F_{0->1}``, averaged."""
    total = 0.0
    for flow, target, source in zip(flows, img0, img1):
        flow = resize_flow(flow.float(), tuple(target.shape[-2:]))
        total = total + synthesis_error(warp_by_flow(source, flow), target, source, cfg)
    return total / len(flows)


def _rigid_flow_term(first_disp: torch.Tensor, measured: torch.Tensor, pose: torch.Tensor, K: torch.Tensor,
                     baseline_m: torch.Tensor, norm_px: float, cfg: LossConfig,
                     used: torch.Tensor | None = None) -> torch.Tensor:
    """``LossConfig.rigid_flow``'s term for ``R`` directed pairs.

    ``first_disp (R,1,H,W)`` scale-0 disparity of each pair's first frame (detached here); ``measured
    (R,2,H,W)`` each pair's flow ``F_{first->second}``; ``pose (R,6)`` each pair's ``T_first_second``;
    ``K (R,3,3)``, ``baseline_m (R,)``; ``cfg.rigid_flow_max_px``: pixels whose rigid flow is longer are left out
    (None: none); ``cfg.far_disparity_px``: far-field pixels move by the rotation alone; ``used (R,1,H,W)``
    bool: the first-frame pixels the term is taken over (None: all).
    """
    first_disp = first_disp.detach()
    depth = _warp_depth(first_disp, K[:, 0, 0], baseline_m, _far_disparity(cfg, first_disp.shape[-1]))
    rigid, valid = rigid_flow(depth, se3_inverse(pose_vector_to_matrix(pose)), K)
    if cfg.rigid_flow_max_px is not None:
        valid = valid * (rigid.detach().norm(dim=1, keepdim=True) <= cfg.rigid_flow_max_px).to(valid.dtype)
    if used is not None:
        valid = valid * used.to(valid.dtype)
    return flow_consistency(rigid, measured, valid, norm_px)


STEREO_HINT_MIN_PX = 1.0
"""Stereo hints under this many pixels of disparity at the network input are left out (``LossConfig.stereo_hints``):
a matcher reads so small a disparity with a large relative error (100 m at the ``cpu`` preset's 96x320)."""


def hint_pyramid(hints: torch.Tensor, num_scales: int) -> list[torch.Tensor]:
    """Stereo hints ``(P,C,H,W)`` (width-normalised, NaN: none) at ``1/2^s``, ``s = 0..num_scales-1``: hints under
    ``STEREO_HINT_MIN_PX`` pixels at scale 0 are dropped, and a coarser pixel is the mean of its four finer
    ones when all four have a hint (NaN otherwise)."""
    width = hints.shape[-1]
    known = (torch.isfinite(hints) & (hints * width >= STEREO_HINT_MIN_PX)).float()
    value = torch.where(known > 0, hints, torch.zeros_like(hints))
    pyramid = [torch.where(known > 0, value, torch.full_like(value, float("nan")))]
    for _ in range(1, num_scales):
        value, known = F.avg_pool2d(value, 2), F.avg_pool2d(known, 2)
        known = (known >= 1.0).float()
        pyramid.append(torch.where(known > 0, value, torch.full_like(value, float("nan"))))
    return pyramid


def _with_hints(disp: torch.Tensor, hint: torch.Tensor) -> torch.Tensor:
    """``disp`` with the pixels of ``hint`` (same shape, NaN: none) that have one replaced by it."""
    return torch.where(torch.isfinite(hint), hint, disp)


def hinted_or_far(disp: torch.Tensor, hint: torch.Tensor, far_disp: float | None) -> torch.Tensor:
    """``LossConfig.pose_hinted_pixels_only``'s pixels: bool, same shape as the width-normalised ``disp`` and
    ``hint`` (NaN: none), True where there is a hint or ``disp`` is below ``far_disp`` (None: no far field)."""
    hinted = torch.isfinite(hint)
    return hinted if far_disp is None else hinted | (disp.detach() < far_disp)


def _stereo_hint_term(disps: list[torch.Tensor], hints: torch.Tensor, left: torch.Tensor,
                      right: torch.Tensor) -> torch.Tensor:
    """``LossConfig.stereo_hints``'s term: DepthNet's disparities ``disps`` (per scale ``(P,2,h,w)``) against
    the hints ``(P,2,H,W)`` (width-normalised, NaN: none) of the scale-0 images ``left``/``right``
    ``(P,3,H,W)``, over the pixels where the hint's stereo synthesis beats DepthNet's scale-0 one; averaged
    over the scales and the two views."""
    height, width = hints.shape[-2:]
    (hint,) = hint_pyramid(hints, 1)
    known = torch.isfinite(hint)
    hint = torch.where(known, hint, torch.zeros_like(hint))
    with torch.no_grad():
        own = disps[0].detach().float()
        use = []
        for view, (target, source, sign) in enumerate(((left, right, -1.0), (right, left, 1.0))):
            errors = [photometric_error(warp_by_disparity(source, sign * d[:, view:view + 1] * width)[0], target)
                      for d in (own, hint)]
            use.append(known[:, view:view + 1] & (errors[1] < errors[0]))
        use = torch.cat(use, dim=1).float()
    total = 0.0
    for disp in disps:
        disp = F.interpolate(disp.float(), size=(height, width), mode="bilinear", align_corners=False)
        total = total + log_disparity_l1(disp, hint, use)  # both views weigh alike: same pixel count
    return total / len(disps)


def pose_hint_term(pose: torch.Tensor, T_hint: torch.Tensor, rotation_m_per_rad: float) -> torch.Tensor:
    """``LossConfig.pose_hints``'s term: pose vectors ``(P,6)`` of ``T_t_t1`` against hints ``(P,4,4)`` (NaN
    rows: none). With the error ``E = inv(T_hint) @ T_pred``, the mean over hinted pairs of the L1 norm of its
    translation (metres) plus ``rotation_m_per_rad`` times the L1 norm of its rotation vector (radians, from
    the antisymmetric part: exact to second order, and the errors are a fraction of a degree). 0 without a
    hinted pair."""
    hinted = torch.isfinite(T_hint).flatten(1).all(dim=1)
    if not bool(hinted.any()):
        return pose.sum() * 0.0
    error = se3_inverse(T_hint[hinted]) @ pose_vector_to_matrix(pose[hinted])
    R = error[:, :3, :3]
    rotation = 0.5 * torch.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], dim=-1)
    return (error[:, :3, 3].abs().sum(dim=-1) + rotation_m_per_rad * rotation.abs().sum(dim=-1)).mean()


def stereo_terms(disps: list[torch.Tensor], lefts: list[torch.Tensor], rights: list[torch.Tensor],
                 cfg: LossConfig, hints: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """Stereo synthesis, left-right, smoothness and regularisation terms for DepthNet outputs ``disps``
    (per scale ``(P,2,h,w)``) of the image pyramids ``lefts``/``rights`` (same sizes), averaged over scales;
    with ``cfg.stereo_hints`` above 0, also the stereo-hint term of ``hints (P,2,H,W)`` (required then)."""
    stereo = lr = smooth = reg = 0.0
    for s, (disp, left, right) in enumerate(zip(disps, lefts, rights)):
        disp = disp.float()
        width = disp.shape[-1]
        d_left, d_right = disp[:, :1], disp[:, 1:]
        left_hat, _ = warp_by_disparity(right, -d_left * width)
        right_hat, _ = warp_by_disparity(left, d_right * width)
        stereo = stereo + synthesis_error(left_hat, left, None, cfg) + synthesis_error(right_hat, right, None, cfg)
        lr = lr + left_right_consistency(d_left, d_right)
        smooth = smooth + (edge_aware_smoothness(d_left, left) + edge_aware_smoothness(d_right, right)) / 2**s
        reg = reg + disparity_regularisation(disp)
    n = len(disps)
    terms = {"stereo": stereo / n, "left_right": lr / n, "smoothness": smooth / n, "regularisation": reg / n}
    if cfg.stereo_hints > 0.0:
        if hints is None:
            raise ValueError("LossConfig.stereo_hints is on but the batch has no stereo hints")
        terms["stereo_hint"] = _stereo_hint_term(disps, hints, lefts[0], rights[0])
    return terms


def stereo_weights(cfg: LossConfig) -> dict[str, float]:
    """The weight of each of :func:`stereo_terms`' terms in the training objective."""
    return {"stereo": 1.0, "smoothness": cfg.smoothness, "left_right": cfg.left_right,
            "regularisation": cfg.regularisation, "stereo_hint": cfg.stereo_hints}


def _pair_pyramids(frame_pyramid: list[torch.Tensor], b: int, n: int) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    """Directed pairs from per-frame pyramids (``(b*n,3,h,w)`` per scale): first images and second images,
    forward pairs ``(t, t+1)`` first, then backward pairs ``(t+1, t)``, each ``(2*b*(n-1),3,h,w)``."""
    first, second = [], []
    for level in frame_pyramid:
        frames = level.reshape(b, n, *level.shape[1:])
        img_t, img_t1 = frames[:, :-1].flatten(0, 1), frames[:, 1:].flatten(0, 1)
        first.append(torch.cat([img_t, img_t1]))
        second.append(torch.cat([img_t1, img_t]))
    return first, second


def framework_losses(net: VOFramework, batch: Batch, cfg: LossConfig, stage: str,
                     pc_factor: float = 1.0) -> ObjectiveOutput:
    """Forward ``net`` on ``batch`` and compute the losses of ``stage`` (``depth`` or ``full``); ``l_pc`` is
    scaled by ``pc_factor`` (the schedule's warm-up)."""
    b, n = batch.left.shape[:2]
    h, w = batch.left.shape[-2:]
    pairs = n - 1
    left = batch.left.flatten(0, 1)
    right = batch.right.flatten(0, 1)
    disps = net.depth_net(left)[: cfg.num_scales]
    scales = len(disps)
    left_pyramid = image_pyramid(left, scales)
    hints = None if batch.hints is None else batch.hints.flatten(0, 1)
    terms = stereo_terms(disps, left_pyramid, image_pyramid(right, scales), cfg, hints)
    weights = stereo_weights(cfg)
    total = sum(weights[name] * value for name, value in terms.items())
    poses = None
    pose_used = first_used = None  # LossConfig.pose_hinted_pixels_only's pixels
    if stage == "full":
        fwd = b * pairs
        pyr0, pyr1 = _pair_pyramids(left_pyramid, b, n)  # directed pairs: forward (t, t+1) then backward
        K_pairs = batch.K.repeat_interleave(pairs, 0).repeat(2, 1, 1)
        base_pairs = batch.baseline_m.repeat_interleave(pairs).repeat(2)
        run = 2 * fwd if cfg.backward_pairs else fwd
        out = net.pose_net(pyr0[0][:run], pyr1[0][:run], K_pairs[:run], need_flow=True)
        T_fwd = pose_vector_to_matrix(out.pose[:fwd].float())
        T_bwd = pose_vector_to_matrix(out.pose[fwd:].float()) if cfg.backward_pairs else se3_inverse(T_fwd)
        left_disps = [d[:, :1].float().reshape(b, n, 1, *d.shape[-2:]) for d in disps]
        # the pose synthesis of pair (a, b) renders frame b from frame a with b's depth and T_a_b
        target_disps = [torch.cat([d[:, 1:].flatten(0, 1), d[:, :-1].flatten(0, 1)]) for d in left_disps]
        if cfg.pose_depth_detached:
            target_disps = [d.detach() for d in target_disps]
        if cfg.pose_depth_from_hints:
            if hints is None:
                raise ValueError("LossConfig.pose_depth_from_hints is on but the batch has no stereo hints")
            left_hints = [h.reshape(b, n, 1, *h.shape[-2:]) for h in hint_pyramid(hints[:, :1], scales)]
            target_hints = [torch.cat([h[:, 1:].flatten(0, 1), h[:, :-1].flatten(0, 1)]) for h in left_hints]
            if cfg.pose_hinted_pixels_only:
                far_disp = _far_disparity(cfg, w)
                pose_used = [hinted_or_far(d, h, far_disp) for d, h in zip(target_disps, target_hints)]
                first_used = hinted_or_far(left_disps[0], left_hints[0], far_disp)
                first_used = torch.cat([first_used[:, :-1].flatten(0, 1), first_used[:, 1:].flatten(0, 1)])
            target_disps = [_with_hints(d, h) for d, h in zip(target_disps, target_hints)]
            first_left = _with_hints(left_disps[0], left_hints[0])
        else:
            first_left = left_disps[0]
        first_disp = torch.cat([first_left[:, :-1].flatten(0, 1), first_left[:, 1:].flatten(0, 1)])
        norm_px = flow_scale_px(net.config)
        terms["pose"] = _pose_synthesis(pyr0, pyr1, target_disps, torch.cat([T_fwd, T_bwd]), K_pairs, base_pairs,
                                        cfg, pose_used)
        total = total + terms["pose"]
        flow_targets, flow_sources = [p[:run] for p in pyr0], [p[:run] for p in pyr1]
        if out.flows is not None:
            terms["flow"] = _flow_synthesis(out.flows, flow_targets, flow_sources, cfg)
            total = total + terms["flow"]
        if cfg.rigid_flow > 0.0 and out.initial_flow is not None:
            terms["rigid_flow"] = _rigid_flow_term(first_disp[:run], out.initial_flow.detach(), out.pose[:run].float(),
                                                   K_pairs[:run], base_pairs[:run], norm_px, cfg,
                                                   None if first_used is None else first_used[:run])
            total = total + cfg.rigid_flow * terms["rigid_flow"]
        if cfg.pose_hints > 0.0:
            if batch.pose_hints is None:
                raise ValueError("LossConfig.pose_hints is on but the batch has no pose hints")
            T_hint = batch.pose_hints.flatten(0, 1).float()
            if cfg.backward_pairs:
                T_hint = torch.cat([T_hint, se3_inverse(T_hint)])
            terms["pose_hint"] = pose_hint_term(out.pose[:run].float(), T_hint, cfg.pose_hint_rotation_m_per_rad)
            total = total + cfg.pose_hints * terms["pose_hint"]
        if out.initial_flow is not None and out.initial_flow.requires_grad:
            terms["initial_flow"] = _flow_synthesis([out.initial_flow], flow_targets, flow_sources, cfg)
            total = total + terms["initial_flow"]
        poses = out.pose[:fwd].reshape(b, pairs, 6)
        if net.tape is not None:
            flow = out.flows[0] if out.flows is not None else out.initial_flow
            groups = make_df_groups(left_disps[0], flow[:fwd].reshape(b, pairs, 2, h, w).float(),
                                    net.config.depth.max_disp, norm_px)
            if cfg.tape_detach_inputs:
                groups = groups.detach()
            tape_poses = net.tape(groups, batch.K,
                                  poses.detach().float() if net.tape.refines_pair_poses else None).float()
            T_tape = pose_vector_to_matrix(tape_poses.flatten(0, 1))
            if cfg.pose_consistency_gated:
                tape_better = first_pose_explains_better(
                    pyr0[0][:fwd], pyr1[0][:fwd], target_disps[0][:fwd],
                    T_tape, T_fwd, K_pairs[:fwd], base_pairs[:fwd], cfg,
                    None if pose_used is None else pose_used[0][:fwd]).reshape(b, pairs)
                terms["pose_consistency"] = gated_pose_consistency(tape_poses, poses.float(), tape_better,
                                                                   cfg.pose_consistency_reduction)
                terms["tape_teaches_share"] = tape_better.float().mean()
            else:
                terms["pose_consistency"] = pose_consistency(tape_poses, poses.float(),
                                                             cfg.pose_consistency_reduction)
            weight = pc_factor * cfg.pose_consistency_weight(net.config.ablation)
            total = total + weight * terms["pose_consistency"]
            if cfg.rigid_flow > 0.0 and cfg.rigid_flow_tape and out.initial_flow is not None:
                terms["tape_rigid_flow"] = _rigid_flow_term(first_disp[:fwd], out.initial_flow[:fwd].detach(),
                                                            tape_poses.flatten(0, 1), K_pairs[:fwd],
                                                            base_pairs[:fwd], norm_px, cfg,
                                                            None if first_used is None else first_used[:fwd])
                total = total + cfg.rigid_flow * terms["tape_rigid_flow"]
            if cfg.tape_synthesis:
                tape_disps = [t[:fwd].detach() if cfg.tape_detach_inputs else t[:fwd] for t in target_disps]
                terms["tape_pose"] = _pose_synthesis([p[:fwd] for p in pyr0], [p[:fwd] for p in pyr1],
                                                     tape_disps, T_tape, K_pairs[:fwd], base_pairs[:fwd], cfg,
                                                     None if pose_used is None else [u[:fwd] for u in pose_used])
                total = total + terms["tape_pose"]
        poses = poses.detach()
    terms = {k: float(v.detach()) for k, v in terms.items()}
    terms["total"] = float(total.detach())
    return ObjectiveOutput(total=total, terms=terms, poses=poses)


def pose_errors(poses: torch.Tensor, T_gt: torch.Tensor) -> dict[str, float]:
    """Mean translation error (m) and rotation error (deg) of predicted ``T_t_t1`` vectors ``(B,N,6)`` against
    ground truth ``(B,N,4,4)``: the norm of the translation part and the angle of ``inv(T_gt) @ T_pred``."""
    T_pred = pose_vector_to_matrix(poses.double())
    error = se3_inverse(T_gt.double()) @ T_pred
    return {
        "translation_error_m": float(error[..., :3, 3].norm(dim=-1).mean()),
        "rotation_error_deg": float(torch.rad2deg(rotation_angle(error[..., :3, :3])).mean()),
    }
