"""DepthNet's disparity error against the renderer's, by true depth, on direct and mirrored views.

On every 16th frame of a held-out kitti-like drive (moving frames away from its ends, as the pose probes
sample them), DepthNet's left disparity at the checkpoint's input size is compared with the renderer's exact
one (its inverse depth area-averaged to the same size), in pixels at that size: for each range of true depth,
the share of pixels, the median ratio of the disparities (above 1: DepthNet puts the points too near) and the
median difference. The mirrored view is the right image flipped, as half the ``cpu`` preset's training
windows see the world. A disparity ratio above 1 over the ranges that carry the image texture makes the
photometric pose term prefer a shorter step (``scripts/pose_term_optimum.py``).

``--hints`` reads the stereo hints (:mod:`model.training.stereo_hints`, SGBM at the rendered 188x620) in place of
DepthNet's disparity, over the pixels that have one (``known``: their share of the pixels with a true depth).

    python scripts/depth_error_by_range.py --checkpoint default [--seed 1] [--hints]

Under a minute on 2 cores, most of it rendering.
"""

from __future__ import annotations

import argparse

import numpy as np

RANGES_M = ((0.0, 5.0), (5.0, 10.0), (10.0, 20.0), (20.0, 40.0), (40.0, 80.0), (80.0, np.inf))
"""Ranges of true depth, metres."""


def _label(lo: float, hi: float) -> str:
    return f"{lo:g}-{hi:g} m" if np.isfinite(hi) else f">{lo:g} m"


def disparity_error_by_range(disp_px: np.ndarray, true_disp_px: np.ndarray, fx_baseline: float,
                             ranges_m=RANGES_M) -> dict[str, dict[str, float]]:
    """Per range of true depth ``fx_baseline / true_disp_px`` (metres; ``fx_baseline`` px m): the share of
    the pixels with a true disparity (``share``), the median ``disp_px / true_disp_px`` (``ratio``) and the
    median ``disp_px - true_disp_px`` (``error_px``). ``disp_px``, ``true_disp_px``: same shape, pixels;
    a true disparity of 0 (no depth, e.g. sky) leaves the pixel out. Ranges with no pixel are left out."""
    if disp_px.shape != true_disp_px.shape:
        raise ValueError(f"disparity shapes differ: {disp_px.shape} and {true_disp_px.shape}")
    known = true_disp_px > 0
    depth_m = np.where(known, fx_baseline / np.where(known, true_disp_px, 1.0), np.inf)
    rows = {}
    for lo, hi in ranges_m:
        sel = known & (depth_m >= lo) & (depth_m < hi)
        if not sel.any():
            continue
        rows[_label(lo, hi)] = {"share": float(sel.sum() / known.sum()),
                                "ratio": float(np.median(disp_px[sel] / true_disp_px[sel])),
                                "error_px": float(np.median(disp_px[sel] - true_disp_px[sel]))}
    return rows


def true_disparity(depth_m: np.ndarray, fx_baseline: float, width: int, height: int) -> np.ndarray:
    """The renderer's ``depth_m (H,W)`` as disparity pixels at ``width x height`` (inverse depth averaged)."""
    import cv2

    inverse = np.where((depth_m > 0) & np.isfinite(depth_m), 1.0 / np.maximum(depth_m, 1e-6), 0.0)
    return fx_baseline * cv2.resize(inverse.astype(np.float32), (width, height), interpolation=cv2.INTER_AREA)


def sampled_drive(description: str, parser: argparse.ArgumentParser | None = None):
    """The command line of the depth probes (``--checkpoint``, ``--seed``, ``--frames``, added to ``parser``
    when given) and what they read: ``(args, estimator, scenario, calibration at the network size, frame
    indices)``, the frames every 16th of the drive's moving frames away from its ends (every other pair of
    :func:`photometric_pitch_probe.probe_drive`)."""
    from photometric_pitch_probe import probe_drive

    parser = parser or argparse.ArgumentParser(description=description)
    parser.add_argument("--checkpoint", default="default")
    parser.add_argument("--seed", type=int, default=1, help="held-out kitti-like seed")
    parser.add_argument("--frames", type=int, default=800)
    args = parser.parse_args()
    estimator, scenario, calib, _, pairs = probe_drive(args.checkpoint, args.seed, args.frames)
    return args, estimator, scenario, calib, pairs[::2]


def main() -> None:
    import torch

    from model.inference import _network_image
    from model.training.stereo_hints import stereo_hints

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--hints", action="store_true", help="the stereo hints' disparity instead of DepthNet's")
    args, estimator, scenario, calib, indices = sampled_drive(parser.description, parser)
    net, config = estimator._model()
    height, width = config.model.height, config.model.width
    fx_baseline = calib.fx * calib.baseline_m
    source = "stereo hints" if args.hints else "DepthNet"
    print(f"{source}, kitti-like seed {args.seed}, {len(indices)} frames at {width}x{height} (fx * baseline "
          f"{fx_baseline:.1f} px m); per range of true depth: share of pixels, median disparity ratio, "
          "median disparity error (px)")
    for kind in ("direct", "mirrored"):
        images, truth, hints = [], [], []
        for i in indices:
            frame = scenario.render(i, with_flow=False)
            image, other, depth = ((frame.left, frame.right, frame.depth_m) if kind == "direct"
                                   else (frame.right[:, ::-1], frame.left[:, ::-1], frame.right_depth_m[:, ::-1]))
            image, other = np.ascontiguousarray(image), np.ascontiguousarray(other)
            images.append(_network_image(image, width, height))
            truth.append(true_disparity(np.ascontiguousarray(depth), fx_baseline, width, height))
            if args.hints:
                hints.append(stereo_hints(image, other, width, height)[0] * width)
        truth = np.stack(truth)
        if args.hints:
            disp = np.stack(hints)
            known = np.isfinite(disp)
            print(f"{kind} (known: {known[truth > 0].mean():.3f})")
            disp, truth = np.where(known, disp, 0.0), np.where(known, truth, 0.0)
        else:
            with torch.no_grad():
                depth = estimator._metric_depth(net, torch.stack(images), calib)[:, 0].numpy()
            disp = fx_baseline / depth
            print(kind)
        rows = disparity_error_by_range(disp, truth, fx_baseline)
        for label, row in rows.items():
            print(f"  {label:>9}: {row['share']:.3f} {row['ratio']:.4f} {row['error_px']:+.3f}")


if __name__ == "__main__":
    main()
