"""A batch as a plain-text table for the terminal (``tgvo status --batch``, ``tgvo submit --batch --wait``)."""

from __future__ import annotations

COLUMNS = (  # header, BatchJobRow field, format of a present value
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


def format_batch(batch: dict) -> str:
    """``batch`` as ``GET /v1/batches/{id}`` returns it: a counts line, then one row per job (``-`` where a
    number is absent: the job has not succeeded, or the input had no ground truth) and each failure's reason."""
    counts = ", ".join(f"{n} {status}" for status, n in batch["counts"].items() if n)
    cells = [[header for header, _, _ in COLUMNS]]
    failures = []
    for row in batch["jobs"]:
        cells.append(["-" if row.get(field) is None else fmt.format(row[field]) for _, field, fmt in COLUMNS])
        if row.get("error"):
            failures.append(f"  {row['job_id']}: {row['error']['message']} ({row['error']['code']})")
    widths = [max(len(line[i]) for line in cells) for i in range(len(COLUMNS))]
    lines = [f"batch {batch['id']}: {len(batch['jobs'])} jobs ({counts})"]
    lines += ["  ".join(cell.ljust(width) for cell, width in zip(line, widths)).rstrip() for line in cells]
    return "\n".join(lines + (["failures:"] + failures if failures else []))
