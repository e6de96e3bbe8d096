"""The service's answers as plain-text tables for the terminal: a batch's jobs (``tgvo status --batch``,
``tgvo submit --batch --wait``) and listings of jobs and batches (``tgvo list``)."""

from __future__ import annotations

from collections.abc import Sequence

BATCH_COLUMNS = (  # header, BatchJobRow field, format of a present value
    ("job", "job_id", "{}"),
    ("input", "input", "{}"),
    ("status", "status", "{}"),
    ("frames", "frames", "{:d}"),
    ("path m", "path_length_m", "{:.1f}"),
    ("t_err %", "t_err_pct", "{:.2f}"),
    ("r_err °/100m", "r_err_deg_per_100m", "{:.2f}"),
    ("ATE m", "ate_rmse_m", "{:.3f}"),
    ("s", "processing_s", "{:.1f}"),
)


def aligned(rows: Sequence[Sequence[str]]) -> list[str]:
    """Left-aligned columns two spaces apart; the first row is the header."""
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    return ["  ".join(cell.ljust(width) for cell, width in zip(row, widths)).rstrip() for row in rows]


def counts_text(counts: dict[str, int]) -> str:
    """``{"queued": 0, "succeeded": 2, "failed": 1}`` as ``2 succeeded, 1 failed`` (zeros left out)."""
    return ", ".join(f"{n} {status}" for status, n in counts.items() if n)


def format_batch(batch: dict) -> str:
    """``batch`` as ``GET /v1/batches/{id}`` returns it: a counts line, then one row per job (``-`` where a
    number is absent: the job has not succeeded, or the input had no ground truth) and each failure's reason."""
    rows = [[header for header, _, _ in BATCH_COLUMNS]]
    failures = []
    for job in batch["jobs"]:
        rows.append(["-" if job.get(field) is None else fmt.format(job[field]) for _, field, fmt in BATCH_COLUMNS])
        if job.get("error"):
            failures.append(f"  {job['job_id']}: {job['error']['message']} ({job['error']['code']})")
    lines = [f"batch {batch['id']}: {len(batch['jobs'])} jobs ({counts_text(batch['counts'])})", *aligned(rows)]
    return "\n".join(lines + (["failures:", *failures] if failures else []))


def format_jobs(listing: dict) -> str:
    """A page of ``GET /v1/jobs``: one row per job (id, created, status, stage and progress, input, batch)."""
    rows = [["job", "created (UTC)", "status", "progress", "input", "batch"]]
    for job in listing["items"]:
        progress = job.get("progress") or {}
        done, total = progress.get("done"), progress.get("total")
        step = f"{progress.get('stage') or '-'} {done}/{total}" if total else (progress.get("stage") or "-")
        rows.append([job["id"], _utc_seconds(job["created_at"]), job["status"], step,
                     job["input"]["name"], job.get("batch_id") or "-"])
    return "\n".join([*aligned(rows), _page_line(listing, "jobs")])


def format_batches(listing: dict) -> str:
    """A page of ``GET /v1/batches``: one row per batch (id, created, jobs, counts per status)."""
    rows = [["batch", "created (UTC)", "jobs", "finished", "counts"]]
    for batch in listing["items"]:
        rows.append([batch["id"], _utc_seconds(batch["created_at"]), str(batch["jobs"]),
                     "yes" if batch["finished"] else "no", counts_text(batch["counts"])])
    return "\n".join([*aligned(rows), _page_line(listing, "batches")])


def _utc_seconds(timestamp: str) -> str:
    """An ISO-8601 UTC time from the API (``2026-12-24T09:30:00.123+00:00``) as ``2026-12-24 09:30:00``."""
    return timestamp[:19].replace("T", " ")


def _page_line(listing: dict, what: str) -> str:
    shown, total = len(listing["items"]), listing["total"]
    more = f"; next page: --cursor {listing['next_cursor']}" if listing.get("next_cursor") else ""
    return f"{shown} of {total} {what}{more}"
