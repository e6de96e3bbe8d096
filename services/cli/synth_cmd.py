"""``tgvo synth``: render a synthetic stereo driving sequence; ``tgvo bench synth``: rendering speed.

``tgvo synth --preset kitti-like --frames 200 --seed 0 --out DIR`` writes the KITTI odometry layout
(images, depth, optional flow, calib.txt, times.txt, poses) under DIR; ``--format folder`` the plain folder
layout and ``--format mcap`` one MCAP log. The same arguments give byte-identical files, whatever
``--workers``. Exit code 2 with a message on stderr for unusable options.

``tgvo bench synth --json OUT`` renders stereo pairs (with depth, without flow or file writing) and reports
pairs per second at 256x512 and at the preset's full size, in this process and with worker processes, plus
CPU milliseconds per pair (``cpu_ms_per_pair_*``), which a loaded shared machine distorts much less than
wall-clock rates; ``load_average_1min_at_start`` says how busy the machine was.
"""

from __future__ import annotations

import json
import os
import platform
import sys
import time
from pathlib import Path
from typing import Optional

import typer

from model.camera import parse_image_size
from model.errors import InputError

USAGE_ERROR = 2


def _fail(message: str) -> None:
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(USAGE_ERROR)


def parse_size(text: str | None) -> tuple[int, int] | None:
    """``"HxW"`` (e.g. ``256x512``) -> ``(H, W)``; None or empty stays None."""
    return parse_image_size(text) if text else None


def _default_workers(frames: int) -> int:
    return 1 if frames < 40 else max(1, min(2, os.cpu_count() or 1))


def _machine_facts() -> dict:
    cpu = platform.processor() or ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    load = os.getloadavg() if hasattr(os, "getloadavg") else (None, None, None)
    import numpy

    return {"cpu_count": os.cpu_count(), "cpu_model": cpu, "python": platform.python_version(),
            "numpy": numpy.__version__, "threads": 1, "load_average_1min_at_start": load[0]}


def _time_pairs(scenario, frames: int, start: int = 1) -> tuple[float, float]:
    """``(pairs per second of wall time, CPU milliseconds per pair)`` rendering ``frames`` frames in this
    process after one warm-up frame. CPU time is what a busy shared machine distorts least."""
    scenario.render(0, with_flow=False)
    t0, c0 = time.perf_counter(), time.process_time()
    for i in range(start, start + frames):
        scenario.render(i % scenario.frames, with_flow=False)
    return frames / (time.perf_counter() - t0), (time.process_time() - c0) / frames * 1e3


def _time_pairs_parallel(scenario, frames: int, workers: int) -> float:
    """Pairs per second with ``workers`` processes, excluding their start-up (scene build, imports)."""
    from model.synthetic.parallel import pool, render_pair

    with pool(scenario.recipe, workers) as executor:
        list(executor.map(render_pair, range(workers)))  # start-up and warm-up
        t0 = time.perf_counter()
        list(executor.map(render_pair, range(frames), chunksize=2))
        return frames / (time.perf_counter() - t0)


def register(app: typer.Typer, bench: typer.Typer) -> None:
    """Add ``tgvo synth`` and ``tgvo bench synth``."""

    @app.command("synth")
    def synth_command(
        out: Path = typer.Option(..., "--out", help="output folder"),
        preset: str = typer.Option("kitti-like", "--preset", help="kitti-like or malaga-like"),
        frames: int = typer.Option(100, "--frames", help="number of stereo pairs (10 Hz)"),
        seed: int = typer.Option(0, "--seed", help="world and drive seed; same seed, same bytes"),
        fmt: str = typer.Option("kitti", "--format", help="kitti, folder or mcap"),
        size: Optional[str] = typer.Option(None, "--size", help="HxW, e.g. 256x512 (default: the preset's size)"),
        stops: str = typer.Option("auto", "--stops",
                                  help="auto, none, or START:DURATION[,START:DURATION...] in seconds, e.g. 5:20"),
        lighting: Optional[str] = typer.Option(None, "--lighting",
                                               help="static, exposure, shadows, all (or joined with +); "
                                                    "default: the preset's"),
        noise: Optional[float] = typer.Option(None, "--noise", help="sensor noise std in [0,1] units"),
        flow: bool = typer.Option(False, "--flow", help="also write flow_2/ (KITTI flow PNGs; kitti format only)"),
        suspension: bool = typer.Option(True, "--suspension/--no-suspension", help="pitch/roll from the suspension"),
        brake: Optional[float] = typer.Option(None, "--brake",
                                              help="braking rate in m/s^2 before stops and bends (default 2.5)"),
        sequence_id: str = typer.Option("00", "--sequence", help="KITTI sequence folder name"),
        workers: Optional[int] = typer.Option(None, "--workers", help="render processes (default: up to 2)"),
        quiet: bool = typer.Option(False, "--quiet", "-q", help="no progress bar"),
    ) -> None:
        """Render a synthetic stereo driving sequence with exact ground truth."""
        from tqdm import tqdm

        from model.synthetic import make_scenario
        from model.synthetic.motion import MotionConfig
        from model.synthetic.writers import FORMATS, write_scenario

        try:
            if fmt not in FORMATS:
                raise InputError(f"--format {fmt!r}: choose from {', '.join(FORMATS)}", code="bad_option")
            if frames < 1:
                raise InputError(f"--frames must be >= 1, got {frames}", code="bad_option")
            if flow and fmt != "kitti":
                raise InputError("--flow is written only with --format kitti", code="bad_option")
            if workers is not None and workers < 1:
                raise InputError(f"--workers must be >= 1, got {workers}", code="bad_option")
            if brake is not None and not 0 < brake < float("inf"):
                raise InputError(f"--brake must be a finite rate > 0 m/s^2, got {brake}", code="bad_option")
            motion = None if brake is None else MotionConfig(brake_mps2=brake)
            scenario = make_scenario(preset, frames, seed, parse_size(size), stops, lighting, noise, suspension,
                                     motion=motion)
        except InputError as exc:
            _fail(str(exc))
        n_workers = workers if workers is not None else _default_workers(frames)
        with tqdm(total=frames, desc=f"synth {preset} seed {seed}", unit="pair", file=sys.stderr,
                  disable=quiet) as bar:
            try:
                path = write_scenario(scenario, out, fmt, sequence_id=sequence_id, flow=flow, workers=n_workers,
                                      progress=lambda done, total: bar.update(done - bar.n))
            except InputError as exc:
                _fail(str(exc))
        gt = scenario.ground_truth
        typer.echo(f"wrote {frames} frames ({gt.path_length_m():.0f} m, {len(scenario.drive.stops)} stops) to {path}")

    @bench.command("synth")
    def bench_synth(
        json_out: Optional[str] = typer.Option(None, "--json", help="write the figures as JSON here ('-' = stdout)"),
        preset: str = typer.Option("kitti-like", "--preset", help="preset whose full size is measured"),
        frames: int = typer.Option(30, "--frames", help="pairs timed at 256x512 (full size: a third)"),
        workers: int = typer.Option(2, "--workers", help="processes for the parallel figure (0 = skip)"),
        seed: int = typer.Option(0, "--seed"),
    ) -> None:
        """Stereo pairs rendered per second at 256x512 and at full size (with depth, no flow, no files)."""
        from model.synthetic import make_scenario

        try:
            small = make_scenario(preset, frames + 2, seed, (256, 512), noise=None)
            full = make_scenario(preset, max(frames // 3, 3) + 2, seed, None, noise=None)
        except InputError as exc:
            _fail(str(exc))
        result = {"preset": preset, "frames_256x512": frames, "frames_full": max(frames // 3, 3),
                  "full_size_hw": [full.calibration.height, full.calibration.width], **_machine_facts()}
        rate, cpu_ms = _time_pairs(small, frames)
        result["pairs_per_s_256x512"] = round(rate, 2)
        result["cpu_ms_per_pair_256x512"] = round(cpu_ms, 1)
        rate, cpu_ms = _time_pairs(full, max(frames // 3, 3))
        result["pairs_per_s_full"] = round(rate, 2)
        result["cpu_ms_per_pair_full"] = round(cpu_ms, 1)
        if workers > 1:
            result["workers"] = workers
            result[f"pairs_per_s_256x512_{workers}proc"] = round(_time_pairs_parallel(small, frames, workers), 2)
            result[f"pairs_per_s_full_{workers}proc"] = round(
                _time_pairs_parallel(full, max(frames // 3, 3), workers), 2)
        text = json.dumps(result, indent=2)
        if json_out and json_out != "-":
            Path(json_out).parent.mkdir(parents=True, exist_ok=True)
            Path(json_out).write_text(text + "\n")
        typer.echo(text)
