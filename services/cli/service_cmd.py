"""Running the service: ``tgvo serve``, ``tgvo token create|list``, ``tgvo demo`` and ``tgvo bench service``.

The client commands that talk to a running service are in :mod:`services.cli.client_cmd`.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import typer

from services.cli.client_cmd import TOKEN_HELP, URL_HELP, JobBars, call, fail, print_outcome


def _parse_size(text: str) -> tuple[int, int]:
    from model.camera import parse_image_size
    from model.errors import InputError

    try:
        return parse_image_size(text)
    except InputError as exc:
        raise typer.BadParameter(str(exc)) from None


def register(app: typer.Typer, bench: typer.Typer) -> None:
    """Add ``serve``, ``token``, ``demo`` and ``tgvo bench service``."""

    @app.command("serve")
    def serve(
        host: str = typer.Option("127.0.0.1", help="address the API listens on"),
        port: int = typer.Option(8000, help="API port"),
        data_dir: Path = typer.Option(None, "--data-dir", help="job records, uploads, artifacts (default "
                                                               "$TGVO_DATA_DIR or ./.tgvo)"),
        workers: int = typer.Option(1, min=1, help="worker processes (jobs run in parallel)"),
        no_auth: bool = typer.Option(False, "--no-auth", help="accept requests without a token"),
        redis_url: str = typer.Option(None, "--redis-url", help="use this Redis instead of starting one"),
    ) -> None:
        """Run the API, a worker and a private Redis on this machine until Ctrl-C."""
        import logging

        from services.embedded import EmbeddedService
        from services.settings import get_settings

        logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
        overrides: dict[str, Any] = {}
        if data_dir is not None:
            overrides["data_dir"] = data_dir
        if no_auth:
            overrides["auth_enabled"] = False
        settings = get_settings(**overrides)
        service = EmbeddedService(settings, host=host, port=port, workers=workers, redis_url=redis_url, quiet=False)
        typer.echo(f"tgvo serving on http://{host}:{port} (data in {settings.resolved_data_dir}; "
                   f"auth {'on' if settings.auth_enabled else 'off'}; {workers} worker process(es))")
        if settings.auth_enabled:
            typer.echo("create a token with: tgvo token create --tenant NAME"
                       + (f" --data-dir {data_dir}" if data_dir else ""))
        service.serve_forever()

    token_app = typer.Typer(help="API tokens (stored hashed in the data dir).", no_args_is_help=True)
    app.add_typer(token_app, name="token")

    @token_app.command("create")
    def token_create(
        tenant: str = typer.Option(..., "--tenant", help="the tenant the token acts for"),
        data_dir: Path = typer.Option(None, "--data-dir", help="the service's data dir (default $TGVO_DATA_DIR "
                                                               "or ./.tgvo)"),
    ) -> None:
        """Create a token for TENANT and print it (only its hash is stored: keep it)."""
        from model.errors import InputError
        from services.settings import get_settings
        from services.tokens import TokenStore

        settings = get_settings(**({"data_dir": data_dir} if data_dir is not None else {}))
        try:
            token, entry = TokenStore(settings.resolved_data_dir).create(tenant)
        except InputError as exc:
            fail(f"error: {exc}", 2)
        typer.echo(token)
        typer.echo(f"token {entry.token_id} for tenant {entry.tenant!r} stored (hashed) in "
                   f"{settings.resolved_data_dir / 'auth'}", err=True)

    @token_app.command("list")
    def token_list(
        data_dir: Path = typer.Option(None, "--data-dir", help="the service's data dir"),
    ) -> None:
        """List token ids and tenants (never the tokens)."""
        from services.settings import get_settings
        from services.tokens import TokenStore

        settings = get_settings(**({"data_dir": data_dir} if data_dir is not None else {}))
        for entry in TokenStore(settings.resolved_data_dir).list():
            typer.echo(f"{entry.token_id}  {entry.tenant}")

    @app.command("demo")
    def demo(
        out: Path = typer.Option(Path("tgvo-demo"), "--out", help="folder for the sequence and the results"),
        frames: int = typer.Option(320, min=2, help="frames to render (10 Hz; 320 frames drive 100-200 m, depending on the stops)"),
        size: str = typer.Option("188x620", help="image size HxW (the kitti-like preset, scaled)"),
        seed: int = typer.Option(1, help="world seed"),
        estimator: str = typer.Option(None, help="classical, learned or both (default: both when a learned "
                                                 "model is packaged, else classical)"),
        url: str = typer.Option(None, "--url", help=URL_HELP + "; a local embedded service starts if none answers"),
        token: str = typer.Option(None, "--token", help=TOKEN_HELP),
    ) -> None:
        """Render a synthetic drive, run it through the service and print where the report is."""
        from tqdm import tqdm

        from services.demo import run_demo

        render_bar = tqdm(total=frames, desc="     render", unit="frame", dynamic_ncols=True)
        bars = JobBars()

        def on_frame(done: int, total: int | None) -> None:
            render_bar.update(done - render_bar.n)
            if done >= frames:
                render_bar.close()

        try:
            result = call(run_demo, out, frames=frames, size=_parse_size(size), seed=seed, url=url, token=token,
                           estimator=estimator, on_stage=lambda text: tqdm.write(text), on_frame=on_frame,
                           on_job=bars)
        finally:
            render_bar.close()
            bars.close()
        print_outcome(result.job)
        if result.job["status"] != "succeeded":
            raise typer.Exit(1)
        typer.echo(f"report: {result.report}")

    @bench.command("service")
    def bench_service(
        json_out: Path = typer.Option(..., "--json", help="write the figures here"),
        jobs: int = typer.Option(20, min=2, help="jobs per throughput run"),
        overhead_jobs: int = typer.Option(8, min=1, help="jobs for the per-job overhead"),
        upload_mb: int = typer.Option(64, min=1, help="size of the upload test file, MiB"),
    ) -> None:
        """Per-job overhead, jobs per minute with 1 and 2 workers, and upload MB/s vs local disk."""
        from services.service_bench import run_service_bench

        figures = run_service_bench(jobs=jobs, overhead_jobs=overhead_jobs, upload_mib=upload_mb,
                                    say=lambda text: typer.echo(text, err=True))
        json_out.parent.mkdir(parents=True, exist_ok=True)
        json_out.write_text(json.dumps(figures, indent=2) + "\n")
        typer.echo(json.dumps(figures, indent=2))
