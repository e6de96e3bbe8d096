"""``tgvo bench classical``: speed (and optionally accuracy) of the classical stereo VO.

Speed is measured on frames already in memory: the synthetic sequence is rendered once into a cache folder
(the plain folder layout, see :mod:`model.data.folder`) and read back, so neither rendering nor PNG decoding
is part of the timing. ``pairs_per_s`` is stereo pairs processed per second of wall time by
:meth:`model.classical.ClassicalStereoVO.estimate`.

With ``--accuracy`` the estimator also runs on the evaluation sequences (seeds given by ``--accuracy-seeds``,
the synthetic world's default random stops, rendered once and cached) and reports the KITTI t_err / r_err
without alignment (:func:`model.evaluation.evaluate`). The speed run drives without stops.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Optional

import typer

from model.synthetic.cache import cached_synthetic_sequence

DEFAULT_CACHE = Path("/tmp/tgvo-cache")


def _in_memory(sequence):
    """The same sequence with every frame decoded into memory (so timing excludes image decoding)."""
    from model.sequence import StereoSequence

    frames = list(sequence)
    return StereoSequence(sequence.calibration, lambda: iter(frames), len(frames), sequence.ground_truth,
                          sequence.name, dict(sequence.info))


def _run_with_bar(estimator, sequence, desc: str, show_progress: bool):
    from tqdm import tqdm

    with tqdm(total=sequence.length, desc=desc, unit="pair", disable=not show_progress) as bar:
        return estimator.estimate(sequence, progress=lambda done, total: bar.update(done - bar.n))


def _parse_size(text: str | None) -> tuple[int, int] | None:
    """``"HxW"`` -> ``(H, W)``; None stays None."""
    from model.camera import parse_image_size

    return parse_image_size(text) if text else None


def register(app: typer.Typer, bench: typer.Typer) -> None:
    """Add ``tgvo bench classical``."""

    @bench.command("classical")
    def bench_classical(
        json_out: Path = typer.Option(..., "--json", help="write the results here (JSON)"),
        frames: int = typer.Option(100, "--frames", min=2, help="stereo pairs in the speed run"),
        size: Optional[str] = typer.Option(None, "--size", help="HxW of the speed run (default: preset size)"),
        preset: str = typer.Option("kitti-like", "--preset", help="synthetic preset"),
        seed: int = typer.Option(100, "--seed", help="synthetic seed of the speed run"),
        threads: int = typer.Option(2, "--threads", min=1, help="OpenCV threads (cv2.setNumThreads)"),
        cache_dir: Path = typer.Option(DEFAULT_CACHE, "--cache-dir", help="rendered sequences are kept here"),
        accuracy: bool = typer.Option(False, "--accuracy/--no-accuracy",
                                      help="also score the evaluation sequences (renders them once: slow)"),
        accuracy_seeds: str = typer.Option("1,2,3", "--accuracy-seeds", help="comma-separated seeds"),
        accuracy_frames: int = typer.Option(600, "--accuracy-frames", min=2, help="frames per evaluation sequence"),
        accuracy_size: Optional[str] = typer.Option(None, "--accuracy-size", help="HxW (default: preset size)"),
        progress: bool = typer.Option(True, "--progress/--no-progress", help="show progress bars"),
    ) -> None:
        """Pairs per second at full kitti-like size and, with --accuracy, t_err / r_err without alignment."""
        import cv2
        import numpy as np

        from model.atomic import atomic_write_text
        from model.classical import ClassicalConfig, ClassicalStereoVO

        estimator = ClassicalStereoVO(ClassicalConfig(num_threads=threads))
        speed_seq = _in_memory(cached_synthetic_sequence(cache_dir, preset, seed, frames, _parse_size(size),
                                                         show_progress=progress))
        start = time.perf_counter()
        result = _run_with_bar(estimator, speed_seq, "classical VO", progress)
        elapsed = time.perf_counter() - start
        times = np.array([f["time_ms"] for f in result.frames])
        calib = speed_seq.calibration
        out: dict = {
            "benchmark": "classical",
            "preset": preset,
            "seed": seed,
            "image_size": [calib.width, calib.height],
            "frames": len(result.frames),
            "pairs_per_s": len(result.frames) / elapsed,
            "ms_per_pair_median": float(np.median(times)),
            "ms_per_pair_p95": float(np.percentile(times, 95)),
            "opencv_threads": threads,
            "cpu_count": os.cpu_count(),
            "opencv_version": cv2.__version__,
            "n_motion_prior": result.info["n_motion_prior"],
            "note": "frames rendered and decoded before timing; time covers colour->gray and all VO work",
        }
        if accuracy:
            from model.evaluation import evaluate

            rows = []
            for s in [int(v) for v in accuracy_seeds.split(",") if v.strip()]:
                seq = cached_synthetic_sequence(cache_dir, preset, s, accuracy_frames, _parse_size(accuracy_size),
                                                stops="auto", show_progress=progress)
                res = _run_with_bar(estimator, seq, f"classical VO seed {s}", progress)
                report = evaluate(seq.ground_truth, res.trajectory, alignment="none", name=f"{preset}-seed{s}")
                rows.append({"seed": s, "frames": len(res.trajectory), "path_length_m": report.path_length_m,
                             "t_err_pct": report.t_err_pct, "r_err_deg_per_100m": report.r_err_deg_per_100m,
                             "ate_rmse_m": report.ate_rmse_m, "n_segments": report.n_segments,
                             "n_motion_prior": res.info["n_motion_prior"], "n_stationary": res.info["n_stationary"],
                             "pairs_per_s": res.info["pairs_per_s"]})
            out["accuracy"] = rows
            scored = [r for r in rows if r["t_err_pct"] is not None]
            if scored:
                out["accuracy_mean"] = {
                    "t_err_pct": float(np.mean([r["t_err_pct"] for r in scored])),
                    "r_err_deg_per_100m": float(np.mean([r["r_err_deg_per_100m"] for r in scored])),
                    "alignment": "none",
                }
        atomic_write_text(json_out, json.dumps(out, indent=2) + "\n")
        typer.echo(f"classical VO: {out['pairs_per_s']:.1f} pairs/s at {calib.width}x{calib.height} "
                   f"({threads} OpenCV threads)")
        for row in out.get("accuracy", []):
            t_err, r_err = row["t_err_pct"], row["r_err_deg_per_100m"]
            typer.echo(f"  seed {row['seed']}: {row['path_length_m']:.0f} m, "
                       f"t_err {'n/a' if t_err is None else f'{t_err:.3f}'} %, "
                       f"r_err {'n/a' if r_err is None else f'{r_err:.3f}'} deg/100m (no alignment)")
