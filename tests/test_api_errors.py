"""Bad requests and bad data: every one is a clear 4xx or a failed job with a reason, never a 5xx."""

from __future__ import annotations

import json
import os
import uuid

import pytest

from tests.service_helpers import wait_job
from tests.service_inputs import folder_sequence, sequence_mcap, truncated_copy, zip_slip_archive


def _upload(client, name, content: bytes, params=None, **kwargs):
    data = {} if params is None else {"params": params if isinstance(params, str) else json.dumps(params)}
    return client.post("/v1/jobs", files={"file": (name, content, "application/octet-stream")}, data=data, **kwargs)


def _assert_error(response, status: int, code: str | None = None) -> str:
    assert response.status_code == status, (response.status_code, response.text)
    body = response.json()
    assert set(body) == {"error"} and set(body["error"]) == {"code", "message"}
    if code is not None:
        assert body["error"]["code"] == code, body
    return body["error"]["message"]


@pytest.fixture
def client(api):
    return api.client(tenant=f"errors-{uuid.uuid4().hex[:10]}")


def test_a_file_named_mcap_that_is_not_an_mcap_is_422(client):
    message = _assert_error(_upload(client, "drive.mcap", b"PK\x03\x04 this is a zip, not a log" * 20), 422, "not_mcap")
    assert "drive.mcap" in message and "MCAP" in message
    _assert_error(_upload(client, "seq.zip", b"\x89MCAP0\r\n" + b"\0" * 100), 422, "not_an_archive")
    _assert_error(_upload(client, "seq.tar.gz", b"plain text"), 422, "not_an_archive")
    _assert_error(_upload(client, "empty.mcap", b""), 422, "empty_input")


def test_unsupported_file_types_and_bodies(client):
    _assert_error(_upload(client, "notes.txt", b"hello"), 415, "unsupported_input")
    _assert_error(client.post("/v1/jobs", content=b"raw bytes", headers={"content-type": "application/octet-stream"}), 415)
    _assert_error(client.post("/v1/jobs", data={"params": "{}"}, files={"other": ("x.mcap", b"x", "a/b")}), 422)
    _assert_error(client.post("/v1/jobs", files={"params": (None, "{}")}), 422, "missing_file")
    boundary = "XyZ"
    broken = f"--{boundary}\r\nContent-Disposition: form-data; name=\"file\"; filename=\"a.mcap\"\r\n\r\n\x89MCAP0"
    _assert_error(client.post("/v1/jobs", content=broken.encode(),
                       headers={"content-type": f"multipart/form-data; boundary={boundary}"}), 400, "bad_request")
    _assert_error(client.post("/v1/jobs", content=b"{not json", headers={"content-type": "application/json"}), 422)


def test_malformed_params_are_422_naming_the_field(client, tmp_path):
    log = sequence_mcap(tmp_path / "ok.mcap", frames=4).read_bytes()
    assert "JSON" in _assert_error(_upload(client, "ok.mcap", log, "{estimator: classical"), 422, "invalid_params")
    assert "bogus" in _assert_error(_upload(client, "ok.mcap", log, {"bogus": 1}), 422, "invalid_params")
    assert "params.stride" in _assert_error(_upload(client, "ok.mcap", log, {"stride": 0}), 422, "invalid_params")
    assert "end_s" in _assert_error(_upload(client, "ok.mcap", log, {"start_s": 5, "end_s": 2}), 422, "invalid_params")
    _assert_error(_upload(client, "ok.mcap", log, "[1, 2]"), 422, "invalid_params")
    _assert_error(client.post("/v1/jobs", json={"input_uri": "/x", "params": {"estimator": "magic"}}), 422)
    _assert_error(client.post("/v1/jobs", json={"input_uri": "/x", "surprise": True}), 422)
    # nothing of the refused uploads was kept
    assert client.get("/v1/jobs").json()["total"] == 0


def test_oversize_uploads_are_413_by_header_and_while_streaming(api):
    client = api.client(tenant="big-sender", max_upload_bytes=4096)
    payload = b"\x89MCAP0\r\n" + os.urandom(100_000)
    _assert_error(_upload(client, "big.mcap", payload), 413, "payload_too_large")

    boundary = "bOuNdArY"

    def chunked_body():  # no Content-Length: the limit is enforced while streaming
        yield (f"--{boundary}\r\nContent-Disposition: form-data; name=\"file\"; filename=\"big.mcap\"\r\n"
               "Content-Type: application/octet-stream\r\n\r\n").encode()
        for start in range(0, len(payload), 8192):
            yield payload[start:start + 8192]
        yield f"\r\n--{boundary}--\r\n".encode()

    response = client.post("/v1/jobs", content=chunked_body(),
                           headers={"content-type": f"multipart/form-data; boundary={boundary}"})
    _assert_error(response, 413, "payload_too_large")
    uploads = api.settings.resolved_data_dir / "uploads"
    assert not uploads.exists() or not any(uploads.iterdir()), "partial uploads are deleted"
    small = client.post("/v1/jobs", files={"file": ("small.mcap", payload[:2000], "application/octet-stream")})
    assert small.status_code == 202


def test_input_uri_outside_the_roots_is_403(client, input_root, tmp_path):
    outside = folder_sequence(tmp_path / "outside", frames=2)
    _assert_error(client.post("/v1/jobs", json={"input_uri": str(outside)}), 403, "input_uri_forbidden")
    _assert_error(client.post("/v1/jobs", json={"input_uri": outside.as_uri()}), 403, "input_uri_forbidden")
    sneaky = f"{input_root}/../../{outside.relative_to(outside.anchor)}"
    _assert_error(client.post("/v1/jobs", json={"input_uri": sneaky}), 403, "input_uri_forbidden")
    link = input_root / "link-to-outside"
    if not link.exists():
        link.symlink_to(outside)
    _assert_error(client.post("/v1/jobs", json={"input_uri": str(link)}), 403, "input_uri_forbidden")
    _assert_error(client.post("/v1/jobs", json={"input_uri": "/etc/passwd"}), 403, "input_uri_forbidden")
    _assert_error(client.post("/v1/jobs", json={"input_uri": "s3://bucket/log.mcap"}), 422, "invalid_input_uri")
    _assert_error(client.post("/v1/jobs", json={"input_uri": "relative/path"}), 422, "invalid_input_uri")
    _assert_error(client.post("/v1/jobs", json={"input_uri": str(input_root / "missing.mcap")}), 422, "input_not_found")
    (input_root / "notes.txt").write_text("hi")
    _assert_error(client.post("/v1/jobs", json={"input_uri": str(input_root / "notes.txt")}), 415, "unsupported_input")


def test_unknown_jobs_and_batches_are_404(client):
    for path in ("/v1/jobs/0123456789abcdef0123456789abcdef", "/v1/jobs/not-an-id", "/v1/jobs/..%2f..%2fetc",
                 "/v1/jobs/0123456789abcdef0123456789abcdef/artifacts",
                 "/v1/jobs/0123456789abcdef0123456789abcdef/artifacts/report.json",
                 "/v1/batches/0123456789abcdef0123456789abcdef", "/v1/nothing-here"):
        _assert_error(client.get(path), 404)
    _assert_error(client.post("/v1/jobs/0123456789abcdef0123456789abcdef/cancel"), 404, "not_found")
    _assert_error(client.delete("/v1/jobs"), 405)


def test_hostile_or_broken_inputs_fail_the_job_with_a_reason(client, thread_worker, service_settings, tmp_path):
    slip = zip_slip_archive(tmp_path / "slip.zip")
    good = sequence_mcap(tmp_path / "good.mcap", frames=8)
    cut = truncated_copy(good, tmp_path / "cut.mcap", keep=0.5)
    jobs = {}
    for path in (slip, cut):
        response = _upload(client, path.name, path.read_bytes())
        assert response.status_code == 202, response.text
        jobs[path.name] = response.json()["id"]
    slipped = wait_job(client, jobs["slip.zip"])
    assert slipped["status"] == "failed"
    assert slipped["error"]["code"].startswith("archive_") and "../evil.txt" in slipped["error"]["message"]
    truncated = wait_job(client, jobs["cut.mcap"])
    # os.walk, not rglob: other tests' run folders may be removed by the worker while this walks them
    data_dir = service_settings.resolved_data_dir
    escaped = [folder for folder, _, files in os.walk(data_dir.parent) if "evil.txt" in files]
    assert not escaped, f"nothing was written outside the extraction folder: {escaped}"
    assert truncated["status"] in ("failed", "succeeded")
    if truncated["status"] == "failed":
        assert truncated["error"]["code"] != "internal_error" and "truncated" in truncated["error"]["message"]
    # the failed jobs left no staging folders behind
    for job_id in jobs.values():
        runs = data_dir / "jobs" / job_id / "runs"
        assert not runs.exists() or not any(runs.iterdir())
