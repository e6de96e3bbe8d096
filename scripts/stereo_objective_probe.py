"""Does DepthNet reach the minimum of its own stereo objective? The objective between its disparity and the truth.

On every 16th frame of a held-out kitti-like drive (as ``scripts/depth_error_by_range.py`` samples them), the
scale-0 stereo terms of the training objective (left and right synthesis, left-right consistency, smoothness,
regularisation, each at the checkpoint's weight; the stereo-hint term, which needs a matcher's hints, is left
out) are evaluated on the straight line from DepthNet's left and
right disparities (``lambda = 0``) to the renderer's exact ones (``lambda = 1``; pixels without a true depth,
the sky, keep DepthNet's value), and for DepthNet's disparities shifted by a few tenths of a pixel.

If the weighted total is lowest at ``lambda = 1``, the objective prefers the true depth and DepthNet's error
is a failure to fit it (capacity, resolution or optimisation), not a bias of the loss; if it is lowest near 0,
the loss itself teaches the error.

    python scripts/stereo_objective_probe.py --checkpoint default [--seed 1]

Under a minute on 2 cores, most of it rendering.
"""

from __future__ import annotations

import numpy as np
import torch

from model.training.config import LossConfig
from model.training.objective import stereo_terms, stereo_weights

LAMBDAS = (0.0, 0.25, 0.5, 0.75, 1.0, 1.25)
OFFSETS_PX = (-0.3, -0.15, 0.0, 0.15, 0.3)


def weighted_stereo_terms(disp: torch.Tensor, left: torch.Tensor, right: torch.Tensor,
                          cfg: LossConfig) -> dict[str, float]:
    """The scale-0 stereo terms of ``disp (P,2,H,W)`` (left and right width-normalised disparity) for the
    images ``left``/``right (P,3,H,W)``, each times its weight in ``cfg``, and their sum (``total``); without
    the stereo-hint term."""
    cfg = cfg.model_copy(update={"stereo_hints": 0.0})
    terms = stereo_terms([disp], [left], [right], cfg)
    weights = stereo_weights(cfg)
    weighted = {name: weights[name] * float(value) for name, value in terms.items()}
    weighted["total"] = sum(weighted.values())
    return weighted


def objective_along_path(disp: torch.Tensor, true_disp: torch.Tensor, left: torch.Tensor, right: torch.Tensor,
                         cfg: LossConfig, lambdas=LAMBDAS) -> dict[float, dict[str, float]]:
    """:func:`weighted_stereo_terms` at ``disp + lambda * (true_disp - disp)`` for each ``lambda``; pixels
    where ``true_disp`` is 0 (unknown) keep ``disp``. Shapes as in :func:`weighted_stereo_terms`."""
    if disp.shape != true_disp.shape:
        raise ValueError(f"disparity shapes differ: {tuple(disp.shape)} and {tuple(true_disp.shape)}")
    target = torch.where(true_disp > 0, true_disp, disp)
    return {lam: weighted_stereo_terms(disp + lam * (target - disp), left, right, cfg) for lam in lambdas}


def main() -> None:
    from depth_error_by_range import sampled_drive, true_disparity
    from model.inference import _network_image

    args, estimator, scenario, calib, indices = sampled_drive(__doc__.splitlines()[0])
    seed = args.seed
    net, config = estimator._model()
    height, width = config.model.height, config.model.width
    fx_baseline = calib.fx * calib.baseline_m
    lefts, rights, truth = [], [], []
    for i in indices:
        frame = scenario.render(i, with_flow=False)
        lefts.append(_network_image(frame.left, width, height))
        rights.append(_network_image(frame.right, width, height))
        truth.append(np.stack([true_disparity(frame.depth_m, fx_baseline, width, height),
                               true_disparity(frame.right_depth_m, fx_baseline, width, height)]) / width)
    left, right = torch.stack(lefts), torch.stack(rights)
    true_disp = torch.from_numpy(np.stack(truth)).float()
    with torch.no_grad():
        disp = net.depth_net(left)[0].float()
    names = ("stereo", "left_right", "smoothness", "regularisation", "total")
    print(f"kitti-like seed {seed}, {len(lefts)} frames at {width}x{height}; weighted scale-0 stereo terms")
    print(f"{'':>16} " + " ".join(f"{name:>14}" for name in names))
    for lam, terms in objective_along_path(disp, true_disp, left, right, config.loss).items():
        print(f"{'lambda ' + format(lam, '.2f'):>16} " + " ".join(f"{terms[name]:>14.5f}" for name in names))
    for offset in OFFSETS_PX:
        terms = weighted_stereo_terms((disp + offset / width).clamp_min(1e-4), left, right, config.loss)
        print(f"{format(offset, '+.2f') + ' px':>16} " + " ".join(f"{terms[name]:>14.5f}" for name in names))


if __name__ == "__main__":
    main()
