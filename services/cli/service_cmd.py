"""The service from the command line: ``tgvo serve``, the client (``submit``, ``status``, ``fetch``,
``cancel``, ``delete``; each with ``--batch`` for batches), ``tgvo token create``, ``tgvo demo`` and
``tgvo bench service``.

Client commands talk HTTP to ``--url`` (default ``$TGVO_URL`` or http://127.0.0.1:8000) with ``--token``
(default ``$TGVO_TOKEN``). Exit codes: 0 done, 1 the job failed or was cancelled, 2 the request was refused
(bad input, auth), 3 the service could not be reached.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import typer

URL_HELP = "API base URL (default $TGVO_URL or http://127.0.0.1:8000)"
TOKEN_HELP = "bearer token (default $TGVO_TOKEN)"


def _fail(message: str, code: int) -> None:
    typer.echo(message, err=True)
    raise typer.Exit(code)


def _client(url: str | None, token: str | None) -> Any:
    from services.client import ServiceClient

    return ServiceClient(url, token)


def _call(fn: Any, *args: Any, **kwargs: Any) -> Any:
    """Run a client call, turning its errors into exit codes."""
    import httpx

    from services.client import ServiceError

    try:
        return fn(*args, **kwargs)
    except ServiceError as exc:
        _fail(f"error: {exc.message} ({exc.code}, HTTP {exc.status})", 2)
    except httpx.HTTPError as exc:
        _fail(f"error: cannot reach the service: {exc}", 3)


def _parse_size(text: str) -> tuple[int, int]:
    from model.camera import parse_image_size
    from model.errors import InputError

    try:
        return parse_image_size(text)
    except InputError as exc:
        raise typer.BadParameter(str(exc)) from None


class _JobBars:
    """Feeds the job's progress records to per-stage tqdm bars (a stage's bar is completed when it ends)."""

    def __init__(self) -> None:
        from services.cli.run_cmd import StageBars

        self.bars = StageBars()
        self._last: tuple[str, int | None] | None = None

    def _complete_last(self) -> None:
        if self._last is not None and self._last[1] is not None:
            self.bars(self._last[0], self._last[1], self._last[1])

    def __call__(self, job: dict) -> None:
        progress = job.get("progress") or {}
        stage = progress.get("stage") or job["status"]
        if job["status"] == "running" and stage not in ("starting", "queued"):
            if self._last is not None and self._last[0] != stage:
                self._complete_last()
            self.bars(stage, int(progress.get("done") or 0), progress.get("total"))
            self._last = (stage, progress.get("total"))
        elif job["status"] == "succeeded":
            self._complete_last()
            self._last = None

    def close(self) -> None:
        self.bars.close()


def _print_outcome(job: dict) -> None:
    from api_schemas.jobs import JobSummary
    from services.cli.run_cmd import format_summary

    if job["status"] == "succeeded" and job.get("summary"):
        text = format_summary(JobSummary.model_validate(job["summary"]), Path("."))
        lines = [line for line in text.splitlines() if not line.startswith("report:")]
        typer.echo("\n".join(lines))
        typer.echo(f"artifacts: {', '.join(a['name'] for a in job.get('artifacts', []))}")
    elif job["status"] == "failed":
        error = job.get("error") or {}
        typer.echo(f"job {job['id']} failed: {error.get('message')} ({error.get('code')})", err=True)
    else:
        typer.echo(f"job {job['id']} {job['status']}")


def _upload_bar(sources: list[Path]) -> Any:
    """A byte bar for uploading ``sources`` (off when a folder is among them: its zip size is not known yet)."""
    from tqdm import tqdm

    sizes = [source.stat().st_size if source.is_file() else None for source in sources]
    known = None not in sizes
    return tqdm(total=sum(sizes) if known else None, unit="B", unit_scale=True, desc="     upload",
                dynamic_ncols=True, disable=not known)


def _submit_batch(client: Any, paths: list[str], body: dict, *, uri: bool, wait: bool,
                  idempotency_key: str | None) -> None:
    """Submit ``paths`` as one batch; with ``wait``, follow it to the end, print its table and exit 1 unless
    every job succeeded."""
    from tqdm import tqdm

    from api_schemas.jobs import TERMINAL_STATUSES
    from services.cli.batch_table import format_batch

    if uri:
        view = _call(client.submit_batch_uris, paths, body, idempotency_key=idempotency_key)
    else:
        sources = [Path(path) for path in paths]
        with _upload_bar(sources) as bar:
            view = _call(client.submit_batch_files, sources, body, idempotency_key=idempotency_key,
                         on_bytes=bar.update)
    typer.echo(f"batch {view['id']}: {len(view['job_ids'])} jobs submitted")
    if not wait:
        return
    with tqdm(total=len(view["job_ids"]), desc="       jobs", unit="job", dynamic_ncols=True) as bar:

        def follow(batch: dict) -> None:
            bar.update(sum(batch["counts"][status] for status in TERMINAL_STATUSES) - bar.n)
            bar.set_postfix_str(", ".join(f"{n} {status}" for status, n in batch["counts"].items() if n))

        view = _call(client.wait_batch, view["id"], on_update=follow)
    typer.echo(format_batch(view))
    if view["counts"]["succeeded"] != len(view["job_ids"]):
        raise typer.Exit(1)


def register(app: typer.Typer, bench: typer.Typer) -> None:
    """Add the service commands and ``tgvo bench service``."""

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

    @app.command("submit")
    def submit(
        paths: list[str] = typer.Argument(..., help="an .mcap log, an archive (.zip/.tar/.tar.gz) or a sequence "
                                                    "folder (zipped for upload); with --uri, a path on the service's "
                                                    "storage; several with --batch"),
        params: str = typer.Option(None, "--params", help="job parameters: a JSON file or a JSON string"),
        estimator: str = typer.Option(None, "--estimator", help="classical, learned or both (overrides --params)"),
        uri: bool = typer.Option(False, "--uri", help="do not upload: PATH is on the service's shared storage"),
        batch: bool = typer.Option(False, "--batch", help="submit the PATHs as one batch: one job each, the same "
                                                          "params"),
        wait: bool = typer.Option(False, "--wait", help="follow the job (the batch) with progress bars until it ends"),
        idempotency_key: str = typer.Option(None, "--idempotency-key", help="makes a retried submit safe"),
        url: str = typer.Option(None, "--url", help=URL_HELP),
        token: str = typer.Option(None, "--token", help=TOKEN_HELP),
    ) -> None:
        """Submit a job (a batch with --batch); prints its id (and, with --wait, the result)."""
        from tqdm import tqdm

        from model.errors import InputError
        from services.cli.run_cmd import load_params

        if len(paths) > 1 and not batch:
            _fail(f"error: {len(paths)} inputs given: add --batch to submit them as one batch", 2)
        try:
            job_params = load_params(params, {"estimator": estimator})
        except InputError as exc:
            _fail(f"error: {exc}", 2)
        body = job_params.model_dump(mode="json", exclude_defaults=True)
        sources = [Path(path) for path in paths]
        missing = [str(source) for source in sources if not uri and not source.exists()]
        if missing:
            _fail(f"error: {', '.join(missing)} {'does' if len(missing) == 1 else 'do'} not exist", 2)
        with _client(url, token) as client:
            if batch:
                _submit_batch(client, paths, body, uri=uri, wait=wait, idempotency_key=idempotency_key)
                return
            if uri:
                job = _call(client.submit_uri, paths[0], body, idempotency_key=idempotency_key)
            else:
                with _upload_bar(sources) as bar:
                    job = _call(client.submit_file, sources[0], body, idempotency_key=idempotency_key,
                                on_bytes=bar.update)
            typer.echo(f"job {job['id']} {job['status']}")
            if not wait:
                return
            bars = _JobBars()
            try:
                job = _call(client.wait, job["id"], on_update=bars, poll_s=0.5)
            finally:
                bars.close()
            _print_outcome(job)
            if job["status"] != "succeeded":
                raise typer.Exit(1)

    @app.command("status")
    def status(
        job_id: str = typer.Argument(..., help="job id (batch id with --batch)"),
        batch: bool = typer.Option(False, "--batch", help="the id is a batch: show its jobs as a table"),
        as_json: bool = typer.Option(False, "--json", help="print the whole job (batch) record as JSON"),
        url: str = typer.Option(None, "--url", help=URL_HELP),
        token: str = typer.Option(None, "--token", help=TOKEN_HELP),
    ) -> None:
        """Show a job's status and progress (and its result once finished), or a batch's table."""
        from services.cli.batch_table import format_batch

        with _client(url, token) as client:
            job = _call(client.batch if batch else client.job, job_id)
        if batch:
            typer.echo(json.dumps(job, indent=2) if as_json else format_batch(job))
            return
        if as_json:
            typer.echo(json.dumps(job, indent=2))
            return
        progress = job.get("progress") or {}
        total = progress.get("total")
        typer.echo(f"job {job['id']}: {job['status']} (stage {progress.get('stage')}, "
                   f"{progress.get('done')}{'/' + str(total) if total is not None else ''}; "
                   f"attempts {job.get('attempts')})")
        if job["status"] in ("succeeded", "failed", "cancelled"):
            _print_outcome(job)

    @app.command("fetch")
    def fetch(
        job_id: str = typer.Argument(..., help="job id (batch id with --batch)"),
        batch: bool = typer.Option(False, "--batch", help="the id is a batch: fetch each succeeded job's "
                                                          "artifacts into OUT/<job id>/"),
        out: Path = typer.Option(None, "--out", help="folder for the artifacts (default ./tgvo-<id>)"),
        url: str = typer.Option(None, "--url", help=URL_HELP),
        token: str = typer.Option(None, "--token", help=TOKEN_HELP),
    ) -> None:
        """Download every artifact of a finished job (of a batch's succeeded jobs)."""
        from tqdm import tqdm

        out_dir = out or Path(f"tgvo-{job_id[:12]}")
        with _client(url, token) as client:
            if batch:
                view = _call(client.batch, job_id)
                done = [row["job_id"] for row in view["jobs"] if row["status"] == "succeeded"]
                if not done:
                    _fail(f"batch {job_id} has no succeeded job: no artifacts to fetch ({view['counts']})", 1)
                jobs = [_call(client.job, done_id) for done_id in done]
            else:
                jobs = [_call(client.job, job_id)]
                if jobs[0]["status"] != "succeeded":
                    _fail(f"job {job_id} is {jobs[0]['status']}: no artifacts to fetch", 1)
            files = [(job["id"], artifact["name"]) for job in jobs for artifact in job["artifacts"]]
            for owner, name in tqdm(files, desc="   download", unit="file", dynamic_ncols=True):
                _call(client.download, owner, name, (out_dir / owner if batch else out_dir) / name)
        skipped = len(view["jobs"]) - len(jobs) if batch else 0
        typer.echo(f"{len(files)} artifacts of {len(jobs)} job(s) in {out_dir}"
                   + (f"; {skipped} job(s) of the batch did not succeed and were skipped" if skipped else ""))

    @app.command("cancel")
    def cancel(
        ids: list[str] = typer.Argument(..., help="ids of queued or running jobs (of batches with --batch)"),
        batch: bool = typer.Option(False, "--batch", help="the ids are batches: cancel each one's unfinished jobs"),
        url: str = typer.Option(None, "--url", help=URL_HELP),
        token: str = typer.Option(None, "--token", help=TOKEN_HELP),
    ) -> None:
        """Cancel queued or running jobs (a running job stops within a few frames)."""
        with _client(url, token) as client:
            for object_id in ids:
                if batch:
                    view = _call(client.cancel_batch, object_id)
                    counts = ", ".join(f"{n} {status}" for status, n in view["counts"].items() if n)
                    typer.echo(f"batch {view['id']}: {counts}")
                else:
                    job = _call(client.cancel, object_id)
                    typer.echo(f"job {job['id']} {job['status']}{' (stopping)' if job['status'] == 'running' else ''}")

    @app.command("delete")
    def delete(
        ids: list[str] = typer.Argument(..., help="ids of finished jobs (of batches with --batch)"),
        batch: bool = typer.Option(False, "--batch", help="the ids are batches: delete each with all its jobs"),
        url: str = typer.Option(None, "--url", help=URL_HELP),
        token: str = typer.Option(None, "--token", help=TOKEN_HELP),
    ) -> None:
        """Delete finished jobs: record, uploaded input and artifacts (an input_uri's file stays)."""
        kind = "batch" if batch else "job"
        with _client(url, token) as client:
            for object_id in ids:
                _call(client.delete_batch if batch else client.delete, object_id)
                typer.echo(f"{kind} {object_id} deleted")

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
            _fail(f"error: {exc}", 2)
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
        bars = _JobBars()

        def on_frame(done: int, total: int | None) -> None:
            render_bar.update(done - render_bar.n)
            if done >= frames:
                render_bar.close()

        try:
            result = _call(run_demo, out, frames=frames, size=_parse_size(size), seed=seed, url=url, token=token,
                           estimator=estimator, on_stage=lambda text: tqdm.write(text), on_frame=on_frame,
                           on_job=bars)
        finally:
            render_bar.close()
            bars.close()
        _print_outcome(result.job)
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
