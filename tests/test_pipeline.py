"""The job pipeline (services/worker/pipeline.py) end to end on small real inputs."""

from __future__ import annotations

import json
import re
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from api_schemas.jobs import JobParams, JobReport, JobSummary
from model.errors import CancelledError, InputError
from model.trajectory import read_kitti, read_tum
from services.worker.pipeline import ARTIFACT_NAMES, default_checkpoint_resolver, run_pipeline
from tests import job_inputs

NO_MCAP = {"outputs": {"mcap": False}}


@pytest.fixture(scope="module")
def folder_with_gt(tmp_path_factory) -> Path:
    return job_inputs.write_folder_input(tmp_path_factory.mktemp("input") / "wall", frames=12)


@pytest.fixture(scope="module")
def folder_without_gt(tmp_path_factory) -> Path:
    return job_inputs.write_folder_input(tmp_path_factory.mktemp("input") / "wall_nogt", frames=8,
                                         with_ground_truth=False)


@pytest.fixture(scope="module")
def classical_run(folder_with_gt, tmp_path_factory):
    """One classical job with ground truth and every optional output except MCAP; (out_dir, summary, stages)."""
    out = tmp_path_factory.mktemp("out")
    stages: list[tuple[str, int, int | None]] = []
    summary = run_pipeline(folder_with_gt, out, JobParams.model_validate(NO_MCAP),
                           progress=lambda stage, done, total: stages.append((stage, done, total)))
    return out, summary, stages


def _files(out: Path) -> set[str]:
    return {p.name for p in out.iterdir()}


def test_every_artifact_is_written_and_parses(classical_run):
    out, summary, _ = classical_run
    expected = {"params.json", "model_config.json", "trajectory.kitti.txt", "trajectory.tum", "top_view.png",
                "errors_vs_length.png", "errors_vs_speed.png", "report.html", "report.json"}
    assert _files(out) == expected
    assert set(summary.artifacts) == expected

    kitti = read_kitti(out / "trajectory.kitti.txt")
    tum = read_tum(out / "trajectory.tum")
    assert len(kitti) == len(tum) == summary.frames == 12
    assert summary.pairs == 11
    assert np.allclose(kitti.positions, tum.positions, atol=1e-6)
    assert np.allclose(tum.timestamps_s, np.arange(12) / 10.0)
    assert np.allclose(kitti.T_world_cam[0], np.eye(4))

    report = JobReport.model_validate_json((out / "report.json").read_text())
    assert JobSummary.model_validate(report.summary.model_dump()) == summary
    assert report.sequence.calibration["fx"] == job_inputs.FX
    assert len(report.estimators["classical"].frames) == 12
    assert JobParams.model_validate_json((out / "params.json").read_text()) == JobParams.model_validate(NO_MCAP)
    config = json.loads((out / "model_config.json").read_text())
    assert config["primary_estimator"] == "classical" and config["classical"]
    for name in ("top_view.png", "errors_vs_length.png", "errors_vs_speed.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_evaluation_is_present_with_ground_truth(classical_run):
    _, summary, _ = classical_run
    report = summary.evaluation["classical"]
    assert report.n_frames == 12
    assert report.ate_rmse_m < 0.1                   # 1.1 m slide past an exact wall
    assert summary.gt_path_length_m == pytest.approx(1.1)
    assert summary.path_length_m == pytest.approx(1.1, rel=0.1)
    assert summary.duration_s == pytest.approx(1.1)
    assert report.t_err_pct is None and report.reason    # far shorter than a KITTI segment


def test_html_report_is_self_contained(classical_run):
    out, _, _ = classical_run
    page = (out / "report.html").read_text()
    assert page.count('src="data:image/png;base64,') == 3
    assert not re.search(r"https?://", page)
    assert not re.search(r"""(src|href)=["'](?!data:)""", page)
    assert "<script" not in page and "<link" not in page
    assert "classical" in page and "Evaluation" in page


def test_stages_are_reported_in_order(classical_run):
    _, _, stages = classical_run
    order = [s for i, (s, _, _) in enumerate(stages) if i == 0 or stages[i - 1][0] != s]
    assert order == ["opening", "classical", "evaluating", "writing"]
    classical = [(d, t) for s, d, t in stages if s == "classical"]
    assert classical[-1] == (12, 12)
    writing = [(d, t) for s, d, t in stages if s == "writing"]
    assert writing[-1][0] == writing[-1][1] == 9


def test_no_ground_truth_means_no_evaluation(folder_without_gt, tmp_path):
    summary = run_pipeline(folder_without_gt, tmp_path, JobParams.model_validate(NO_MCAP))
    assert summary.evaluation is None and summary.gt_path_length_m is None
    assert "errors_vs_length.png" not in _files(tmp_path) and "top_view.png" in _files(tmp_path)
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["summary"]["evaluation"] is None
    assert report["sequence"]["has_ground_truth"] is False
    assert "no ground truth" in (tmp_path / "report.html").read_text()


def test_rerun_overwrites_cleanly(folder_with_gt, tmp_path):
    first = run_pipeline(folder_with_gt, tmp_path, JobParams.model_validate(NO_MCAP))
    trajectory = (tmp_path / "trajectory.kitti.txt").read_bytes()
    (tmp_path / ".report.json.abc.tmp").write_text("left by a killed attempt")
    second = run_pipeline(folder_with_gt, tmp_path, JobParams.model_validate(NO_MCAP))
    assert (tmp_path / "trajectory.kitti.txt").read_bytes() == trajectory
    assert _files(tmp_path) == set(first.artifacts) == set(second.artifacts)
    # A narrower rerun removes the artifacts it no longer produces.
    third = run_pipeline(folder_with_gt, tmp_path, JobParams.model_validate(
        {"outputs": {"mcap": False, "html": False, "plots": False}}))
    assert _files(tmp_path) == set(third.artifacts) == {
        "params.json", "model_config.json", "trajectory.kitti.txt", "trajectory.tum", "report.json"}
    assert set(third.artifacts) <= set(ARTIFACT_NAMES)


def test_stride_max_frames_and_time_window(folder_with_gt, tmp_path):
    strided = run_pipeline(folder_with_gt, tmp_path / "a", JobParams(stride=2, max_frames=4,
                                                                       outputs={"mcap": False, "html": False}))
    assert read_kitti(tmp_path / "a" / "trajectory.kitti.txt").frame_indices.tolist() == [0, 2, 4, 6]
    assert strided.frames == 4
    windowed = run_pipeline(folder_with_gt, tmp_path / "b", JobParams(start_s=0.25, end_s=0.75, stride=2,
                                                                        outputs={"mcap": False, "html": False}))
    # frames at 0.3, 0.4, ..., 0.7 s are inside; every second one of them is kept
    assert read_kitti(tmp_path / "b" / "trajectory.kitti.txt").frame_indices.tolist() == [3, 5, 7]
    assert windowed.evaluation["classical"].n_frames == 3


def test_calibration_override_changes_the_scale(folder_with_gt, tmp_path):
    c = job_inputs.calibration()
    params = JobParams.model_validate({"calibration": {"fx": c.fx, "fy": c.fy, "cx": c.cx, "cy": c.cy,
                                                       "baseline_m": 2 * c.baseline_m}, **NO_MCAP})
    summary = run_pipeline(folder_with_gt, tmp_path, params)
    assert summary.path_length_m == pytest.approx(2 * 1.1, rel=0.1)   # depth, hence motion, doubles


def test_archive_input(folder_with_gt, tmp_path):
    archive = tmp_path / "wall.zip"
    with zipfile.ZipFile(archive, "w") as zf:
        for f in sorted(folder_with_gt.rglob("*")):
            if f.is_file():
                zf.write(f, Path("wall") / f.relative_to(folder_with_gt))
    work = tmp_path / "work"
    summary = run_pipeline(archive, tmp_path / "out", JobParams.model_validate(NO_MCAP), work_dir=work)
    assert summary.frames == 12 and summary.evaluation is not None


def test_cancellation_stops_between_frames(tmp_path):
    source = job_inputs.write_folder_input(tmp_path / "long", frames=30)
    seen: list[tuple[str, int]] = []

    def progress(stage, done, total):
        seen.append((stage, done))

    def should_cancel():
        return any(stage == "classical" and done >= 10 for stage, done in seen)

    with pytest.raises(CancelledError):
        run_pipeline(source, tmp_path / "out", JobParams.model_validate(NO_MCAP), progress=progress,
                     should_cancel=should_cancel)
    classical = [done for stage, done in seen if stage == "classical"]
    assert 10 <= max(classical) < 30
    assert not (tmp_path / "out" / "report.json").exists()


def test_time_limit_fails_the_job(folder_with_gt, tmp_path):
    with pytest.raises(InputError, match="time limit") as info:
        run_pipeline(folder_with_gt, tmp_path, JobParams(time_limit_s=1e-9, outputs={"mcap": False}))
    assert info.value.code == "time_limit"


def test_user_strings_are_escaped_in_html(tmp_path):
    source = job_inputs.write_folder_input(tmp_path / "<b>bold<script>x()&\"'", frames=4, with_ground_truth=False)
    run_pipeline(source, tmp_path / "out", JobParams.model_validate(NO_MCAP))
    page = (tmp_path / "out" / "report.html").read_text()
    assert "<script>" not in page and "<b>bold" not in page
    assert "&lt;b&gt;bold&lt;script&gt;x()&amp;&quot;&#x27;" in page


@pytest.mark.parametrize("make_input, message", [
    (lambda root: root / "missing", "not found"),
    (lambda root: (root / "empty").mkdir() or root / "empty", "no known sequence layout"),
    (lambda root: (root / "junk.bin").write_bytes(b"\x00" * 64) and root / "junk.bin", "not a recognised input"),
])
def test_bad_input_is_an_input_error(tmp_path, make_input, message):
    with pytest.raises(InputError, match=message):
        run_pipeline(make_input(tmp_path), tmp_path / "out", JobParams())
    assert not (tmp_path / "out" / "report.json").exists()


def test_learned_without_checkpoint_fails_clearly(folder_with_gt, tmp_path):
    with pytest.raises(InputError, match="unknown checkpoint 'nope.ckpt'"):
        run_pipeline(folder_with_gt, tmp_path, JobParams(estimator="learned", checkpoint="nope.ckpt"))
    with pytest.raises(InputError, match="unknown checkpoint"):
        default_checkpoint_resolver("someone-elses-model")
    with pytest.raises(InputError, match="resolves to"):
        run_pipeline(folder_with_gt, tmp_path, JobParams(estimator="both"),
                     resolve_checkpoint=lambda name: tmp_path / "gone.ckpt")


def test_finetune_without_the_hook_fails_clearly(folder_with_gt, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "model.training.finetune", None)   # as in a build without fine-tuning
    checkpoint = tmp_path / "any.ckpt"
    checkpoint.write_bytes(b"not read before fine-tuning")
    params = JobParams(estimator="learned", checkpoint=str(checkpoint), finetune={"enabled": True})
    with pytest.raises(InputError, match="fine-tuning is not available in this version"):
        run_pipeline(folder_with_gt, tmp_path / "out", params)


# ------------------------------------------------------------------------------------- MCAP and learned


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory) -> Path:
    return job_inputs.write_tiny_checkpoint(tmp_path_factory.mktemp("ckpt") / "tiny.ckpt")


def test_mcap_input_and_trajectory_mcap(tmp_path):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    log = job_inputs.write_mcap_input(tmp_path / "wall.mcap", frames=10)
    out = tmp_path / "out"
    summary = run_pipeline(log, out, JobParams())
    assert "trajectory.mcap" in summary.artifacts and (out / "trajectory.mcap").is_file()
    assert summary.frames == 10 and summary.evaluation["classical"].ate_rmse_m < 0.1
    with open(out / "trajectory.mcap", "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        topics = {channel.topic for channel in reader.get_summary().channels.values()}
        poses = [m for _, channel, _, m in reader.iter_decoded_messages() if channel.topic == "/tgvo/pose"]
    assert {"/tgvo/path", "/tgvo/pose", "/tf"} <= topics
    assert any("ground_truth" in t for t in topics)
    assert len(poses) == 10
    assert poses[0].header.stamp.sec == 100                 # stamped with the source images' header stamps
    report = JobReport.model_validate_json((out / "report.json").read_text())
    assert report.sequence.info["topics"]["left"] == "/stereo/left/image_raw"   # what the reader chose


def test_both_estimators_give_a_disagreement_section(folder_with_gt, tiny_checkpoint, tmp_path):
    params = JobParams(estimator="both", checkpoint=str(tiny_checkpoint), device="cpu", outputs={"mcap": False},
                       disagreement_threshold=0.01)
    stages: list[str] = []
    summary = run_pipeline(folder_with_gt, tmp_path, params, progress=lambda s, d, t: stages.append(s))
    assert summary.estimators == ["classical", "learned"] and summary.primary_estimator == "learned"
    assert set(summary.evaluation) == {"classical", "learned"}
    d = summary.disagreement
    assert d is not None and d.estimators == ("learned", "classical") and d.n_pairs == 11
    assert d.n_flagged == len(d.flagged_frames) and d.max_translation_m >= d.mean_translation_m >= 0
    # primary (learned) and classical trajectories, both readable
    learned = read_kitti(tmp_path / "trajectory.kitti.txt")
    classical = read_kitti(tmp_path / "trajectory.classical.kitti.txt")
    assert len(read_tum(tmp_path / "trajectory.classical.tum")) == 12
    assert len(learned) == len(classical) == 12
    assert not np.allclose(learned.positions, classical.positions)
    report = JobReport.model_validate_json((tmp_path / "report.json").read_text())
    assert len(report.disagreement_frames) == 11
    assert "Disagreement between the estimators" in (tmp_path / "report.html").read_text()
    config = json.loads((tmp_path / "model_config.json").read_text())
    assert config["primary_estimator"] == "learned"
    assert config["learned"]["config"]["model"]["height"] == 64 and config["classical"]
    assert [s for i, s in enumerate(stages) if i == 0 or stages[i - 1] != s] == [
        "opening", "classical", "learned", "evaluating", "writing"]


def test_learned_depth_maps(folder_without_gt, tiny_checkpoint, tmp_path):
    params = JobParams(estimator="learned", checkpoint=str(tiny_checkpoint), device="cpu",
                       outputs={"mcap": False, "html": False, "plots": False, "depth": True})
    summary = run_pipeline(folder_without_gt, tmp_path, params)
    assert "depth.zip" in summary.artifacts
    with zipfile.ZipFile(tmp_path / "depth.zip") as zf:
        names = sorted(zf.namelist())
        info = json.loads(zf.read("depth/info.json"))
        import cv2
        depth = cv2.imdecode(np.frombuffer(zf.read("depth/000003.png"), np.uint8), cv2.IMREAD_UNCHANGED)
    assert names == [f"depth/{i:06d}.png" for i in range(8)] + ["depth/info.json"]
    assert depth.dtype == np.uint16 and depth.shape == (info["height"], info["width"]) == (64, 128)
    assert depth.min() > 0 and info["scale"] == 256
    # the job's checkpoint is named by file name only in what the user gets back
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["estimators"]["learned"]["info"]["checkpoint"] == "tiny.ckpt"
