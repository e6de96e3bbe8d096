"""The stationary hold on stops braked more gently than the rendered world's 2.5 m/s^2.

Every stop the accuracy bench renders brakes at ``MotionConfig.brake_mps2 = 2.5`` (``tgvo synth``'s default;
its ``--brake`` renders others), so every settling body swings by the same angle. This script renders short
kitti-like drives with one stop at another braking rate and runs the learned estimator three ways on each:

* ``hold``: as shipped;
* ``hold_no_share_rule``: with ``StationaryConfig.min_translation_share`` off (the slow step into a stop);
* ``no_hold``: without the stationary hold.

For each it reports the drift during the stop (:func:`model.stop_metrics.stop_drift_m`, metres) and the mean
translation error on the frames that move (:func:`model.stop_metrics.moving_step_error`, metres), and for the
two holds that error minus the no-hold one (``moving_cost_m``: what the hold costs where the car moves).

    python scripts/gentle_stops.py --brake 1.0 --seeds 21-26 [--size 188x620] [--checkpoint default] [--json OUT]

About 20 s per drive on 2 CPU cores (90 frames at 188x620, rendered three times; about 3 times that at the
full 376x1241). docs/accuracy.md's stationary hold section quotes its output for ``--brake`` 1.5, 1.0 and 0.5, for
``--brake 1.0 --seeds 21-23 --size 376x1241`` and for ``--brake 2.5 --seeds 40-49``; the numbers need the
renderer's ground truth.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from model.camera import parse_image_size
from model.inference import LearnedEstimator
from model.stationary import StationaryConfig
from model.stop_metrics import moving_step_error, stop_drift_m
from model.synthetic import make_scenario
from model.synthetic.motion import MotionConfig


def parse_seeds(text: str) -> list[int]:
    """``"21-26"`` or ``"21,23,25"`` -> seeds."""
    if "-" in text:
        first, last = (int(v) for v in text.split("-"))
        return list(range(first, last + 1))
    return [int(v) for v in text.split(",")]


def score_drive(checkpoint: Path, seed: int, brake_mps2: float, frames: int, stop: str,
                size: tuple[int, int] = (188, 620)) -> dict:
    """One kitti-like drive (``size`` as ``(H, W)`` pixels, ``stop`` as ``START:DURATION`` seconds) scored three
    ways."""
    scenario = make_scenario("kitti-like", frames, seed, size, stop,
                             motion=replace(MotionConfig(), brake_mps2=brake_mps2))
    gt = scenario.ground_truth
    estimators = {
        "hold": LearnedEstimator(checkpoint, device="cpu"),
        "hold_no_share_rule": LearnedEstimator(checkpoint, device="cpu",
                                               stationary=StationaryConfig(min_translation_share=np.inf)),
        "no_hold": LearnedEstimator(checkpoint, device="cpu", hold_stationary=False),
    }
    out: dict = {"seed": seed}
    for name, estimator in estimators.items():
        trajectory = estimator.estimate(scenario.sequence()).trajectory
        out[name] = {"stop_drift_m": stop_drift_m(gt, trajectory),
                     "moving_error_m": moving_step_error(gt, trajectory)["mean_m"]}
    for name in ("hold", "hold_no_share_rule"):
        out[name]["moving_cost_m"] = out[name]["moving_error_m"] - out["no_hold"]["moving_error_m"]
    return out


def main() -> None:
    from services.worker.pipeline import default_checkpoint_resolver

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--brake", type=float, required=True, help="braking rate, m/s^2 (the world's is 2.5)")
    parser.add_argument("--seeds", default="21-26", help="kitti-like seeds: FIRST-LAST or a comma list")
    parser.add_argument("--frames", type=int, default=90, help="frames per drive (10 Hz)")
    parser.add_argument("--stop", default="5.5:2", help="the stop, START:DURATION in seconds")
    parser.add_argument("--size", default="188x620", help="HxW pixels (the full size is 376x1241)")
    parser.add_argument("--checkpoint", default="default", help="checkpoint path or 'default'")
    parser.add_argument("--json", type=Path, default=None, help="also write the results here")
    args = parser.parse_args()
    checkpoint = default_checkpoint_resolver(args.checkpoint)
    size = parse_image_size(args.size)
    rows = [score_drive(checkpoint, seed, args.brake, args.frames, args.stop, size)
            for seed in tqdm(parse_seeds(args.seeds), desc=f"brake {args.brake} m/s^2", unit="drive")]
    for row in rows:
        cells = [f"seed {row['seed']}"]
        for name in ("hold", "hold_no_share_rule", "no_hold"):
            drift = ", ".join(f"{100 * d:.2f}" for d in row[name]["stop_drift_m"])
            cost = row[name].get("moving_cost_m")
            cells.append(f"{name}: drift {drift} cm" + (f", moving cost {1e6 * cost:.1f} um" if cost is not None
                                                        else ""))
        print(" | ".join(cells))
    if args.json is not None:
        args.json.write_text(json.dumps({"brake_mps2": args.brake, "frames": args.frames, "stop": args.stop,
                                         "size": list(size), "checkpoint": str(checkpoint), "drives": rows},
                                        indent=2))


if __name__ == "__main__":
    main()
