"""Where the photometric pose term puts its optimum in pitch, with a checkpoint's DepthNet and with exact depth.

On moving pairs of a held-out kitti-like drive (every 8th pair over 0.5 m, at the checkpoint's input size), frame
t+1 is synthesised from frame t with the true step ``T_t_t1`` turned by a pitch ``delta`` (about the camera's x
axis, in the target frame), using the training objective's synthesis error (SSIM + L1) and either the
checkpoint's DepthNet depth of frame t+1 or the renderer's exact depth. A parabola through the mean error over
``delta`` in [-0.08, 0.08] deg gives the pitch the term prefers: the bias that the term teaches the pose
network, if the network learns this term's optimum.

    python scripts/photometric_pitch_probe.py --checkpoint default --seed 1

Renders the 800-frame drive's sampled frames (under a minute).
"""

from __future__ import annotations

import argparse

import cv2
import numpy as np
import torch

from model.geometry import euler_to_matrix
from model.inference import LearnedEstimator, _network_image
from model.synthetic import make_scenario
from model.synthetic.presets import preset_calibration
from model.training.objective import synthesis_error
from model.warping import warp_by_pose

SKY_DEPTH_M = 1000.0
"""Depth given to pixels the renderer leaves without one (sky)."""


def pitch_optimum_deg(source: torch.Tensor, target: torch.Tensor, target_depth: torch.Tensor,
                      T_source_target: np.ndarray, K: torch.Tensor, loss_config) -> float:
    """The pitch (deg) that minimises the mean synthesis error of ``target (P,3,H,W)`` from ``source`` with
    ``target_depth (P,1,H,W)`` metres, around the steps ``T_source_target (P,4,4)``; ``K (3,3)`` pixels."""
    deltas = np.linspace(-0.08, 0.08, 17)
    errors = []
    for delta in deltas:
        turn = np.eye(4)
        turn[:3, :3] = euler_to_matrix(np.array([np.radians(delta), 0.0, 0.0]))
        T = torch.tensor(np.stack([step @ turn for step in T_source_target]), dtype=torch.float32)
        with torch.no_grad():
            synthesised, _ = warp_by_pose(source, target_depth, T, K.expand(len(T), 3, 3))
            errors.append(float(synthesis_error(synthesised, target, source, loss_config)))
    a, b, _ = np.polyfit(deltas, errors, 2)
    return float(-b / (2.0 * a))


def main() -> None:
    from services.worker.pipeline import default_checkpoint_resolver

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", default="default")
    parser.add_argument("--seed", type=int, default=1, help="held-out kitti-like seed")
    parser.add_argument("--frames", type=int, default=800)
    args = parser.parse_args()
    estimator = LearnedEstimator(default_checkpoint_resolver(args.checkpoint), device="cpu", with_depth=True)
    net, config = estimator._model()
    height, width = config.model.height, config.model.width
    native = preset_calibration("kitti-like")
    scenario = make_scenario("kitti-like", args.frames, args.seed, stops="auto",
                             size=(round(native.height * 0.5), round(native.width * 0.5)))
    calib = scenario.calibration.scaled_to(width, height)
    K = torch.tensor(calib.K, dtype=torch.float32)
    steps = scenario.ground_truth.relative_motions()  # T_t_t1 of pair i
    pairs = [i for i in range(40, args.frames - 40, 8) if np.linalg.norm(steps[i][:3, 3]) > 0.5]
    sources, targets, exact = [], [], []
    for i in pairs:
        first, second = scenario.render(i, with_flow=False), scenario.render(i + 1, with_flow=False)
        sources.append(_network_image(first.left, width, height))
        targets.append(_network_image(second.left, width, height))
        depth = cv2.resize(second.depth_m, (width, height), interpolation=cv2.INTER_NEAREST)
        exact.append(np.where((depth > 0) & np.isfinite(depth), depth, SKY_DEPTH_M).astype(np.float32)[None])
    source, target = torch.stack(sources), torch.stack(targets)
    with torch.no_grad():
        learned = estimator._metric_depth(net, target, calib)
    T_pairs = steps[pairs]
    for label, depth in (("DepthNet", learned), ("exact depth", torch.from_numpy(np.stack(exact)))):
        optimum = pitch_optimum_deg(source, target, depth, T_pairs, K, config.loss)
        print(f"{label}: {len(pairs)} pairs, pitch optimum {optimum:+.4f} deg/frame")


if __name__ == "__main__":
    main()
