"""``tgvo distil``: fit a trained model's F2FPE pose path to the classical estimator's steps
(:mod:`model.training.pose_distillation`; beyond the paper).

``tgvo distil --checkpoint CKPT --data PATH [--data PATH ...] --out DIR [--monitor PATH ...]`` leaves
``DIR/last.ckpt``, ``DIR/average.ckpt`` (the moving average of the weights), ``DIR/distil_config.json`` and
``DIR/distil_log.jsonl``. ``PATH`` is read as ``tgvo train --data`` reads it.

Exit codes: 0 on success, 2 when an input or option is unusable (message on stderr, no traceback).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

USAGE_ERROR = 2


def register(app: typer.Typer, bench: typer.Typer) -> None:
    """Add ``tgvo distil``."""
    del bench

    @app.command("distil")
    def distil(
        data: list[str] = typer.Option(..., "--data", help="training sequence (repeat for several)"),
        out: Path = typer.Option(..., "--out", help="output folder"),
        checkpoint: str = typer.Option("default", "--checkpoint", help="the starting checkpoint file or 'default'"),
        monitor: list[str] = typer.Option([], "--monitor", help="sequence kept out of training and scored in "
                                                                  "the log (repeat for several)"),
        steps: Optional[int] = typer.Option(None, "--steps", help="optimiser steps"),
        batch_size: Optional[int] = typer.Option(None, "--batch-size", help="pairs per step"),
        lr: Optional[float] = typer.Option(None, "--lr", help="Adam's starting learning rate"),
        rotation_m_per_rad: Optional[float] = typer.Option(
            None, "--rotation-weight", help="metres of translation error that a radian of rotation error counts as"),
        seed: Optional[int] = typer.Option(None, "--seed", help="random seed"),
        cache: Optional[Path] = typer.Option(None, "--cache", help="keep frames, pose hints and flows here"),
        quiet: bool = typer.Option(False, "--quiet", "-q", help="no progress bar"),
    ) -> None:
        """Fit F2FPE's encoder and pose estimator to the classical stereo VO's steps on training sequences."""
        from tqdm import tqdm

        from model.errors import InputError
        from model.training.data import open_training_sequences
        from model.training.pose_distillation import DistillationConfig, distil_checkpoint
        from services.worker.pipeline import default_checkpoint_resolver

        options = {"steps": steps, "batch_size": batch_size, "lr": lr, "rotation_m_per_rad": rotation_m_per_rad,
                   "seed": seed}
        bars: dict[str, tqdm] = {}

        def progress(what: str, done: int, total: int) -> None:
            if quiet:
                return
            if what not in bars:
                bars[what] = tqdm(total=total, desc=f"distil: {what}", unit=what[:-1], dynamic_ncols=True)
            bars[what].update(done - bars[what].n)

        try:
            config = DistillationConfig(**{k: v for k, v in options.items() if v is not None})
            checkpoint_path = default_checkpoint_resolver(checkpoint)
            sequences = open_training_sequences(data, work_dir=out / "extract")
            monitored = open_training_sequences(monitor, work_dir=out / "extract") if monitor else []
            result = distil_checkpoint(checkpoint_path, sequences, out, config, monitored, cache, progress)
        except (InputError, ValueError) as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(USAGE_ERROR) from None
        finally:
            for bar in bars.values():
                bar.close()
        typer.echo(json.dumps({"last": str(result.last), "average": str(result.average),
                               "log": str(result.log), "last_row": result.last_row}, indent=2))
