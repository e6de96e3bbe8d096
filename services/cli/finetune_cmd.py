"""``tgvo finetune`` (adapt a trained model to a new rig) and ``tgvo bench finetune`` (what adapting buys).

``tgvo finetune --checkpoint default --data SEQUENCE [--data SEQUENCE ...] --out DIR`` fine-tunes the
checkpoint self-supervised on ``--fraction`` of every sequence (evenly spread snippets, the sequence's own
calibration; see :mod:`model.training.finetune`) and leaves ``DIR/finetuned.ckpt``. ``--checkpoint`` is a
file or ``default`` (resolved as ``tgvo run`` resolves it); ``SEQUENCE`` is anything
:func:`model.data.open_sequence` reads or a synthetic spec ``synthetic:PRESET[:frames=N][:seed=S][:size=HxW]``.
It prints the checkpoint's path and the fine-tuning info as JSON.

``tgvo bench finetune --json OUT`` renders malaga-like sequences (another rig, baseline, textures and
lighting than the kitti-like data the default model learns from; cached, so reruns do not render again),
and per sequence: evaluates the checkpoint on the whole sequence with the learned estimator, fine-tunes it on
``--fraction`` of the frames, and evaluates again. Reported per sequence and averaged over them:
``scale_error`` (estimated / true path length - 1), ``t_err`` (%) and ``r_err`` (deg/100 m), the KITTI
metric without alignment (:func:`model.evaluation.evaluate`), and seconds per 100 fine-tuning steps.

Exit codes: 0 on success, 2 when an input or option is unusable (one line on stderr, no traceback).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Optional

import typer

from model.synthetic.cache import cached_synthetic_sequence
from services.cli.classical_cmd import DEFAULT_CACHE

USAGE_ERROR = 2
BENCH_PRESET = "malaga-like"


def _fail(exc: Exception) -> typer.Exit:
    typer.echo(f"error: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}", err=True)
    return typer.Exit(USAGE_ERROR)


def _step_bar(desc: str, enabled: bool):
    """A tqdm bar and the ``progress(done, total)`` callback that feeds it."""
    from tqdm import tqdm

    bar = tqdm(total=None, desc=desc, unit="step", disable=not enabled, dynamic_ncols=True)

    def progress(done: int, total: int) -> None:
        if bar.total != total:
            bar.total = total
            bar.refresh()
        bar.update(max(done - bar.n, 0))

    return bar, progress


def _evaluate_learned(checkpoint: Path, sequence, device: str, desc: str, show_progress: bool,
                      refine: bool = False) -> dict[str, Any]:
    """Run the learned estimator (with step-length refinement when ``refine``) on the whole ``sequence``; KITTI
    metric without alignment and scale error."""
    from tqdm import tqdm

    from model.evaluation import evaluate
    from model.inference import LearnedEstimator

    estimator = LearnedEstimator(checkpoint, device=device, refine=refine)
    with tqdm(total=sequence.length, desc=desc, unit="pair", disable=not show_progress, dynamic_ncols=True) as bar:
        result = estimator.estimate(sequence, progress=lambda done, total: bar.update(max(done - bar.n, 0)))
    report = evaluate(sequence.ground_truth, result.trajectory, alignment="none", name=desc)
    estimated = result.trajectory.path_length_m()
    return {
        "path_length_m": estimated,
        "gt_path_length_m": report.path_length_m,
        "scale_error": estimated / report.path_length_m - 1.0 if report.path_length_m > 0 else None,
        "t_err_pct": report.t_err_pct,
        "r_err_deg_per_100m": report.r_err_deg_per_100m,
        "ate_rmse_m": report.ate_rmse_m,
        "n_segments": report.n_segments,
        "reason": report.reason,
        "network_pairs_per_s": result.info.get("network_pairs_per_s"),
        "refine": refine,
        "elapsed_s": result.info.get("elapsed_s"),
    }


def _mean_of(rows: list[dict[str, Any]], key: str, absolute: bool = False) -> float | None:
    import numpy as np

    values = [r[key] for r in rows if r.get(key) is not None]
    if not values:
        return None
    return float(np.mean(np.abs(values) if absolute else values))


def register(app: typer.Typer, bench: typer.Typer) -> None:
    """Add ``tgvo finetune`` and ``tgvo bench finetune``."""

    @app.command("finetune")
    def finetune_cmd(
        checkpoint: str = typer.Option("default", "--checkpoint", help="a checkpoint file or 'default'"),
        data: list[str] = typer.Option(..., "--data", help="sequence to adapt to (repeat for several)"),
        fraction: float = typer.Option(0.2, "--fraction", help="share of each sequence's frames used, in (0, 1]"),
        steps: int = typer.Option(600, "--steps", help="fine-tuning steps, both stages together"),
        depth_fraction: float = typer.Option(2.0 / 3.0, "--depth-fraction",
                                             help="share of the steps that adapt DepthNet alone, in [0, 1)"),
        time_limit: Optional[float] = typer.Option(None, "--time-limit", help="stop after this many seconds"),
        out: Path = typer.Option(Path("tgvo-finetune"), "--out", help="output folder (gets finetuned.ckpt)"),
        device: str = typer.Option("auto", "--device", help="auto | cpu | cuda"),
        seed: int = typer.Option(0, "--seed", help="random seed"),
        quiet: bool = typer.Option(False, "--quiet", "-q", help="no progress bar"),
    ) -> None:
        """Fine-tune a trained model self-supervised on a fraction of new sequences (new rig or domain)."""
        from model.errors import InputError
        from model.training.data import open_training_sequences
        from model.training.finetune import FinetuneOptions, check_options, finetune
        from services.worker.pipeline import default_checkpoint_resolver

        if device not in ("auto", "cpu", "cuda") and not device.startswith("cuda:"):
            raise _fail(InputError(f"--device must be auto, cpu or cuda, got {device!r}"))
        try:
            options = check_options(FinetuneOptions(fraction, steps, time_limit, depth_fraction))
            checkpoint_path = default_checkpoint_resolver(checkpoint)
            sequences = open_training_sequences(data, work_dir=out / "extract")
        except (InputError, ValueError) as exc:
            raise _fail(exc) from None
        bar, progress = _step_bar("fine-tuning", not quiet)
        try:
            path, info = finetune(checkpoint_path, sequences, options, out_dir=out, device=device, progress=progress,
                                  seed=seed)
        except (InputError, ValueError) as exc:
            raise _fail(exc) from None
        finally:
            bar.close()
        typer.echo(json.dumps({"checkpoint": str(path), "info": info}, indent=2))

    @bench.command("finetune")
    def bench_finetune(
        json_out: Path = typer.Option(..., "--json", help="write the results here (JSON)"),
        checkpoint: str = typer.Option("default", "--checkpoint", help="a checkpoint file or 'default'"),
        seeds: str = typer.Option("1,2", "--seeds", help="comma-separated seeds of the malaga-like sequences"),
        frames: int = typer.Option(400, "--frames", min=2, help="stereo pairs per sequence"),
        size: str = typer.Option("192x640", "--size", help="HxW the sequences are rendered at"),
        steps: int = typer.Option(600, "--steps", help="fine-tuning steps per sequence, both stages together"),
        depth_fraction: float = typer.Option(2.0 / 3.0, "--depth-fraction",
                                             help="share of the steps that adapt DepthNet alone, in [0, 1)"),
        fraction: float = typer.Option(0.2, "--fraction", help="share of each sequence fine-tuned on"),
        stops: str = typer.Option("auto", "--stops", help="stops of the synthetic drives: auto | none"),
        device: str = typer.Option("auto", "--device", help="auto | cpu | cuda"),
        seed: int = typer.Option(0, "--seed", help="fine-tuning seed"),
        cache_dir: Path = typer.Option(DEFAULT_CACHE, "--cache-dir", help="rendered sequences are kept here"),
        work_dir: Optional[Path] = typer.Option(None, "--work-dir",
                                                help="fine-tuned checkpoints go here (default: next to --json)"),
        refine: bool = typer.Option(True, "--refine/--no-refine",
                                    help="'after' runs the adapted model with step-length refinement, as a "
                                         "fine-tuning job does by default (both are reported either way)"),
        progress: bool = typer.Option(True, "--progress/--no-progress", help="show progress bars"),
    ) -> None:
        """Scale error, t_err and r_err on malaga-like sequences before and after fine-tuning.

        Stages: ``before`` (the source model, F2FPE alone, as a job without fine-tuning runs it),
        ``before_refined`` (the source model with refinement: its DepthNet does not know the new rig's scale),
        ``after_network_only`` and ``after_refined`` (the adapted model); ``after`` is one of the last two.
        """
        import torch

        from model.atomic import atomic_write_text
        from model.camera import parse_image_size
        from model.errors import InputError
        from model.training.finetune import FinetuneOptions, check_options, finetune
        from services.worker.pipeline import default_checkpoint_resolver

        try:
            seed_list = [int(v) for v in seeds.split(",") if v.strip()]
            if not seed_list:
                raise InputError("--seeds needs at least one seed")
            options = check_options(FinetuneOptions(fraction, steps, None, depth_fraction))
            render_size = parse_image_size(size)
            checkpoint_path = default_checkpoint_resolver(checkpoint)
            sequences = [cached_synthetic_sequence(cache_dir, BENCH_PRESET, s, frames, render_size, stops=stops,
                                                   show_progress=progress) for s in seed_list]
        except (InputError, ValueError) as exc:
            raise _fail(exc) from None
        work = work_dir or json_out.parent / f"{json_out.stem}-finetuned"
        rows = []
        try:
            for s, sequence in zip(seed_list, sequences):
                before = _evaluate_learned(checkpoint_path, sequence, device, f"seed {s} before", progress)
                before_refined = _evaluate_learned(checkpoint_path, sequence, device, f"seed {s} before, refined",
                                                   progress, refine=True)
                bar, step_progress = _step_bar(f"seed {s} fine-tuning", progress)
                try:
                    tuned, info = finetune(checkpoint_path, sequence, options, out_dir=work / f"seed{s}",
                                           device=device, progress=step_progress, seed=seed)
                finally:
                    bar.close()
                after_network_only = _evaluate_learned(tuned, sequence, device, f"seed {s} after", progress)
                after_refined = _evaluate_learned(tuned, sequence, device, f"seed {s} after, refined", progress,
                                                  refine=True)
                rows.append({"seed": s, "frames": sequence.length, "before": before, "before_refined": before_refined,
                             "after": after_refined if refine else after_network_only,
                             "after_network_only": after_network_only, "after_refined": after_refined,
                             "finetuned_checkpoint": str(tuned),
                             "finetune": {k: v for k, v in info.items() if k != "snippets"},
                             "snippets": [r["positions"] for r in info["snippets"]]})
        except InputError as exc:
            raise _fail(exc) from None

        def mean(stage: str, key: str, absolute: bool = False) -> float | None:
            return _mean_of([r[stage] for r in rows], key, absolute)

        calib = sequences[0].calibration
        report: dict[str, Any] = {
            "benchmark": "finetune",
            "options": {"checkpoint": checkpoint, "checkpoint_file": checkpoint_path.name, "seeds": seed_list,
                        "frames": frames, "size": list(render_size), "steps": steps,
                        "depth_fraction": depth_fraction, "fraction": fraction, "refine": refine,
                        "stops": stops, "device": device, "seed": seed, "preset": BENCH_PRESET},
            "rig": {"width": calib.width, "height": calib.height, "fx": calib.fx, "fy": calib.fy,
                    "baseline_m": calib.baseline_m},
            "scale_error_before": mean("before", "scale_error"),
            "scale_error_after": mean("after", "scale_error"),
            "abs_scale_error_before": mean("before", "scale_error", absolute=True),
            "abs_scale_error_after": mean("after", "scale_error", absolute=True),
            "t_err_before": mean("before", "t_err_pct"),
            "t_err_after": mean("after", "t_err_pct"),
            "r_err_before": mean("before", "r_err_deg_per_100m"),
            "r_err_after": mean("after", "r_err_deg_per_100m"),
            **{f"{key}_{stage}": mean(stage, metric, absolute=key.startswith("abs"))
               for stage in ("before_refined", "after_network_only", "after_refined")
               for key, metric in (("scale_error", "scale_error"), ("abs_scale_error", "scale_error"),
                                   ("t_err", "t_err_pct"), ("r_err", "r_err_deg_per_100m"))},
            "seconds_per_100_steps": _mean_of([r["finetune"] for r in rows], "seconds_per_100_steps"),
            "per_sequence": rows,
            "machine": {"cpu_count": os.cpu_count(), "torch_threads": torch.get_num_threads(),
                        "torch_version": str(torch.__version__),
                        "device": rows[0]["finetune"]["device"] if rows else device},
            "units": {"scale_error": "estimated / true path length - 1", "t_err": "%", "r_err": "deg/100m",
                      "alignment": "none"},
        }
        atomic_write_text(json_out, json.dumps(report, indent=2) + "\n")

        def fmt(value: float | None, spec: str) -> str:
            return "n/a" if value is None else format(value, spec)

        typer.echo(f"fine-tuning on {fraction:.0%} of {len(rows)} {BENCH_PRESET} sequence(s), {steps} steps: "
                   f"{fmt(report['seconds_per_100_steps'], '.1f')} s per 100 steps")
        for stage in ("before", "before_refined", "after_network_only", "after_refined", "after"):
            typer.echo(f"  {stage:>18}: scale error {fmt(report[f'scale_error_{stage}'], '+.3f')}, "
                       f"t_err {fmt(report[f't_err_{stage}'], '.2f')} %, "
                       f"r_err {fmt(report[f'r_err_{stage}'], '.2f')} deg/100m (no alignment)")
