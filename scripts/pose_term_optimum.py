"""The pose each pair's photometric pose term prefers, in all six degrees of freedom, on direct and mirrored pairs.

On moving pairs of a held-out kitti-like drive (every 8th pair over 0.5 m, at the checkpoint's input size), frame
t+1 is synthesised from frame t as the training objective's scale-0 pose term does (SSIM + L1), with the
checkpoint's DepthNet depth of frame t+1, the renderer's exact depth, or DepthNet's depth with the stereo hints'
depth wherever a pixel has one (``--hint-depth``, as ``LossConfig.pose_depth_from_hints`` trains). Starting from the true step, L-BFGS moves
each pair's pose to the term's minimum; the mean offset (Euler angles about x, y, z, i.e. pitch, yaw, roll, in
deg/frame, and translation in m/frame) is the bias the term teaches the pose network.

The same is done on the mirrored pairs (``model.mirror``: flipped images, the flipped right camera as the left
one, ``cx' = W - 1 - cx``), as half the ``cpu`` preset's training windows are. A network that cannot tell the
two kinds apart learns their mean offset; one that can learns each. The printed mean is therefore the bias a
mirrored-window network keeps whatever the scene: yaw, roll and x translation biases that come from the
scene's layout cancel in it, those that come from the rig do not.

    python scripts/pose_term_optimum.py --checkpoint default --seed 1 [--far-disparity-px 1.5]
        [--exact-depth | --hint-depth]

About a minute per variant on 2 cores after rendering the sampled frames (under a minute).
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from model.geometry_torch import matrix_to_euler, pose_vector_to_matrix
from model.inference import _network_image
from model.losses import photometric_error
from model.mirror import mirrored_intrinsics, mirrored_motion_from_left
from model.training.objective import hint_pyramid
from model.training.stereo_hints import stereo_hints
from model.warping import warp_by_pose

from photometric_pitch_probe import SKY_DEPTH_M, far_field_metric_depth, probe_drive

PERTURBATION_UNITS = torch.tensor([1e-3] * 3 + [1e-2] * 3)
"""Optimiser units of the pose offset: mrad for the angles, cm for the translation (similar curvatures)."""


def term_optimum(source: torch.Tensor, target: torch.Tensor, target_depth: torch.Tensor,
                 T_source_target: torch.Tensor, K: torch.Tensor, alpha: float) -> torch.Tensor:
    """Each pair's offset ``(P,6)`` (Euler x, y, z rad; translation m) from ``T_source_target (P,4,4)`` to the
    minimum of the synthesis error of ``target (P,3,H,W)`` from ``source`` with ``target_depth (P,1,H,W)`` m."""
    offset = torch.zeros(len(source), 6, requires_grad=True)
    optimiser = torch.optim.LBFGS([offset], lr=0.5, max_iter=60, line_search_fn="strong_wolfe")
    K = K.expand(len(source), 3, 3)

    def closure() -> torch.Tensor:
        optimiser.zero_grad()
        T = T_source_target @ pose_vector_to_matrix(offset * PERTURBATION_UNITS)
        synthesised, _ = warp_by_pose(source, target_depth, T, K)
        loss = photometric_error(synthesised, target, alpha).mean(dim=(1, 2, 3)).sum()  # pairs independent
        loss.backward()
        return loss

    for _ in range(3):
        optimiser.step(closure)
    T_offset = pose_vector_to_matrix(offset.detach() * PERTURBATION_UNITS)
    return torch.cat([matrix_to_euler(T_offset[:, :3, :3]), T_offset[:, :3, 3]], dim=1)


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
    args = parser.parse_args()
    estimator, scenario, calib, steps, pairs = probe_drive(args.checkpoint, args.seed, args.frames)
    net, config = estimator._model()
    height, width = config.model.height, config.model.width
    views = {"direct": ([], [], [], []), "mirrored": ([], [], [], [])}
    for i in pairs:
        first, second = scenario.render(i, with_flow=False), scenario.render(i + 1, with_flow=False)
        for kind, (a, b, b_right, depth) in (
                ("direct", (first.left, second.left, second.right, second.depth_m)),
                ("mirrored", (first.right[:, ::-1], second.right[:, ::-1], second.left[:, ::-1],
                              second.right_depth_m[:, ::-1]))):
            views[kind][0].append(_network_image(np.ascontiguousarray(a), width, height))
            views[kind][1].append(_network_image(np.ascontiguousarray(b), width, height))
            views[kind][2].append(_exact(np.ascontiguousarray(depth), width, height))
            if args.hint_depth:
                hint = stereo_hints(np.ascontiguousarray(b), np.ascontiguousarray(b_right), width, height)[0]
                views[kind][3].append(hint[None])
    motions = {"direct": steps[pairs], "mirrored": mirrored_motion_from_left(steps[pairs], calib.baseline_m)}
    intrinsics = {"direct": calib.K, "mirrored": mirrored_intrinsics(calib.K, width)}
    depth_label = ("exact depth" if args.exact_depth else
                   "stereo hints' depth, DepthNet's elsewhere" if args.hint_depth else "DepthNet depth")
    if args.far_disparity_px is not None and not args.exact_depth:
        depth_label += f", below {args.far_disparity_px:g} px at infinity"
    print(f"{len(pairs)} pairs of kitti-like seed {args.seed}, {depth_label}; "
          "mean offset: pitch, yaw, roll (deg/frame), x, y, z (m/frame)")
    offsets = {}
    for kind, (sources, targets, exact, hints) in views.items():
        source, target = torch.stack(sources), torch.stack(targets)
        if args.exact_depth:
            depth = torch.from_numpy(np.stack(exact))
        else:
            with torch.no_grad():
                depth = estimator._metric_depth(net, target, calib)
            if args.hint_depth:
                hint = hint_pyramid(torch.from_numpy(np.stack(hints)), 1)[0]
                disparity = torch.where(torch.isfinite(hint), hint * width, calib.fx * calib.baseline_m / depth)
                depth = calib.fx * calib.baseline_m / disparity
            depth = far_field_metric_depth(depth, calib.fx * calib.baseline_m, args.far_disparity_px)
        K = torch.tensor(intrinsics[kind], dtype=torch.float32)
        T = torch.tensor(motions[kind], dtype=torch.float32)
        offset = term_optimum(source, target, depth, T, K, config.loss.alpha).mean(dim=0).numpy()
        offsets[kind] = np.concatenate([np.degrees(offset[:3]), offset[3:]])
        print(f"{kind:>9}: " + " ".join(f"{v:+.4f}" for v in offsets[kind]))
    mean = (offsets["direct"] + offsets["mirrored"]) / 2
    print("     mean: " + " ".join(f"{v:+.4f}" for v in mean))


if __name__ == "__main__":
    main()
