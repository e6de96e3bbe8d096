"""The terminal tables of ``tgvo status --batch`` and ``tgvo list``, built from the API's own schemas."""

from __future__ import annotations

from datetime import datetime, timezone

from api_schemas.batches import Batch, BatchJobRow, BatchList, BatchSummary
from api_schemas.jobs import ErrorInfo, JobParams
from services.cli.tables import format_batch, format_batches


def test_rows_align_absent_numbers_show_a_dash_and_failures_are_explained():
    rows = [BatchJobRow(job_id="a" * 32, input="drive-01.mcap", status="succeeded", frames=1200, path_length_m=812.46,
                        t_err_pct=1.234, r_err_deg_per_100m=0.5, ate_rmse_m=3.25, processing_s=61.0),
            BatchJobRow(job_id="b" * 32, input="short.zip", status="failed",
                        error=ErrorInfo(code="too_few_frames", message="the input has 1 stereo pair, 2 are needed"))]
    batch = Batch(id="c" * 32, tenant="t", created_at=datetime(2026, 12, 24, tzinfo=timezone.utc),
                  params=JobParams(), job_ids=[r.job_id for r in rows],
                  counts={"queued": 0, "running": 0, "succeeded": 1, "failed": 1, "cancelled": 0}, finished=True,
                  jobs=rows)
    lines = format_batch(batch.model_dump(mode="json")).splitlines()
    assert lines[0] == f"batch {'c' * 32}: 2 jobs (1 succeeded, 1 failed)"
    header, done, failed = lines[1:4]
    assert done.split() == ["a" * 32, "drive-01.mcap", "succeeded", "1200", "812.5", "1.23", "0.50", "3.250", "61.0"]
    assert failed.split() == ["b" * 32, "short.zip", "failed"] + ["-"] * 6
    assert header.index("status") == done.index("succeeded") == failed.index("failed")  # columns line up
    assert header.index("t_err %") == done.index("1.23")
    assert lines[4:] == ["failures:", f"  {'b' * 32}: the input has 1 stereo pair, 2 are needed (too_few_frames)"]


def test_a_batch_listing_page_says_where_the_next_page_starts():
    counts = {"queued": 1, "running": 1, "succeeded": 0, "failed": 0, "cancelled": 0}
    page = BatchList(items=[BatchSummary(id="d" * 32, created_at=datetime(2026, 12, 24, 9, 30, tzinfo=timezone.utc),
                                         jobs=2, counts=counts, finished=False)], total=3, next_cursor="1")
    header, row, footer = format_batches(page.model_dump(mode="json")).splitlines()
    assert header.split()[:2] == ["batch", "created"]
    assert row.split() == ["d" * 32, "2026-12-24", "09:30:00", "2", "no", "1", "queued,", "1", "running"]
    assert footer == "1 of 3 batches; next page: --cursor 1"
    last = format_batches(BatchList(items=[], total=0).model_dump(mode="json")).splitlines()
    assert last[-1] == "0 of 0 batches"
