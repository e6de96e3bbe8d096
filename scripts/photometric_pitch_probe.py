"""Where the photometric pose term and the rigid-flow term put their optimum in pitch (or roll).

On moving pairs of a held-out kitti-like drive (every 8th pair over 0.5 m, at the checkpoint's input size), the
true step ``T_t_t1`` is turned by an angle ``delta`` about the camera's x axis (pitch) or z axis (roll), in the
target frame, and each term is evaluated as the training objective computes it:

* the photometric pose term: frame t+1 synthesised from frame t (SSIM + L1), with either the checkpoint's
  DepthNet depth of frame t+1 or the renderer's exact depth;
* the rigid-flow term (``LossConfig.rigid_flow``): the end-point distance between the rigid flow of frame t's
  DepthNet depth and the checkpoint's IFG flow (``--dis-passes`` overrides its DIS pass count).

``--far-disparity-px`` puts DepthNet's pixels of smaller disparity at infinity in both terms, as
``LossConfig.far_disparity_px`` does in training.

A parabola ``a * delta**2 + b * delta + c`` through each term's mean over ``delta`` in [-0.08, 0.08] deg gives
the angle it prefers, ``-b / 2a``: the bias that the term teaches the pose network, if the network learns the
term's optimum. The curvatures ``a`` then say where the sum ``pose + w * rigid`` puts its optimum for a
rigid-flow weight ``w`` (printed for a few weights): a first guide to the weight, since training sums the
pose term over four scales and both directions and couples the angle with the other five pose elements.

    python scripts/photometric_pitch_probe.py --checkpoint default --seed 1 [--axis roll] [--dis-passes 2]
        [--far-disparity-px 1.5]

Renders the 800-frame drive's sampled frames (under a minute).
"""

from __future__ import annotations

import argparse

import cv2
import numpy as np
import torch

from model.geometry import euler_to_matrix
from model.inference import LearnedEstimator, _network_image
from model.losses import flow_consistency
from model.networks.dis_flow import DISFlow
from model.networks.framework import flow_scale_px
from model.synthetic import make_scenario
from model.synthetic.presets import preset_calibration
from model.training.objective import synthesis_error, with_far_field
from model.warping import rigid_flow, warp_by_pose

SKY_DEPTH_M = 1000.0
"""Depth given to pixels the renderer leaves without one (sky)."""


AXES = {"pitch": 0, "roll": 2}
"""Euler index (x, y, z) of each probed angle."""
DELTAS_DEG = np.linspace(-0.08, 0.08, 17)


def _turned_steps(T_source_target: np.ndarray, axis: str, delta_deg: float) -> torch.Tensor:
    """``T_source_target (P,4,4)``, each turned by ``delta_deg`` about ``axis`` in the target frame."""
    angles = np.zeros(3)
    angles[AXES[axis]] = np.radians(delta_deg)
    turn = np.eye(4)
    turn[:3, :3] = euler_to_matrix(angles)
    return torch.tensor(np.stack([step @ turn for step in T_source_target]), dtype=torch.float32)


def _parabola(values: list[float]) -> tuple[float, float]:
    """``(curvature a, optimum deg)`` of a parabola through ``values`` over ``DELTAS_DEG``."""
    a, b, _ = np.polyfit(DELTAS_DEG, values, 2)
    return float(a), float(-b / (2.0 * a))


def far_field_metric_depth(depth: torch.Tensor, fx_baseline: float, far_disparity_px: float | None) -> torch.Tensor:
    """``depth (P,1,H,W)`` metres with the pixels of disparity ``fx_baseline / depth`` (px) below
    ``far_disparity_px`` in the far field, as training puts them (None: unchanged)."""
    return with_far_field(depth, fx_baseline / depth, far_disparity_px)


def photometric_parabola(source: torch.Tensor, target: torch.Tensor, target_depth: torch.Tensor,
                         T_source_target: np.ndarray, K: torch.Tensor, loss_config,
                         axis: str) -> tuple[float, float]:
    """Curvature and optimum (deg) of the mean synthesis error of ``target (P,3,H,W)`` from ``source`` with
    ``target_depth (P,1,H,W)`` metres, around the steps ``T_source_target (P,4,4)``; ``K (3,3)`` pixels."""
    errors = []
    for delta in DELTAS_DEG:
        T = _turned_steps(T_source_target, axis, delta)
        with torch.no_grad():
            synthesised, _ = warp_by_pose(source, target_depth, T, K.expand(len(T), 3, 3))
            errors.append(float(synthesis_error(synthesised, target, source, loss_config)))
    return _parabola(errors)


def rigid_flow_parabola(source_depth: torch.Tensor, measured: torch.Tensor, T_source_target: np.ndarray,
                        K: torch.Tensor, norm_px: float, axis: str) -> tuple[float, float]:
    """Curvature and optimum (deg) of the rigid-flow term: ``source_depth (P,1,H,W)`` metres of the flow's first
    frame, ``measured (P,2,H,W)`` pixels, steps ``T_source_target (P,4,4)``, ``K (3,3)``, ``norm_px`` pixels."""
    distances = []
    for delta in DELTAS_DEG:
        T = _turned_steps(T_source_target, axis, delta)
        rigid, valid = rigid_flow(source_depth, torch.linalg.inv(T), K.expand(len(T), 3, 3))
        distances.append(float(flow_consistency(rigid, measured, valid, norm_px)))
    return _parabola(distances)


def probe_drive(checkpoint: str, seed: int, frames: int):
    """The probes' setup: ``(estimator, scenario, calibration at the network size, steps T_t_t1 (N-1,4,4),
    pairs)`` for a checkpoint (path or ``default``) and a held-out kitti-like drive rendered at half size;
    ``pairs``: every 8th pair index over 0.5 m, away from the drive's first and last 40 frames."""
    from services.worker.pipeline import default_checkpoint_resolver

    estimator = LearnedEstimator(default_checkpoint_resolver(checkpoint), device="cpu", with_depth=True)
    _, config = estimator._model()
    native = preset_calibration("kitti-like")
    scenario = make_scenario("kitti-like", frames, seed, stops="auto",
                             size=(round(native.height * 0.5), round(native.width * 0.5)))
    calib = scenario.calibration.scaled_to(config.model.width, config.model.height)
    steps = scenario.ground_truth.relative_motions()  # T_t_t1 of pair i
    pairs = [i for i in range(40, frames - 40, 8) if np.linalg.norm(steps[i][:3, 3]) > 0.5]
    return estimator, scenario, calib, steps, pairs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", default="default")
    parser.add_argument("--seed", type=int, default=1, help="held-out kitti-like seed")
    parser.add_argument("--frames", type=int, default=800)
    parser.add_argument("--axis", choices=sorted(AXES), default="pitch")
    parser.add_argument("--dis-passes", type=int, default=None, help="DIS passes (default: the checkpoint's)")
    parser.add_argument("--far-disparity-px", type=float, default=None,
                        help="DepthNet pixels of smaller disparity (px at the network input) at infinity")
    args = parser.parse_args()
    estimator, scenario, calib, steps, pairs = probe_drive(args.checkpoint, args.seed, args.frames)
    net, config = estimator._model()
    height, width = config.model.height, config.model.width
    K = torch.tensor(calib.K, dtype=torch.float32)
    sources, targets, exact = [], [], []
    for i in pairs:
        first, second = scenario.render(i, with_flow=False), scenario.render(i + 1, with_flow=False)
        sources.append(_network_image(first.left, width, height))
        targets.append(_network_image(second.left, width, height))
        depth = cv2.resize(second.depth_m, (width, height), interpolation=cv2.INTER_NEAREST)
        exact.append(np.where((depth > 0) & np.isfinite(depth), depth, SKY_DEPTH_M).astype(np.float32)[None])
    source, target = torch.stack(sources), torch.stack(targets)
    ifg_config = config.model.ifg
    ifg = DISFlow(ifg_config.dis_preset, ifg_config.dis_upsample,
                  args.dis_passes if args.dis_passes is not None else ifg_config.dis_passes)
    with torch.no_grad():
        fx_baseline = calib.fx * calib.baseline_m
        learned, source_depth = (
            far_field_metric_depth(estimator._metric_depth(net, images, calib), fx_baseline, args.far_disparity_px)
            for images in (target, source))
        measured = ifg(source, target)
    T_pairs = steps[pairs]
    far = "" if args.far_disparity_px is None else f", DepthNet below {args.far_disparity_px:g} px at infinity"
    print(f"{len(pairs)} pairs of kitti-like seed {args.seed}, {args.axis}, {ifg.passes} DIS pass(es){far}")
    curvatures = {}
    for label, depth in (("DepthNet", learned), ("exact depth", torch.from_numpy(np.stack(exact)))):
        a, optimum = photometric_parabola(source, target, depth, T_pairs, K, config.loss, args.axis)
        curvatures.setdefault("pose", (a, optimum))
        print(f"photometric pose term, {label}: optimum {optimum:+.4f} deg/frame, curvature {a:.3g} /deg^2")
    a_rigid, rigid_optimum = rigid_flow_parabola(source_depth, measured, T_pairs, K, flow_scale_px(config.model),
                                                 args.axis)
    print(f"rigid-flow term, DepthNet depth: optimum {rigid_optimum:+.4f} deg/frame, curvature {a_rigid:.3g} /deg^2")
    a_pose, pose_optimum = curvatures["pose"]
    for weight in sorted({0.2, 0.5, 1.0, 2.0, 5.0, config.loss.rigid_flow}):
        combined = (a_pose * pose_optimum + weight * a_rigid * rigid_optimum) / (a_pose + weight * a_rigid)
        print(f"pose + {weight:g} x rigid: optimum {combined:+.4f} deg/frame")


if __name__ == "__main__":
    main()
