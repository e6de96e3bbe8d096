"""``tgvo inspect LOG.mcap`` (what a stereo log holds and what a job would read) and ``tgvo bench ingest``.

Exit codes of ``inspect``: 0 when a job could read the log, 2 when it could not (the reason is printed and
written to the JSON's ``error``), or when the file is not an MCAP log.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Optional

import typer

USAGE_ERROR = 2


def format_inspection(report: dict[str, Any]) -> str:
    """The human-readable view of :func:`model.data.mcap_reader.inspect_mcap`'s report."""
    lines = [f"{report['path']}: {report['file_bytes'] / 1e6:.1f} MB, {report['duration_s']:.2f} s, "
             f"read mode {report['read_mode']}"]
    if report["salvage"]:
        lines.append(f"  truncated: {report['salvage']['messages_before_cut']} messages readable before the cut")
    rows = [("topic", "type", "count", "rate Hz")]
    for t in report["topics"]:
        rate = "-" if t["rate_hz"] is None else f"{t['rate_hz']:.2f}"
        rows.append((t["topic"], t["type"] or "-", "-" if t["count"] is None else str(t["count"]), rate))
    widths = [max(len(r[i]) for r in rows) for i in range(4)]
    for row in rows:
        lines.append("  " + "  ".join(c.ljust(w) if i < 2 else c.rjust(w) for i, (c, w) in enumerate(zip(row, widths))))
    if report["error"]:
        lines.append(f"not usable as a stereo log: {report['error']}")
        return "\n".join(lines)
    lines.append(f"stereo: {report['left_topic']} + {report['right_topic']} "
                 f"({report['topic_choice'].get('images', '')})")
    lines.append(f"  pairs {report['pairs']}, unmatched {report['unmatched']} {report['unmatched_by_side']}, "
                 f"dropped {report['dropped']}, max pair offset {report['max_pair_offset_s'] * 1e3:.2f} ms"
                 + (f", {report['stereo_rate_hz']:.2f} Hz" if report["stereo_rate_hz"] else ""))
    cal = report["calibration"]
    lines.append(f"calibration ({cal.get('source')}): {report['image_size'][0]}x{report['image_size'][1]}, "
                 f"fx {cal['fx']:.2f} fy {cal['fy']:.2f} cx {cal['cx']:.2f} cy {cal['cy']:.2f}, "
                 f"baseline {report['baseline_m']:.4f} m"
                 + (f" from {cal['baseline_source']}" if cal.get("baseline_source") else "")
                 + (f", rectify {cal['rectified']}" if cal.get("rectified") else ""))
    for warning in cal.get("warnings", []):
        lines.append(f"  warning: {warning}")
    gt = report["ground_truth"]
    if report["ground_truth_topic"]:
        lines.append(f"ground truth: {report['ground_truth_topic']} ({gt.get('how')}), frames {gt.get('frames')}, "
                     f"{gt.get('poses')} of {gt.get('of_frames')} frames")
    else:
        lines.append("ground truth: none" + (f" ({gt['notes'][0]})" if gt and gt.get("notes") else ""))
    lines += [f"note: {n}" for n in report["notes"]]
    return "\n".join(lines)


def register(app: typer.Typer, bench: typer.Typer) -> None:
    """Add ``tgvo inspect`` and ``tgvo bench ingest``."""

    @app.command("inspect")
    def inspect_command(
        log: Path = typer.Argument(..., help="the MCAP log"),
        json_out: Optional[Path] = typer.Option(None, "--json", help="also write the report as JSON here"),
        left_topic: Optional[str] = typer.Option(None, help="left image topic (guessed if not given)"),
        right_topic: Optional[str] = typer.Option(None, help="right image topic (guessed if not given)"),
        ground_truth_topic: Optional[str] = typer.Option(None, help="ground-truth topic ('none' for none)"),
        pair_tolerance_s: float = typer.Option(0.005, help="largest left/right stamp difference of a pair, s"),
    ) -> None:
        """Show a log's topics, calibration and stereo pairs, and what a job would use."""
        from model.atomic import atomic_write_text
        from model.data.mcap_reader import inspect_mcap
        from model.errors import InputError

        options = {"left_topic": left_topic, "right_topic": right_topic, "ground_truth_topic": ground_truth_topic,
                   "pair_tolerance_s": pair_tolerance_s}
        try:
            report = inspect_mcap(log, **options)
        except InputError as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(USAGE_ERROR) from None
        typer.echo(format_inspection(report))
        if json_out is not None:
            atomic_write_text(json_out, json.dumps(report, indent=2, default=str))
        if report["error"]:
            raise typer.Exit(USAGE_ERROR)

    @bench.command("ingest")
    def bench_ingest(
        json_out: Optional[Path] = typer.Option(None, "--json", help="write the figures as JSON here"),
        frames: int = typer.Option(60, help="stereo pairs in the throughput logs"),
        width: int = typer.Option(640, help="image width, px"),
        height: int = typer.Option(480, help="image height, px"),
        rss_frames: int = typer.Option(30, help="pairs in the short RSS log (the long one has 10x)"),
        repeats: int = typer.Option(3, help="timed repetitions (the best is kept)"),
        work_dir: Optional[Path] = typer.Option(None, help="where the logs are written (a temp folder if not)"),
    ) -> None:
        """Ingest throughput (raw and JPEG logs) against a bare mcap reader, and peak RSS for a 10x longer log."""
        from model.data.ingest_benchmark import run_ingest_benchmark

        result = run_ingest_benchmark(frames=frames, width=width, height=height, rss_frames=rss_frames,
                                      repeats=repeats, work_dir=work_dir, progress=True)
        text = json.dumps(result, indent=2)
        typer.echo(text)
        if json_out is not None:
            from model.atomic import atomic_write_text

            atomic_write_text(json_out, text + "\n")
