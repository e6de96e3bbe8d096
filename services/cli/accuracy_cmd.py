"""``tgvo bench accuracy``: t_err, r_err and ATE of every estimator on held-out synthetic drives.

``tgvo bench accuracy --json OUT [--checkpoint default] [--variant CKPT ...]`` renders (once, cached) the
kitti-like and malaga-like evaluation drives, runs the learned default model (F2FPE and TAPE), each
``--variant`` checkpoint (the ablation rows) and the classical VO, and writes the JSON document of
:func:`services.accuracy_bench.run_accuracy_bench`; ``--plots DIR`` also draws each drive's top view.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from services.cli.classical_cmd import DEFAULT_CACHE

USAGE_ERROR = 2


def _seeds(text: str) -> list[int]:
    try:
        return [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise typer.BadParameter(f"{text!r} is not a comma-separated list of seeds") from None


def register(app: typer.Typer, bench: typer.Typer) -> None:
    """Add ``tgvo bench accuracy``."""

    @bench.command("accuracy")
    def bench_accuracy(
        json_out: Path = typer.Option(..., "--json", help="write the results here (JSON)"),
        checkpoint: str = typer.Option("default", "--checkpoint", help="learned model: 'default' or a file"),
        variant: list[Path] = typer.Option([], "--variant", help="another checkpoint to score (repeat)"),
        kitti_seeds: str = typer.Option("1,3,4", "--kitti-seeds", help="kitti-like seeds (comma-separated)"),
        kitti_frames: int = typer.Option(800, "--kitti-frames", min=10, help="frames per kitti-like drive"),
        malaga_seeds: str = typer.Option("1,2", "--malaga-seeds", help="malaga-like seeds ('' for none)"),
        malaga_frames: int = typer.Option(600, "--malaga-frames", min=10, help="frames per malaga-like drive"),
        scale: float = typer.Option(0.5, "--scale", min=0.05, max=1.0,
                                    help="render at this fraction of each preset's own size"),
        classical: bool = typer.Option(True, "--classical/--no-classical", help="score the classical VO too"),
        tape: bool = typer.Option(True, "--tape/--no-tape", help="score TAPE's own poses too"),
        refine: bool = typer.Option(False, "--refine/--no-refine",
                                    help="also score F2FPE with photometric step-length refinement"),
        mirror_average: bool = typer.Option(False, "--mirror-average/--no-mirror-average",
                                            help="also score F2FPE averaged with its reading of the mirrored pair"),
        plots: Optional[Path] = typer.Option(None, "--plots", help="write each drive's top view here (PNG)"),
        cache_dir: Path = typer.Option(DEFAULT_CACHE, "--cache-dir", help="rendered drives are kept here"),
        workers: int = typer.Option(2, "--workers", min=1, help="render processes"),
        device: str = typer.Option("cpu", "--device", help="cpu | cuda | auto"),
        progress: bool = typer.Option(True, "--progress/--no-progress", help="show progress bars"),
    ) -> None:
        """The README's accuracy table: KITTI t_err / r_err and ATE, no alignment, per estimator and drive."""
        from model.atomic import atomic_write_text
        from model.errors import InputError
        from model.synthetic.presets import preset_calibration
        from services.accuracy_bench import BenchSequence, run_accuracy_bench
        from services.cli.classical_cmd import _run_with_bar
        from services.worker.pipeline import default_checkpoint_resolver

        try:
            checkpoint_path = default_checkpoint_resolver(checkpoint)
            for path in variant:
                if not path.is_file():
                    raise InputError(f"{path}: checkpoint file not found", code="not_found")
        except InputError as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(USAGE_ERROR) from None

        def size_of(preset: str) -> tuple[int, int]:
            calib = preset_calibration(preset)
            return max(32, round(calib.height * scale)), max(32, round(calib.width * scale))

        specs = ([BenchSequence("kitti-like", s, kitti_frames, size_of("kitti-like")) for s in _seeds(kitti_seeds)]
                 + [BenchSequence("malaga-like", s, malaga_frames, size_of("malaga-like"))
                    for s in _seeds(malaga_seeds)])
        trajectories: dict[str, dict] = {}

        def keep(label: str, sequence, result) -> None:
            entry = trajectories.setdefault(sequence.name, {"gt": sequence.ground_truth, "estimates": {}})
            entry["estimates"][label] = result.trajectory

        def run(estimator, sequence, desc: str):
            return _run_with_bar(estimator, sequence, desc, progress)

        report = run_accuracy_bench(checkpoint_path, variant, specs, cache_dir, run, classical=classical, tape=tape,
                                    refine=refine, mirror_average=mirror_average,
                                    workers=workers, device=device, show_progress=progress,
                                    on_result=keep if plots is not None else None)
        report["options"] = {"kitti_seeds": _seeds(kitti_seeds), "kitti_frames": kitti_frames,
                             "malaga_seeds": _seeds(malaga_seeds), "malaga_frames": malaga_frames, "scale": scale}
        if plots is not None:
            from model.plots import plot_top_view

            plots.mkdir(parents=True, exist_ok=True)
            report["plots"] = [str(plot_top_view(plots / f"{name}.png", entry["gt"], entry["estimates"]))
                               for name, entry in trajectories.items()]
        atomic_write_text(json_out, json.dumps(report, indent=2) + "\n")
        typer.echo(json.dumps({"summary": report["summary"], "ablation": report["ablation"],
                               "stationary": report["stationary"]}, indent=2))
