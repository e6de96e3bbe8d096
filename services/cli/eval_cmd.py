"""``tgvo eval``: score trajectory files against ground truth (KITTI t_err/r_err, ATE, RPE), optionally plot.

Exit codes: 0 on success, 2 when an input is unusable (a missing or malformed file, prediction frames that
ground truth lacks, a bad option), with the message on stderr and no traceback.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Optional

import typer

from api_schemas.reports import ALIGNMENT_MODES, EvaluationReport, EvaluationResults
from model.errors import InputError

USAGE_ERROR = 2


def _fail(message: str) -> None:
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(USAGE_ERROR)


def _labels(pred_paths: list[Path], names: list[str]) -> list[str]:
    """One label per prediction: the given names, else the file stems (with the folder when stems clash)."""
    if names:
        if len(names) != len(pred_paths):
            raise InputError(f"got {len(names)} --name for {len(pred_paths)} --pred; give one per prediction or none",
                             code="bad_option")
        return list(names)
    stems = [p.stem for p in pred_paths]
    if len(set(stems)) == len(stems):
        return stems
    return [f"{p.parent.name}/{p.stem}" if stems.count(p.stem) > 1 else p.stem for p in pred_paths]


def _fmt(value: float | None, digits: int) -> str:
    return "n/a" if value is None else f"{value:.{digits}f}"


def format_table(reports: list[EvaluationReport]) -> str:
    """A fixed-width text table, one row per report, then the reason for any missing KITTI numbers."""
    header = ["name", "frames", "t_err %", "r_err deg/100m", "ATE m", "RPE m", "RPE deg", "scale", "segments"]
    rows = [[r.name or "-", str(r.n_frames), _fmt(r.t_err_pct, 3), _fmt(r.r_err_deg_per_100m, 3),
             _fmt(r.ate_rmse_m, 3), _fmt(r.rpe_trans_m, 4), _fmt(r.rpe_rot_deg, 4), f"{r.scale:.4f}",
             str(r.n_segments)] for r in reports]
    widths = [max(len(row[i]) for row in [header] + rows) for i in range(len(header))]

    def line(cells: list[str]) -> str:
        return "  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(cells, widths)))

    out = [line(header), line(["-" * w for w in widths])] + [line(row) for row in rows]
    if reports:
        out.append(f"alignment: {reports[0].alignment}; ground truth: {reports[0].n_gt_frames} frames")
    out += [f"{r.name or '-'}: no KITTI error: {r.reason}" for r in reports if r.reason]
    return "\n".join(out)


def _write_plots(folder: Path, gt, predictions: dict, reports: dict[str, EvaluationReport], alignment: str) -> list[Path]:
    from model.evaluation import aligned_in_ground_truth_frame
    from model.plots import plot_errors_vs_length, plot_errors_vs_speed, plot_top_view

    views = {name: aligned_in_ground_truth_frame(gt, pred, alignment) for name, pred in predictions.items()}
    return [
        plot_top_view(folder / "top_view.png", gt.relative_to_first(), views),
        plot_errors_vs_length(folder / "errors_vs_length.png", reports),
        plot_errors_vs_speed(folder / "errors_vs_speed.png", reports),
    ]


def register(app: typer.Typer, bench: typer.Typer) -> None:
    """Add ``tgvo eval``."""

    @app.command("eval")
    def eval_command(
        gt: Path = typer.Option(..., "--gt", help="ground-truth trajectory file (KITTI, TUM or JSON)"),
        pred: list[Path] = typer.Option(..., "--pred", help="predicted trajectory file; repeat for several"),
        align: str = typer.Option("none", "--align", help=f"alignment: {', '.join(ALIGNMENT_MODES)}"),
        fmt: Optional[str] = typer.Option(None, "--format",
                                          help="file format of all inputs: kitti, tum or json (default: guess)"),
        json_out: Optional[str] = typer.Option(None, "--json",
                                               help="write the report as JSON to this file ('-' for stdout)"),
        plots: Optional[Path] = typer.Option(None, "--plots", help="write PNG plots into this folder"),
        name: Optional[list[str]] = typer.Option(None, "--name", help="label per --pred, in the same order"),
    ) -> None:
        """Evaluate predicted trajectories against ground truth (KITTI t_err/r_err, ATE, RPE)."""
        from tqdm import tqdm

        from model.evaluation import evaluate
        from model.trajectory import FORMATS, guess_format, match_frames_by_time, read_trajectory

        try:
            if align not in ALIGNMENT_MODES:
                raise InputError(f"--align {align!r}: choose from {', '.join(ALIGNMENT_MODES)}", code="bad_option")
            if fmt is not None and fmt not in FORMATS:
                raise InputError(f"--format {fmt!r}: choose from {', '.join(FORMATS)}", code="bad_option")
            labels = _labels(pred, name or [])
            ground_truth = read_trajectory(gt, fmt)
            predictions, reports = {}, {}
            for label, path in tqdm(list(zip(labels, pred)), desc="evaluating", unit="file",
                                    disable=len(pred) < 2, file=sys.stderr):
                trajectory = read_trajectory(path, fmt)
                if (fmt or guess_format(path)) == "tum":  # TUM has no frame indices: match stamps to GT
                    trajectory = match_frames_by_time(ground_truth, trajectory)
                try:
                    reports[label] = evaluate(ground_truth, trajectory, align, name=label)
                except InputError as exc:
                    raise InputError(f"{path}: {exc}", code=exc.code) from None
                predictions[label] = trajectory
        except InputError as exc:
            _fail(str(exc))

        results = list(reports.values())
        document = results[0] if len(results) == 1 else EvaluationResults(results=results)
        text = document.model_dump_json(indent=2)
        if json_out == "-":
            typer.echo(text)
        else:
            typer.echo(format_table(results))
            if json_out is not None:
                from model.atomic import atomic_write_text

                atomic_write_text(Path(json_out), text + "\n")
                typer.echo(f"report written to {json_out}")
        if plots is not None:
            for written in _write_plots(plots, ground_truth, predictions, reports, align):
                typer.echo(f"plot written to {written}", err=json_out == "-")
