"""How much trajectory the IFG's flow can carry: PnP from the flow and the renderer's exact depth.

For every pair of a rendered drive, the left image is shrunk to the ``cpu`` preset's 96x320 input as the
trainer does, the IFG (:class:`model.networks.dis_flow.DISFlow`) measures the flow, and OpenCV's PnP-RANSAC
solves the pose from the exact depth of the first frame's pixels and where the flow moves them. The chained
poses are scored with the KITTI metric, no alignment. A pose network fed this flow cannot be expected to do
better than this (it sees no depth), so the figure separates "the flow is too poor" from "the network has
not learned enough".

    python scripts/flow_pnp_bound.py --preset kitti-like --seed 1 --dis-preset medium --upsample 2

Renders at half the preset's size (as ``tgvo bench accuracy`` does): about a minute per 800-frame drive.
"""

from __future__ import annotations

import argparse

import cv2
import numpy as np
import torch
from tqdm import tqdm

from model.evaluation import evaluate
from model.networks.dis_flow import DISFlow
from model.synthetic import make_scenario
from model.synthetic.presets import preset_calibration
from model.training.data import resize_rgb
from model.trajectory import Trajectory


def pnp_step(depth_m: np.ndarray, flow_px: np.ndarray, K: np.ndarray, stride: int = 2) -> np.ndarray:
    """``T_t_t1`` (4x4) from frame t's depth ``(H,W)`` metres and the flow ``F_{t->t+1}`` ``(H,W,2)`` pixels."""
    h, w = depth_m.shape
    v, u = (a.ravel() for a in np.mgrid[2:h - 2:stride, 2:w - 2:stride])
    z = depth_m[v, u]
    keep = (z > 0.5) & (z < 60.0)  # sky has no depth; far points carry no translation
    u, v, z = u[keep], v[keep], z[keep]
    points = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], axis=1)
    moved = np.stack([u + flow_px[v, u, 0], v + flow_px[v, u, 1]], axis=1)
    ok, rvec, tvec, _ = cv2.solvePnPRansac(points, moved.astype(np.float64), K, None, iterationsCount=100,
                                           reprojectionError=1.0, flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        return np.eye(4)
    T_t1_t = np.eye(4)
    T_t1_t[:3, :3], T_t1_t[:3, 3] = cv2.Rodrigues(rvec)[0], tvec.ravel()
    return np.linalg.inv(T_t1_t)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", default="kitti-like")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--frames", type=int, default=None, help="default: 800 kitti-like, 600 malaga-like")
    parser.add_argument("--dis-preset", default="medium", choices=["ultrafast", "fast", "medium"])
    parser.add_argument("--upsample", type=int, default=2)
    parser.add_argument("--passes", type=int, default=1, help="DIS passes (model.networks.dis_flow)")
    parser.add_argument("--size", default="96x320", help="network input HxW")
    args = parser.parse_args()
    frames = args.frames or (800 if args.preset == "kitti-like" else 600)
    height, width = (int(v) for v in args.size.split("x"))
    native = preset_calibration(args.preset)
    scenario = make_scenario(args.preset, frames, args.seed, stops="auto",
                             size=(round(native.height * 0.5), round(native.width * 0.5)))
    K = scenario.calibration.scaled_to(width, height).K
    ifg = DISFlow(args.dis_preset, args.upsample, args.passes)

    def as_tensor(rgb: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(resize_rgb(rgb, width, height)).permute(2, 0, 1)[None].float() / 255.0

    steps = []
    view = scenario.render(0, with_flow=False)
    for i in tqdm(range(frames - 1), desc=f"{args.preset} seed {args.seed}", unit="pair"):
        nxt = scenario.render(i + 1, with_flow=False)
        flow = ifg(as_tensor(view.left), as_tensor(nxt.left))[0].permute(1, 2, 0).numpy()
        depth = cv2.resize(view.depth_m, (width, height), interpolation=cv2.INTER_NEAREST)
        steps.append(pnp_step(depth, flow, K))
        view = nxt
    gt = scenario.ground_truth
    report = evaluate(gt, Trajectory.from_relative(np.stack(steps), gt.timestamps_s, np.arange(frames)))
    print(f"{args.preset} seed {args.seed}, DIS {args.dis_preset} x{args.upsample}, {args.passes} pass(es) "
          f"at {width}x{height}: "
          f"t_err {report.t_err_pct:.2f} %, r_err {report.r_err_deg_per_100m:.2f} deg/100m")


if __name__ == "__main__":
    main()
