"""``tgvo inspect`` and ``tgvo bench ingest`` through the real typer app."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from model.data.mcap_writer import write_stereo_mcap
from services.cli import build_app
from tests.mcap_samples import STAMP0_NS, random_sequence


@pytest.fixture(scope="module")
def app():
    return build_app()


def test_inspect_reports_what_a_job_would_use(tmp_path, app):
    sequence, _ = random_sequence(frames=10)
    log = tmp_path / "drive.mcap"
    write_stereo_mcap(log, sequence, drop_right=[4], ground_truth_as="odometry", stamp_origin_ns=STAMP0_NS,
                      left_tx_px=-30.0)
    out = tmp_path / "report.json"
    result = CliRunner().invoke(app, ["inspect", str(log), "--json", str(out)])
    assert result.exit_code == 0, result.output
    report = json.loads(out.read_text())
    assert report["left_topic"] == "/stereo/left/image_raw" and report["right_topic"] == "/stereo/right/image_raw"
    assert report["pairs"] == 9 and report["unmatched"] == 1 and report["unmatched_by_side"] == {"left": 1, "right": 0}
    assert report["baseline_m"] == pytest.approx(0.25) and report["image_size"] == [64, 48]
    assert report["ground_truth_topic"] == "/ground_truth/odom" and report["error"] is None
    counts = {t["topic"]: t["count"] for t in report["topics"]}
    assert counts["/stereo/left/image_raw"] == 10 and counts["/stereo/right/image_raw"] == 9
    assert report["stereo_rate_hz"] == pytest.approx(10.0)
    assert report["calibration"]["fx"] == pytest.approx(60.0)
    assert "/stereo/left/image_raw" in result.output and "pairs 9" in result.output
    assert "baseline 0.2500 m" in result.output


def test_inspect_explains_an_unusable_log(tmp_path, app):
    sequence, _ = random_sequence(frames=3)
    log = tmp_path / "mono.mcap"
    write_stereo_mcap(log, sequence, write_right=False, ground_truth_as=None)
    out = tmp_path / "mono.json"
    result = CliRunner().invoke(app, ["inspect", str(log), "--json", str(out)])
    assert result.exit_code == 2
    report = json.loads(out.read_text())
    assert report["error_code"] == "single_camera" and report["left_topic"] is None and report["pairs"] == 0
    assert report["ground_truth_topic"] is None
    assert [t["topic"] for t in report["topics"]] == ["/stereo/left/camera_info", "/stereo/left/image_raw"]
    assert "single camera" in result.output


def test_inspect_refuses_a_file_that_is_not_mcap(tmp_path, app):
    bogus = tmp_path / "x.mcap"
    bogus.write_bytes(b"PK\x03\x04 not a log")
    result = CliRunner().invoke(app, ["inspect", str(bogus)])
    assert result.exit_code == 2 and "not an MCAP" in result.output


def test_inspect_with_explicit_topics(tmp_path, app):
    sequence, _ = random_sequence(frames=4)
    log = tmp_path / "t.mcap"
    write_stereo_mcap(log, sequence, topic_prefix="/rig", ground_truth_as=None)
    result = CliRunner().invoke(app, ["inspect", str(log), "--left-topic", "/rig/left/image_raw",
                                      "--right-topic", "/nope"])
    assert result.exit_code == 2 and "/nope" in result.output


def test_bench_ingest_writes_the_figures(tmp_path, app):
    out = tmp_path / "ingest.json"
    result = CliRunner().invoke(app, ["bench", "ingest", "--json", str(out), "--frames", "4", "--width", "64",
                                      "--height", "48", "--rss-frames", "2", "--repeats", "1",
                                      "--work-dir", str(tmp_path)])
    assert result.exit_code == 0, result.output
    figures = json.loads(out.read_text())
    for encoding in ("raw", "jpeg", "raw_uncompressed"):
        assert figures[encoding]["pairs"] == 4
        for key in ("pairs_per_s", "mb_per_s", "bare_pairs_per_s", "ratio_vs_bare_reader"):
            assert figures[encoding][key] > 0, (encoding, key)
    assert figures["jpeg"]["ratio_vs_bare_reader_and_imdecode"] > 0
    assert figures["rss"]["short"]["frames"] == 2 and figures["rss"]["long"]["frames"] == 20
    assert 0.5 < figures["rss_ratio_10x"] < 3.0
    assert [p.name for p in tmp_path.iterdir()] == ["ingest.json"]  # the logs are cleaned up
