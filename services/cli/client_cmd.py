"""The client commands: ``tgvo submit``, ``status``, ``list``, ``fetch``, ``cancel`` and ``delete`` (each but
``list`` with ``--batch`` for batches).

They talk HTTP to ``--url`` (default ``$TGVO_URL`` or http://127.0.0.1:8000) with ``--token`` (default
``$TGVO_TOKEN``). Exit codes: 0 done, 1 the job failed or was cancelled, 2 the request was refused (bad input,
auth), 3 the service could not be reached.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import typer

URL_HELP = "API base URL (default $TGVO_URL or http://127.0.0.1:8000)"
TOKEN_HELP = "bearer token (default $TGVO_TOKEN)"


def fail(message: str, code: int) -> None:
    """Print ``message`` on stderr and exit with ``code``."""
    typer.echo(message, err=True)
    raise typer.Exit(code)


def open_client(url: str | None, token: str | None) -> Any:
    """A :class:`services.client.ServiceClient` (imported here: ``tgvo --help`` stays fast)."""
    from services.client import ServiceClient

    return ServiceClient(url, token)


def call(fn: Any, *args: Any, **kwargs: Any) -> Any:
    """Run a client call, turning its errors into exit codes."""
    import httpx

    from services.client import ServiceError

    try:
        return fn(*args, **kwargs)
    except ServiceError as exc:
        fail(f"error: {exc.message} ({exc.code}, HTTP {exc.status})", 2)
    except httpx.HTTPError as exc:
        fail(f"error: cannot reach the service: {exc}", 3)


class JobBars:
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


def print_outcome(job: dict) -> None:
    """Print a finished job's summary and artifact names, its error on stderr, or its status."""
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


def upload_bar(sources: list[Path]) -> Any:
    """A byte bar for uploading ``sources`` (off when a folder is among them: its zip size is not known yet)."""
    from tqdm import tqdm

    sizes = [source.stat().st_size if source.is_file() else None for source in sources]
    known = None not in sizes
    return tqdm(total=sum(sizes) if known else None, unit="B", unit_scale=True, desc="     upload",
                dynamic_ncols=True, disable=not known)


def submit_batch(client: Any, paths: list[str], body: dict, *, uri: bool, wait: bool,
                  idempotency_key: str | None) -> None:
    """Submit ``paths`` as one batch; with ``wait``, follow it to the end, print its table and exit 1 unless
    every job succeeded."""
    from tqdm import tqdm

    from api_schemas.jobs import TERMINAL_STATUSES
    from services.cli.tables import counts_text, format_batch

    if uri:
        view = call(client.submit_batch_uris, paths, body, idempotency_key=idempotency_key)
    else:
        sources = [Path(path) for path in paths]
        with upload_bar(sources) as bar:
            view = call(client.submit_batch_files, sources, body, idempotency_key=idempotency_key,
                         on_bytes=bar.update)
    typer.echo(f"batch {view['id']}: {len(view['job_ids'])} jobs submitted")
    if not wait:
        return
    with tqdm(total=len(view["job_ids"]), desc="       jobs", unit="job", dynamic_ncols=True) as bar:

        def follow(batch: dict) -> None:
            bar.update(sum(batch["counts"][status] for status in TERMINAL_STATUSES) - bar.n)
            bar.set_postfix_str(counts_text(batch["counts"]))

        view = call(client.wait_batch, view["id"], on_update=follow)
    typer.echo(format_batch(view))
    if view["counts"]["succeeded"] != len(view["job_ids"]):
        raise typer.Exit(1)


def register(app: typer.Typer, bench: typer.Typer) -> None:
    """Add the client commands."""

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
        from model.errors import InputError
        from services.cli.run_cmd import load_params

        if len(paths) > 1 and not batch:
            fail(f"error: {len(paths)} inputs given: add --batch to submit them as one batch", 2)
        try:
            job_params = load_params(params, {"estimator": estimator})
        except InputError as exc:
            fail(f"error: {exc}", 2)
        body = job_params.model_dump(mode="json", exclude_defaults=True)
        sources = [Path(path) for path in paths]
        missing = [str(source) for source in sources if not uri and not source.exists()]
        if missing:
            fail(f"error: {', '.join(missing)} {'does' if len(missing) == 1 else 'do'} not exist", 2)
        with open_client(url, token) as client:
            if batch:
                submit_batch(client, paths, body, uri=uri, wait=wait, idempotency_key=idempotency_key)
                return
            if uri:
                job = call(client.submit_uri, paths[0], body, idempotency_key=idempotency_key)
            else:
                with upload_bar(sources) as bar:
                    job = call(client.submit_file, sources[0], body, idempotency_key=idempotency_key,
                                on_bytes=bar.update)
            typer.echo(f"job {job['id']} {job['status']}")
            if not wait:
                return
            bars = JobBars()
            try:
                job = call(client.wait, job["id"], on_update=bars, poll_s=0.5)
            finally:
                bars.close()
            print_outcome(job)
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
        from services.cli.tables import format_batch

        with open_client(url, token) as client:
            job = call(client.batch if batch else client.job, job_id)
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
            print_outcome(job)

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
        with open_client(url, token) as client:
            if batch:
                view = call(client.batch, job_id)
                done = [row["job_id"] for row in view["jobs"] if row["status"] == "succeeded"]
                if not done:
                    fail(f"batch {job_id} has no succeeded job: no artifacts to fetch ({view['counts']})", 1)
                jobs = [call(client.job, done_id) for done_id in done]
            else:
                jobs = [call(client.job, job_id)]
                if jobs[0]["status"] != "succeeded":
                    fail(f"job {job_id} is {jobs[0]['status']}: no artifacts to fetch", 1)
            files = [(job["id"], artifact["name"]) for job in jobs for artifact in job["artifacts"]]
            for owner, name in tqdm(files, desc="   download", unit="file", dynamic_ncols=True):
                call(client.download, owner, name, (out_dir / owner if batch else out_dir) / name)
        skipped = len(view["jobs"]) - len(jobs) if batch else 0
        typer.echo(f"{len(files)} artifacts of {len(jobs)} job(s) in {out_dir}"
                   + (f"; {skipped} job(s) of the batch did not succeed and were skipped" if skipped else ""))

    @app.command("list")
    def list_(
        batches: bool = typer.Option(False, "--batches", help="list batches instead of jobs"),
        status: str = typer.Option(None, "--status", help="only jobs with this status: queued, running, "
                                                          "succeeded, failed or cancelled"),
        batch_id: str = typer.Option(None, "--batch-id", help="only the jobs of this batch"),
        limit: int = typer.Option(20, min=1, max=200, help="rows per page"),
        cursor: str = typer.Option(None, "--cursor", help="the page after the one that printed this cursor"),
        as_json: bool = typer.Option(False, "--json", help="print the page as JSON"),
        url: str = typer.Option(None, "--url", help=URL_HELP),
        token: str = typer.Option(None, "--token", help=TOKEN_HELP),
    ) -> None:
        """List this tenant's jobs (or batches), newest first."""
        from services.cli.tables import format_batches, format_jobs

        if batches and (status is not None or batch_id is not None):
            fail("error: --status and --batch-id filter jobs, not --batches", 2)
        with open_client(url, token) as client:
            if batches:
                page = call(client.batches, limit=limit, cursor=cursor)
            else:
                page = call(client.jobs, status=status, batch_id=batch_id, limit=limit, cursor=cursor)
        typer.echo(json.dumps(page, indent=2) if as_json else (format_batches if batches else format_jobs)(page))

    @app.command("cancel")
    def cancel(
        ids: list[str] = typer.Argument(..., help="ids of queued or running jobs (of batches with --batch)"),
        batch: bool = typer.Option(False, "--batch", help="the ids are batches: cancel each one's unfinished jobs"),
        url: str = typer.Option(None, "--url", help=URL_HELP),
        token: str = typer.Option(None, "--token", help=TOKEN_HELP),
    ) -> None:
        """Cancel queued or running jobs (a running job stops within a few frames)."""
        from services.cli.tables import counts_text

        with open_client(url, token) as client:
            for object_id in ids:
                if batch:
                    view = call(client.cancel_batch, object_id)
                    typer.echo(f"batch {view['id']}: {counts_text(view['counts'])}")
                else:
                    job = call(client.cancel, object_id)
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
        with open_client(url, token) as client:
            for object_id in ids:
                call(client.delete_batch if batch else client.delete, object_id)
                typer.echo(f"{kind} {object_id} deleted")
