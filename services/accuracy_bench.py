"""``tgvo bench accuracy``: the accuracy table of the README, on held-out synthetic sequences.

Sequences: kitti-like and malaga-like drives rendered once into a cache (:mod:`model.synthetic.cache`) with
the synthetic world's random stops (``stops="auto"``). The seeds are held out: training uses seeds from
1000 up (``model/assets/README.md``), the classical estimator was tuned on 100-102.

Estimators, each scored with the KITTI metric without alignment (stereo gives metric scale):

* ``F2FPE``: the learned default checkpoint's pose path (the paper's inference), with stationary hold;
* ``F2FPE+refine`` (with ``refine``): the same with each step's length refined by direct photometric alignment
  against DepthNet's depth (:mod:`model.pose_refinement`, beyond the paper);
* ``F2FPE+mirror`` (with ``mirror_average``): the same averaged with the network's reading of the mirrored pair
  (:mod:`model.mirror`, beyond the paper);
* ``TAPE``: the same checkpoint's TAPE over windows (:mod:`model.tape_estimator`), training-only in the paper;
* every extra checkpoint given as a variant (the ablation rows: the Baseline, F2FPE trained without TAPE...),
  labelled from its own config by :func:`variant_label`;
* ``classical``: the OpenCV stereo VO.

The ``stationary`` block compares F2FPE with and without the stationary hold on every sequence (one entry
each, with its preset and seed): the drift during each ground-truth stop (:func:`model.stop_metrics.stop_drift_m`)
and the error on moving frames (:func:`model.stop_metrics.moving_step_error`).
"""

from __future__ import annotations

import platform
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from model.checkpoint import load_checkpoint_config
from model.evaluation import evaluate
from model.estimator import Estimator
from model.stop_metrics import ground_truth_stops, moving_step_error, stop_drift_m
from model.synthetic.cache import cached_synthetic_sequence
from model.training.config import TrainConfig

ABLATION_ORDER = ("Baseline", "Baseline+FFG", "Baseline+IFG", "F2FPE", "Baseline+FFG+TAPE", "Baseline+IFG+TAPE",
                  "F2FPE+TAPE")
"""The paper's ablation rows (its Table 4), in its order."""

RunFn = Callable[[Estimator, Any, str], Any]
"""``run(estimator, sequence, description) -> EstimateResult`` (the CLI wraps it in a progress bar)."""

ResultSink = Callable[[str, Any, Any], None]
"""``sink(estimator_label, sequence, result)`` sees every scored result (the CLI's plots)."""


def variant_label(config: TrainConfig) -> str:
    """The ablation row a checkpoint's config belongs to, e.g. ``Baseline``, ``F2FPE``, ``F2FPE+TAPE``."""
    names = {"baseline": "Baseline", "baseline+ffg": "Baseline+FFG", "baseline+ifg": "Baseline+IFG",
             "f2fpe": "F2FPE"}
    label = names[config.model.ablation]
    return f"{label}+TAPE" if config.model.tape else label


@dataclass(frozen=True)
class BenchSequence:
    """One evaluation drive: ``preset`` and ``seed`` with ``frames`` frames, rendered at ``size`` ``(H, W)``
    pixels (None: the preset's own size)."""

    preset: str
    seed: int
    frames: int
    size: tuple[int, int] | None = None


def _row(estimator: str, checkpoint: str | None, spec: BenchSequence, result, gt) -> dict[str, Any]:
    report = evaluate(gt, result.trajectory, alignment="none", name=estimator)
    elapsed = result.info.get("elapsed_s")
    return {"estimator": estimator, "checkpoint": checkpoint, "preset": spec.preset, "seed": spec.seed,
            "frames": len(result.trajectory), "path_length_m": report.path_length_m, "t_err_pct": report.t_err_pct,
            "r_err_deg_per_100m": report.r_err_deg_per_100m, "ate_rmse_m": report.ate_rmse_m,
            "rpe_trans_m": report.rpe_trans_m, "n_segments": report.n_segments,
            "pairs_per_s": (len(result.trajectory) - 1) / elapsed if elapsed else None}


def _mean(values: Sequence[float | None]) -> float | None:
    kept = [v for v in values if v is not None]
    return float(np.mean(kept)) if kept else None


def summarise(rows: list[dict[str, Any]]) -> dict[str, dict[str, dict[str, float | None]]]:
    """Per preset, per estimator: the mean t_err, r_err and ATE over the sequences."""
    out: dict[str, dict[str, dict[str, float | None]]] = {}
    for row in rows:
        out.setdefault(row["preset"], {}).setdefault(row["estimator"], {})
    for preset, by_estimator in out.items():
        for name in by_estimator:
            mine = [r for r in rows if r["preset"] == preset and r["estimator"] == name]
            by_estimator[name] = {key: _mean([r[key] for r in mine])
                                  for key in ("t_err_pct", "r_err_deg_per_100m", "ate_rmse_m")}
            by_estimator[name]["sequences"] = len(mine)
    return out


def run_accuracy_bench(checkpoint: Path, variants: Sequence[Path], sequences: Sequence[BenchSequence],
                       cache_dir: Path, run: RunFn, *, classical: bool = True,
                       tape: bool = True, refine: bool = False, mirror_average: bool = False, workers: int = 1,
                       device: str = "cpu",
                       show_progress: bool = True, on_result: ResultSink | None = None) -> dict[str, Any]:
    """Score every estimator on every sequence; returns the bench's JSON document (see the module doc).

    Args:
        checkpoint: the default learned model (F2FPE rows, TAPE rows, stationary comparison).
        variants: more checkpoints, one row each (labelled by :func:`variant_label` and the file name).
        sequences: the drives to render (cached) and score.
        cache_dir: where rendered drives are kept.
        run: runs an estimator on a sequence (progress bars are the caller's business).
        classical, tape, refine, mirror_average: include those estimators.
        workers: render processes.
        device: for the learned estimators.
        on_result: called with every scored result.
    """
    from model.classical import ClassicalStereoVO
    from model.inference import LearnedEstimator
    from model.tape_estimator import TapeEstimator

    started = time.perf_counter()
    default_config = load_checkpoint_config(checkpoint)
    default_label = variant_label(default_config)
    estimators: list[tuple[str, str | None, Callable[[], Estimator]]] = [
        ("F2FPE", checkpoint.name, lambda: LearnedEstimator(checkpoint, device=device))]
    if refine:
        estimators.append(("F2FPE+refine", checkpoint.name,
                           lambda: LearnedEstimator(checkpoint, device=device, refine=True)))
    if mirror_average:
        estimators.append(("F2FPE+mirror", checkpoint.name,
                           lambda: LearnedEstimator(checkpoint, device=device, mirror_average=True)))
    if tape and default_config.model.tape:
        estimators.append(("TAPE", checkpoint.name, lambda: TapeEstimator(checkpoint, device=device)))
    ablation_rows = {default_label: ("F2FPE", checkpoint.name)}  # ablation label -> (row estimator, file)
    for path in variants:
        label = variant_label(load_checkpoint_config(path))
        name = label
        if name in {e[0] for e in estimators} or label in ablation_rows:
            name = f"{label} ({path.name})"
        ablation_rows.setdefault(label, (name, path.name))
        estimators.append((name, path.name, lambda path=path: LearnedEstimator(path, device=device)))
    if classical:
        estimators.append(("classical", None, ClassicalStereoVO))

    rows: list[dict[str, Any]] = []
    described: list[dict[str, Any]] = []
    stationary: list[dict[str, Any]] = []
    for spec in sequences:
        sequence = cached_synthetic_sequence(cache_dir, spec.preset, spec.seed, spec.frames, spec.size, stops="auto",
                                             show_progress=show_progress, workers=workers)
        gt = sequence.ground_truth
        stops = ground_truth_stops(gt.T_world_cam)
        described.append({"preset": spec.preset, "seed": spec.seed, "frames": spec.frames,
                          "image_size": [sequence.calibration.height, sequence.calibration.width],
                          "path_length_m": float(np.linalg.norm(np.diff(gt.T_world_cam[:, :3, 3], axis=0),
                                                                axis=1).sum()),
                          "stops": len(stops), "stop_frames": int(sum(b - a + 1 for a, b in stops))})
        f2fpe_result = None
        for name, ckpt, make in estimators:
            result = run(make(), sequence, f"{name} {spec.preset} seed {spec.seed}")
            rows.append(_row(name, ckpt, spec, result, gt))
            if on_result is not None:
                on_result(name, sequence, result)
            if name == "F2FPE":
                f2fpe_result = result
        if f2fpe_result is not None:
            no_hold = run(LearnedEstimator(checkpoint, device=device, hold_stationary=False), sequence,
                          f"F2FPE without stationary hold seed {spec.seed}")
            entry: dict[str, Any] = {"preset": spec.preset, "seed": spec.seed, "stops": len(stops)}
            for key, result in (("hold", f2fpe_result), ("no_hold", no_hold)):
                drifts = stop_drift_m(gt, result.trajectory)
                report = evaluate(gt, result.trajectory, alignment="none")
                entry[key] = {"stop_drift_m": drifts, "stop_drift_max_m": max(drifts) if drifts else None,
                              "moving": moving_step_error(gt, result.trajectory), "t_err_pct": report.t_err_pct,
                              "r_err_deg_per_100m": report.r_err_deg_per_100m,
                              "held_frames": result.info["stationary_frames"],
                              "rotation_only_frames": result.info["rotation_only_frames"],
                              "overruled_frames": result.info["overruled_frames"],
                              "lone_moving_frames": result.info["lone_moving_frames"],
                              "slow_step_frames": result.info["slow_step_frames"]}
            stationary.append(entry)

    summary = summarise(rows)
    ablation = []
    kitti = summary.get("kitti-like", {})
    for label in ABLATION_ORDER:
        if label in ablation_rows and ablation_rows[label][0] in kitti:
            name, file_name = ablation_rows[label]
            ablation.append({"row": label, "estimator": name, "checkpoint": file_name, **kitti[name]})
    return {
        "benchmark": "accuracy",
        "alignment": "none",
        "checkpoint": checkpoint.name,
        "checkpoint_label": default_label,
        "variants": [p.name for p in variants],
        "sequences": described,
        "rows": rows,
        "summary": summary,
        "ablation": ablation,
        "stationary": stationary,
        "elapsed_s": time.perf_counter() - started,
        "machine": {"cpu": platform.processor() or platform.machine(), "python": platform.python_version()},
    }
