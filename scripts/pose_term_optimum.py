"""The pose each pair's photometric pose term prefers, in all six degrees of freedom, on direct and mirrored pairs.

On moving pairs of a held-out kitti-like drive (every 8th pair over 0.5 m, at the checkpoint's input size), frame
t+1 is synthesised from frame t as the training objective's scale-0 pose term does (SSIM + L1), with the
checkpoint's DepthNet depth of frame t+1, the renderer's exact depth, or DepthNet's depth with the stereo hints'
depth wherever a pixel has one (``--hint-depth``, as ``LossConfig.pose_depth_from_hints`` trains). Starting from the true step, L-BFGS moves
each pair's pose to the term's minimum; the mean offset (Euler angles about x, y, z, i.e. pitch, yaw, roll, in
deg/frame, and translation in m/frame) is the bias the term teaches the pose network.

``--hinted-pixels-only`` leaves out the pixels that have no hint and are not in the far field (the left border
of a left view, where the right camera does not see, and the occluded strips left of foreground objects).

``--term rigid-flow`` searches the rigid-flow term instead (``LossConfig.rigid_flow``): the end-point distance
between the rigid flow of frame t's depth under the pose and the checkpoint's IFG (DIS) flow from t to t+1.

The same is done on the mirrored pairs (``model.mirror``: flipped images, the flipped right camera as the left
one, ``cx' = W - 1 - cx``), as half the ``cpu`` preset's training windows are. A network that cannot tell the
two kinds apart learns their mean offset; one that can learns each. The printed mean is therefore the bias a
mirrored-window network keeps whatever the scene: yaw, roll and x translation biases that come from the
scene's layout cancel in it, those that come from the rig do not.

    python scripts/pose_term_optimum.py --checkpoint default --seed 1 [--far-disparity-px 1.5]
        [--exact-depth | --hint-depth [--hinted-pixels-only]] [--term rigid-flow]

About a minute per variant on 2 cores after rendering the sampled frames (under a minute).
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from model.geometry_torch import matrix_to_euler, pose_vector_to_matrix
from model.inference import _network_image
from model.losses import flow_consistency, photometric_error
from model.mirror import mirrored_intrinsics, mirrored_motion_from_left
from model.networks.dis_flow import DISFlow
from model.networks.framework import flow_scale_px
from model.training.objective import hint_pyramid
from model.training.stereo_hints import stereo_hints
from model.warping import rigid_flow, warp_by_pose

from photometric_pitch_probe import SKY_DEPTH_M, far_field_metric_depth, probe_drive

PERTURBATION_UNITS = torch.tensor([1e-3] * 3 + [1e-2] * 3)
"""Optimiser units of the pose offset: mrad for the angles, cm for the translation (similar curvatures)."""


def _optimum(per_pair_loss, T_source_target: torch.Tensor) -> torch.Tensor:
    """Each pair's offset ``(P,6)`` (Euler x, y, z rad; translation m) from ``T_source_target (P,4,4)`` to the
    minimum of ``per_pair_loss(T (P,4,4)) -> (P,)``."""
    offset = torch.zeros(len(T_source_target), 6, requires_grad=True)
    optimiser = torch.optim.LBFGS([offset], lr=0.5, max_iter=60, line_search_fn="strong_wolfe")

    def closure() -> torch.Tensor:
        optimiser.zero_grad()
        loss = per_pair_loss(T_source_target @ pose_vector_to_matrix(offset * PERTURBATION_UNITS)).sum()
        loss.backward()  # the pairs are independent: the sum's gradient is each pair's own
        return loss

    for _ in range(3):
        optimiser.step(closure)
    T_offset = pose_vector_to_matrix(offset.detach() * PERTURBATION_UNITS)
    return torch.cat([matrix_to_euler(T_offset[:, :3, :3]), T_offset[:, :3, 3]], dim=1)


def term_optimum(source: torch.Tensor, target: torch.Tensor, target_depth: torch.Tensor,
                 T_source_target: torch.Tensor, K: torch.Tensor, alpha: float,
                 used: torch.Tensor | None = None) -> torch.Tensor:
    """:func:`_optimum` of the synthesis error of ``target (P,3,H,W)`` from ``source`` with ``target_depth
    (P,1,H,W)`` metres; ``K (3,3)`` pixels; over the pixels of ``used (P,1,H,W)`` (None: all)."""
    K = K.expand(len(source), 3, 3)
    weight = torch.ones_like(target_depth) if used is None else used.to(target_depth.dtype)

    def loss(T: torch.Tensor) -> torch.Tensor:
        synthesised, _ = warp_by_pose(source, target_depth, T, K)
        error = photometric_error(synthesised, target, alpha) * weight
        return error.sum(dim=(1, 2, 3)) / weight.sum(dim=(1, 2, 3)).clamp_min(1.0)

    return _optimum(loss, T_source_target)


def rigid_flow_optimum(source_depth: torch.Tensor, measured: torch.Tensor, T_source_target: torch.Tensor,
                       K: torch.Tensor, norm_px: float, used: torch.Tensor | None = None) -> torch.Tensor:
    """:func:`_optimum` of the rigid-flow term: ``source_depth (P,1,H,W)`` metres of each pair's first frame,
    ``measured (P,2,H,W)`` its flow to the second in pixels, ``K (3,3)`` pixels, ``norm_px`` pixels; over the
    pixels of ``used (P,1,H,W)`` (None: all)."""
    K = K.expand(len(source_depth), 3, 3)

    def loss(T: torch.Tensor) -> torch.Tensor:
        rigid, valid = rigid_flow(source_depth, torch.linalg.inv(T), K)
        if used is not None:
            valid = valid * used.to(valid.dtype)
        return torch.stack([flow_consistency(rigid[p:p + 1], measured[p:p + 1], valid[p:p + 1], norm_px)
                            for p in range(len(T))])

    return _optimum(loss, T_source_target)


def _exact(depth_m: np.ndarray, width: int, height: int) -> np.ndarray:
    import cv2

    depth = cv2.resize(depth_m, (width, height), interpolation=cv2.INTER_NEAREST)
    return np.where((depth > 0) & np.isfinite(depth), depth, SKY_DEPTH_M).astype(np.float32)[None]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", default="default")
    parser.add_argument("--seed", type=int, default=1, help="held-out kitti-like seed")
    parser.add_argument("--frames", type=int, default=800)
    parser.add_argument("--far-disparity-px", type=float, default=None,
                        help="DepthNet pixels of smaller disparity (px at the network input) at infinity")
    depth_source = parser.add_mutually_exclusive_group()
    depth_source.add_argument("--exact-depth", action="store_true", help="the renderer's depth instead of DepthNet's")
    depth_source.add_argument("--hint-depth", action="store_true",
                              help="the stereo hints' depth wherever a pixel has one, DepthNet's elsewhere")
    parser.add_argument("--hinted-pixels-only", action="store_true",
                        help="with --hint-depth: leave out the pixels without a hint, save the far field")
    parser.add_argument("--term", choices=("pose", "rigid-flow"), default="pose",
                        help="the photometric pose term, or the rigid-flow term against the IFG's flow")
    args = parser.parse_args()
    rigid = args.term == "rigid-flow"
    estimator, scenario, calib, steps, pairs = probe_drive(args.checkpoint, args.seed, args.frames)
    net, config = estimator._model()
    height, width = config.model.height, config.model.width
    views = {"direct": ([], [], [], []), "mirrored": ([], [], [], [])}
    for i in pairs:
        first, second = scenario.render(i, with_flow=False), scenario.render(i + 1, with_flow=False)
        for kind, (a, a_right, a_depth, b, b_right, b_depth) in (
                ("direct", (first.left, first.right, first.depth_m, second.left, second.right, second.depth_m)),
                ("mirrored", (first.right[:, ::-1], first.left[:, ::-1], first.right_depth_m[:, ::-1],
                              second.right[:, ::-1], second.left[:, ::-1], second.right_depth_m[:, ::-1]))):
            # the pose term reads the second frame's depth, the rigid-flow term the first frame's
            depth_view, depth_right, depth = (a, a_right, a_depth) if rigid else (b, b_right, b_depth)
            views[kind][0].append(_network_image(np.ascontiguousarray(a), width, height))
            views[kind][1].append(_network_image(np.ascontiguousarray(b), width, height))
            views[kind][2].append(_exact(np.ascontiguousarray(depth), width, height))
            if args.hint_depth:
                hint = stereo_hints(np.ascontiguousarray(depth_view), np.ascontiguousarray(depth_right),
                                    width, height)[0]
                views[kind][3].append(hint[None])
    motions = {"direct": steps[pairs], "mirrored": mirrored_motion_from_left(steps[pairs], calib.baseline_m)}
    intrinsics = {"direct": calib.K, "mirrored": mirrored_intrinsics(calib.K, width)}
    depth_label = ("exact depth" if args.exact_depth else
                   "stereo hints' depth, DepthNet's elsewhere" if args.hint_depth else "DepthNet depth")
    if args.far_disparity_px is not None and not args.exact_depth:
        depth_label += f", below {args.far_disparity_px:g} px at infinity"
    if args.hinted_pixels_only:
        if not args.hint_depth:
            parser.error("--hinted-pixels-only needs --hint-depth")
        depth_label += ", unhinted nearer pixels left out"
    ifg = DISFlow(config.model.ifg.dis_preset, config.model.ifg.dis_upsample, config.model.ifg.dis_passes)
    term_label = f"rigid-flow term ({ifg.passes} DIS pass(es))" if rigid else "pose term"
    print(f"{len(pairs)} pairs of kitti-like seed {args.seed}, {term_label}, {depth_label}; "
          "mean offset: pitch, yaw, roll (deg/frame), x, y, z (m/frame)")
    offsets = {}
    for kind, (sources, targets, exact, hints) in views.items():
        source, target = torch.stack(sources), torch.stack(targets)
        used = None
        if args.exact_depth:
            depth = torch.from_numpy(np.stack(exact))
        else:
            with torch.no_grad():
                depth = estimator._metric_depth(net, source if rigid else target, calib)
            if args.hint_depth:
                hint = hint_pyramid(torch.from_numpy(np.stack(hints)), 1)[0]
                disparity = torch.where(torch.isfinite(hint), hint * width, calib.fx * calib.baseline_m / depth)
                depth = calib.fx * calib.baseline_m / disparity
                if args.hinted_pixels_only:
                    far = disparity < (args.far_disparity_px if args.far_disparity_px is not None else 0.0)
                    used = torch.isfinite(hint) | far
            depth = far_field_metric_depth(depth, calib.fx * calib.baseline_m, args.far_disparity_px)
        K = torch.tensor(intrinsics[kind], dtype=torch.float32)
        T = torch.tensor(motions[kind], dtype=torch.float32)
        if rigid:
            with torch.no_grad():
                measured = ifg(source, target)
            offset = rigid_flow_optimum(depth, measured, T, K, flow_scale_px(config.model), used).mean(dim=0).numpy()
        else:
            offset = term_optimum(source, target, depth, T, K, config.loss.alpha, used).mean(dim=0).numpy()
        offsets[kind] = np.concatenate([np.degrees(offset[:3]), offset[3:]])
        print(f"{kind:>9}: " + " ".join(f"{v:+.4f}" for v in offsets[kind]))
    mean = (offsets["direct"] + offsets["mirrored"]) / 2
    print("     mean: " + " ".join(f"{v:+.4f}" for v in mean))


if __name__ == "__main__":
    main()
