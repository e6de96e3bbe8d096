"""How long the IFG (and a checkpoint's FFG) read flows, against the renderer's true flow, by true length.

For fast pairs of a rendered drive (steps above ``--min-step`` m/frame), the left images are shrunk to the
network input as the trainer does, and each flow estimate is projected on the true flow's direction at every
pixel the true flow keeps in view. Per bin of true flow length (pixels at the network input) the script prints
the median over pairs of the per-pair median of ``estimate . true / |true|^2``: 1.0 reads the full length,
0.5 half of it. Compared: DIS ``medium`` at several upsampling factors (:class:`model.networks.dis_flow.DISFlow`),
DIS ``medium`` on the full-size render then shrunk, and, with ``--checkpoint``, that model's IFG and FFG.

    python scripts/flow_length_bias.py --preset malaga-like --seed 2 --size 384x512 --checkpoint CKPT

About a minute on 2 cores for 20 pairs.
"""

from __future__ import annotations

import argparse

import cv2
import numpy as np
import torch

from model.checkpoint import load_framework
from model.networks.dis_flow import DISFlow
from model.synthetic import make_scenario
from model.training.data import resize_rgb

BINS_PX = (0.0, 5.0, 10.0, 20.0, 40.0, np.inf)


def shrink_flow(flow_px: np.ndarray, width: int, height: int, interpolation: int) -> np.ndarray:
    """A ``(h,w,2)`` flow in pixels of its own image resized to ``(height,width,2)`` in pixels of the new size."""
    h, w = flow_px.shape[:2]
    out = cv2.resize(flow_px.astype(np.float32), (width, height), interpolation=interpolation)
    out[..., 0] *= width / w
    out[..., 1] *= height / h
    return out


def length_ratios(estimate: np.ndarray, truth: np.ndarray, valid: np.ndarray, min_pixels: int = 50) -> list[float]:
    """Per bin of ``BINS_PX``: median of the estimate's component along the true flow over its length (NaN when
    the bin has fewer than ``min_pixels`` valid pixels). ``estimate``, ``truth`` ``(H,W,2)``, ``valid`` ``(H,W)``."""
    length = np.linalg.norm(truth, axis=2)
    along = (estimate * truth).sum(axis=2) / np.maximum(length, 1e-6)
    ratios = []
    for low, high in zip(BINS_PX[:-1], BINS_PX[1:]):
        mask = valid & (length >= max(low, 1e-3)) & (length < high)
        ratios.append(float(np.median(along[mask] / length[mask])) if mask.sum() >= min_pixels else float("nan"))
    return ratios


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", default="malaga-like")
    parser.add_argument("--seed", type=int, default=2)
    parser.add_argument("--frames", type=int, default=600)
    parser.add_argument("--size", default="384x512", help="render HxW")
    parser.add_argument("--input", default="96x320", help="network input HxW (the checkpoint's, if given)")
    parser.add_argument("--pairs", type=int, default=20)
    parser.add_argument("--min-step", type=float, default=0.7, help="only pairs moving more than this, m/frame")
    parser.add_argument("--checkpoint", default=None, help="also read this model's IFG and FFG")
    args = parser.parse_args()
    render_h, render_w = (int(v) for v in args.size.split("x"))
    height, width = (int(v) for v in args.input.split("x"))
    net = None
    if args.checkpoint:
        net, config, _ = load_framework(args.checkpoint, parts=("pose",))
        height, width = config.model.height, config.model.width
    scenario = make_scenario(args.preset, args.frames, args.seed, stops="auto", size=(render_h, render_w))
    K = torch.from_numpy(scenario.calibration.scaled_to(width, height).K).float()[None]
    steps_m = np.linalg.norm(np.diff(scenario.ground_truth.T_world_cam[:, :3, 3], axis=0), axis=1)
    pairs = [i for i in range(0, args.frames - 1, 3) if steps_m[i] > args.min_step][:args.pairs]

    def full_size(rgb: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(rgb).permute(2, 0, 1)[None].float() / 255.0

    def as_tensor(rgb: np.ndarray) -> torch.Tensor:
        return full_size(resize_rgb(rgb, width, height))

    def as_image(flow: torch.Tensor) -> np.ndarray:
        return flow[0].permute(1, 2, 0).numpy()

    def native_dis(left0: np.ndarray, left1: np.ndarray, ifg=DISFlow("medium")) -> np.ndarray:
        return shrink_flow(as_image(ifg(full_size(left0), full_size(left1))), width, height, cv2.INTER_AREA)

    estimators = {f"DIS medium x{k}": (lambda a, b, ifg=DISFlow("medium", k): as_image(ifg(as_tensor(a), as_tensor(b))))
                  for k in (2, 3, 4)}
    estimators[f"DIS medium at {render_h}x{render_w}"] = native_dis
    rows: dict[str, list[list[float]]] = {name: [] for name in estimators}
    if net is not None:
        rows["checkpoint IFG"], rows["checkpoint FFG"] = [], []
    shares = []
    for i in pairs:
        view, nxt = scenario.render(i, with_flow=True), scenario.render(i + 1, with_flow=False)
        truth = shrink_flow(view.flow_px, width, height, cv2.INTER_NEAREST)
        valid = cv2.resize(view.flow_valid.astype(np.uint8), (width, height), interpolation=cv2.INTER_NEAREST) > 0
        shares.append(np.histogram(np.linalg.norm(truth, axis=2)[valid], bins=BINS_PX)[0] / max(valid.sum(), 1))
        for name, estimate in estimators.items():
            rows[name].append(length_ratios(estimate(view.left, nxt.left), truth, valid))
        if net is not None:
            with torch.no_grad():
                out = net.pose_net(as_tensor(view.left), as_tensor(nxt.left), K)
            rows["checkpoint IFG"].append(length_ratios(as_image(out.initial_flow), truth, valid))
            if out.flows:
                rows["checkpoint FFG"].append(length_ratios(as_image(out.flows[0]), truth, valid))
    print(f"{args.preset} seed {args.seed}, {len(pairs)} pairs above {args.min_step} m/frame "
          f"(mean {steps_m[pairs].mean():.2f}), flow length read / true length at {height}x{width}:")
    labels = [f"{lo:g}-{hi:g} px" for lo, hi in zip(BINS_PX[:-1], BINS_PX[1:])]
    print(f"{'':28s}" + "".join(f"{label:>11s}" for label in labels))
    print(f"{'share of in-view pixels':28s}" + "".join(f"{m:11.3f}" for m in np.mean(shares, axis=0)))
    for name, per_pair in rows.items():
        if per_pair:
            medians = np.nanmedian(np.array(per_pair), axis=0)
            print(f"{name:28s}" + "".join(f"{m:11.3f}" for m in medians))


if __name__ == "__main__":
    main()
