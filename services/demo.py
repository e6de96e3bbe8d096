"""``tgvo demo``: render a synthetic drive, run it through the service, and show where the report is.

It uses a service already answering at ``url`` when there is one, else starts the embedded one (private
Redis, one worker, API on a free local port, auth off) for the duration of the demo. The estimator is
``both`` when a learned checkpoint is packaged, else ``classical``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

@dataclass
class DemoResult:
    """What the demo produced."""

    job: dict
    results_dir: Path
    report: Path
    sequence_dir: Path
    service_url: str
    embedded: bool


def render_demo_sequence(out_dir: Path, frames: int, size: tuple[int, int], seed: int,
                         on_frame: Callable[[int, int | None], None] | None = None) -> Path:
    """Render a kitti-like synthetic sequence of ``size`` (H, W) into the folder layout under ``out_dir``."""
    from model.data.folder import write_folder_sequence
    from model.synthetic import make_sequence

    sequence = make_sequence(preset="kitti-like", frames=frames, seed=seed, size=size)
    return write_folder_sequence(sequence, out_dir, progress=on_frame)


def default_estimator() -> str:
    """``both`` when the packaged learned model exists, else ``classical``."""
    from services.worker.pipeline import DEFAULT_CHECKPOINT

    return "both" if DEFAULT_CHECKPOINT.is_file() else "classical"


def run_demo(out_dir: Path, *, frames: int, size: tuple[int, int], seed: int, url: str | None, token: str | None,
             estimator: str | None, on_stage: Callable[[str], None], on_frame: Callable[[int, int | None], None],
             on_job: Callable[[dict], None], workers: int = 1) -> DemoResult:
    """Render, submit, wait and fetch; see the module docstring."""
    from services.client import ServiceClient
    from services.embedded import EmbeddedService, free_port
    from services.settings import get_settings

    out_dir = Path(out_dir).resolve()
    on_stage(f"rendering {frames} synthetic stereo frames at {size[0]}x{size[1]}")
    sequence_dir = render_demo_sequence(out_dir / "sequence", frames, size, seed, on_frame)
    params = {"estimator": estimator or default_estimator()}

    client = ServiceClient(url, token)
    embedded = None
    if not client.healthy():
        client.close()
        on_stage("no service answering: starting the embedded one (Redis, worker, API)")
        settings = get_settings(data_dir=out_dir / "service", auth_enabled=False)
        embedded = EmbeddedService(settings, port=free_port(), workers=workers).start()
        client = ServiceClient(embedded.url, None)
    try:
        on_stage(f"submitting to {client.url} (estimator {params['estimator']})")
        job = client.submit_file(sequence_dir, params)
        job = client.wait(job["id"], on_update=on_job, poll_s=0.3)
        results_dir = out_dir / "results"
        if job["status"] == "succeeded":
            client.fetch_all(job["id"], results_dir)
        report = results_dir / ("report.html" if (results_dir / "report.html").exists() else "report.json")
        return DemoResult(job=job, results_dir=results_dir, report=report, sequence_dir=sequence_dir,
                          service_url=client.url, embedded=embedded is not None)
    finally:
        client.close()
        if embedded is not None:
            on_stage("stopping the embedded service")
            embedded.stop()
