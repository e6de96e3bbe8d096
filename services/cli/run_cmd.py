"""``tgvo run``: one job on this machine, without the service (same pipeline as the worker)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Optional

import typer

ESTIMATORS = ("classical", "learned", "both")
DEVICES = ("auto", "cpu", "cuda")
ALIGNMENTS = ("none", "scale", "scale_7dof", "6dof", "7dof")


def load_params(text_or_path: str | None, overrides: dict[str, Any]) -> Any:
    """JobParams from a JSON file or a JSON string (or nothing), with command-line ``overrides`` on top.

    ``overrides`` maps dotted field names (``"outputs.depth"``) to values; None values are ignored.
    Raises InputError when the JSON does not parse or the parameters are invalid.
    """
    from pydantic import ValidationError

    from api_schemas.jobs import JobParams
    from model.errors import InputError

    data: dict[str, Any] = {}
    if text_or_path:
        candidate = Path(text_or_path)
        is_file = not text_or_path.lstrip().startswith("{") and candidate.is_file()
        source = str(candidate) if is_file else "--params"
        text = candidate.read_text() if is_file else text_or_path
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise InputError(f"{source}:{exc.lineno}: invalid JSON ({exc.msg})", code="bad_params") from None
        if not isinstance(data, dict):
            raise InputError(f"{source}: expected a JSON object of job parameters", code="bad_params")
    for dotted, value in overrides.items():
        if value is None:
            continue
        target = data
        *parents, leaf = dotted.split(".")
        for key in parents:
            target = target.setdefault(key, {})
        target[leaf] = value
    try:
        return JobParams.model_validate(data)
    except ValidationError as exc:
        problems = "; ".join(f"{'.'.join(str(p) for p in err['loc']) or 'params'}: {err['msg']}"
                             for err in exc.errors())
        raise InputError(f"invalid job parameters: {problems}", code="bad_params") from None


class StageBars:
    """A tqdm bar per pipeline stage, fed by ``progress(stage, done, total)``."""

    def __init__(self, enabled: bool = True) -> None:
        self.enabled = enabled
        self.stage: str | None = None
        self.bar = None

    def __call__(self, stage: str, done: int, total: int | None) -> None:
        from tqdm import tqdm

        if not self.enabled:
            return
        if stage != self.stage:
            self.close()
            unit = {"writing": "file", "evaluating": "estimate", "finetuning": "step", "opening": "step"}
            self.bar = tqdm(total=total, desc=f"{stage:>11}", unit=unit.get(stage, "frame"), leave=True,
                            dynamic_ncols=True)
            self.stage = stage
        if total is not None and self.bar.total != total:
            self.bar.total = total
        self.bar.update(max(done - self.bar.n, 0))

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None


def format_summary(summary: Any, out_dir: Path) -> str:
    """The few lines ``tgvo run`` prints when the job is done."""
    lines = [
        f"sequence {summary.sequence!r}: {summary.frames} frames over {summary.duration_s:.1f} s, "
        f"processed in {summary.processing_s:.1f} s",
    ]
    for name in summary.estimators:
        primary = " (primary)" if name == summary.primary_estimator and len(summary.estimators) > 1 else ""
        lines.append(f"  {name}{primary}: path length {summary.path_lengths_m.get(name, 0.0):.2f} m")
    if summary.gt_path_length_m is not None:
        lines.append(f"  ground truth: path length {summary.gt_path_length_m:.2f} m")
    if summary.evaluation:
        lines.append(f"{'estimator':<11} {'align':<10} {'t_err %':>8} {'r_err °/100m':>13} {'ATE m':>9} {'RPE m':>9}")

        def fmt(value: float | None, width: int, digits: int) -> str:
            return f"{'–':>{width}}" if value is None else f"{value:>{width}.{digits}f}"

        for name, r in summary.evaluation.items():
            lines.append(f"{name:<11} {r.alignment:<10} {fmt(r.t_err_pct, 8, 2)} {fmt(r.r_err_deg_per_100m, 13, 2)} "
                         f"{fmt(r.ate_rmse_m, 9, 3)} {fmt(r.rpe_trans_m, 9, 4)}")
            if r.reason:
                lines.append(f"  {name}: {r.reason}")
    else:
        lines.append("no ground truth: nothing evaluated")
    d = summary.disagreement
    if d is not None:
        lines.append(f"disagreement {d.estimators[0]} vs {d.estimators[1]}: {d.n_flagged} of {d.n_pairs} frame pairs "
                     f"differ by more than {d.threshold_m:g} m")
    for warning in summary.warnings:
        lines.append(f"warning: {warning}")
    report = out_dir / ("report.html" if "report.html" in summary.artifacts else "report.json")
    lines.append(f"report: {report}")
    return "\n".join(lines)


def register(app: typer.Typer, bench: typer.Typer) -> None:
    """Add ``tgvo run``."""

    @app.command("run")
    def run(
        sequence: Path = typer.Argument(..., help="KITTI folder, folder layout, archive (.zip/.tar/.tar.gz) or .mcap log"),
        estimator: str = typer.Option(None, "--estimator", "-e",
                                      help="classical | learned | both (default: learned with --checkpoint, "
                                           "else classical)"),
        checkpoint: str = typer.Option(None, "--checkpoint", help="learned model: a checkpoint file or 'default'"),
        out: Path = typer.Option(None, "--out", "-o", help="output folder (default: tgvo-runs/<sequence name>)"),
        device: str = typer.Option(None, "--device", help="auto | cpu | cuda (learned estimator; default: auto)"),
        depth: bool = typer.Option(False, "--depth", help="also write per-frame depth maps (learned)"),
        refine: Optional[bool] = typer.Option(None, "--refine/--no-refine",
                                              help="learned: photometric step-length refinement (default: on "
                                                   "when fine-tuning)"),
        params: str = typer.Option(None, "--params", help="job parameters: a JSON file or a JSON string"),
        stride: int = typer.Option(None, "--stride", help="use every n-th stereo pair"),
        max_frames: int = typer.Option(None, "--max-frames", help="stop after this many stereo pairs"),
        align: str = typer.Option(None, "--align", help="evaluation alignment: none|scale|scale_7dof|6dof|7dof"),
        quiet: bool = typer.Option(False, "--quiet", "-q", help="no progress bars"),
    ) -> None:
        """Estimate the trajectory of SEQUENCE and write trajectories, plots and a report.

        Command-line options override the same fields of --params.
        """
        from model.errors import InputError

        for value, choices, flag in ((estimator, ESTIMATORS, "--estimator"), (device, DEVICES, "--device"),
                                     (align, ALIGNMENTS, "--align")):
            if value is not None and value not in choices:
                typer.echo(f"error: {flag} must be one of {', '.join(choices)}, got {value!r}", err=True)
                raise typer.Exit(2)
        if checkpoint is not None and estimator is None:  # naming a model asks for it
            estimator = "learned"
        bars = StageBars(enabled=not quiet)
        try:
            job_params = load_params(params, {
                "estimator": estimator, "checkpoint": checkpoint, "device": device, "stride": stride,
                "max_frames": max_frames, "alignment": align, "outputs.depth": True if depth else None,
                "refine": refine,
            })
            from services.worker.pipeline import run_pipeline

            out_dir = out if out is not None else Path("tgvo-runs") / (sequence.name.split(".")[0] or "sequence")
            summary = run_pipeline(sequence, out_dir, job_params, progress=bars)
        except InputError as exc:
            bars.close()
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(2) from None
        bars.close()
        typer.echo(format_summary(summary, out_dir))
