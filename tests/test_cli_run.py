"""``tgvo run`` (services/cli/run_cmd.py) on real inputs."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from api_schemas.jobs import JobReport
from model.trajectory import read_kitti
from services.cli import build_app
from tests import job_inputs

runner = CliRunner()
TGVO = [sys.executable, "-c", "import sys; from services.cli import main; sys.argv[0] = 'tgvo'; main()"]


@pytest.fixture(scope="module")
def folder(tmp_path_factory) -> Path:
    return job_inputs.write_folder_input(tmp_path_factory.mktemp("input") / "wall", frames=10)


def _run(*args: str):
    return runner.invoke(build_app(), ["run", *args], catch_exceptions=False)


def test_run_on_a_folder_prints_summary_and_report_location(folder, tmp_path):
    out = tmp_path / "out"
    result = _run(str(folder), "--out", str(out), "--params", '{"outputs": {"mcap": false}}', "--quiet")
    assert result.exit_code == 0, result.output
    assert "10 frames" in result.output
    assert "classical" in result.output and "ATE" in result.output
    assert f"report: {out / 'report.html'}" in result.output
    report = JobReport.model_validate_json((out / "report.json").read_text())
    assert report.summary.frames == 10 and report.summary.evaluation is not None


def test_options_override_params(folder, tmp_path):
    params_file = tmp_path / "params.json"
    params_file.write_text(json.dumps({"stride": 3, "alignment": "scale", "outputs": {"mcap": False, "html": False}}))
    out = tmp_path / "out"
    result = _run(str(folder), "--out", str(out), "--params", str(params_file), "--stride", "2",
                  "--max-frames", "3", "--quiet")
    assert result.exit_code == 0, result.output
    assert read_kitti(out / "trajectory.kitti.txt").frame_indices.tolist() == [0, 2, 4]
    saved = json.loads((out / "params.json").read_text())
    assert (saved["stride"], saved["max_frames"], saved["alignment"]) == (2, 3, "scale")
    assert saved["outputs"]["html"] is False and not (out / "report.html").exists()
    assert f"report: {out / 'report.json'}" in result.output


def test_progress_bars_name_the_stages(folder, tmp_path):
    result = runner.invoke(build_app(), ["run", str(folder), "--out", str(tmp_path),
                                         "--params", '{"outputs": {"mcap": false, "plots": false, "html": false}}'])
    assert result.exit_code == 0, result.output
    for stage in ("opening", "classical", "evaluating", "writing"):
        assert stage in result.output


@pytest.mark.parametrize("args, message", [
    (["MISSING"], "input not found"),
    (["FOLDER", "--estimator", "magic"], "--estimator must be one of"),
    (["FOLDER", "--align", "8dof"], "--align must be one of"),
    (["FOLDER", "--params", "{not json"], "invalid JSON"),
    (["FOLDER", "--params", '{"stride": 0}'], "stride"),
    (["FOLDER", "--params", '{"unknown_field": 1}'], "unknown_field"),
    (["FOLDER", "--estimator", "learned", "--checkpoint", "nowhere.ckpt"], "unknown checkpoint 'nowhere.ckpt'"),
])
def test_bad_input_exits_2_with_the_message(folder, tmp_path, args, message):
    places = {"FOLDER": str(folder), "MISSING": str(tmp_path / "missing")}
    args = [places.get(a, a) for a in args]
    result = runner.invoke(build_app(), ["run", *args, "--out", str(tmp_path / "out"), "-q"])
    assert result.exit_code == 2, result.output
    assert message in result.output
    assert "Traceback" not in result.output


def test_console_script_runs(folder, tmp_path):
    """The ``tgvo`` entry point in a subprocess, as a user runs it."""
    out = tmp_path / "out"
    proc = subprocess.run([*TGVO, "run", str(folder), "--out", str(out), "-q",
                           "--params", '{"outputs": {"mcap": false, "plots": false, "html": false}}'],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert (out / "report.json").is_file()
    bad = subprocess.run([*TGVO, "run", str(tmp_path / "nothing"), "-q"],
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2
    assert "input not found" in bad.stderr and "Traceback" not in bad.stderr


def test_run_on_an_mcap_log(tmp_path):
    log = job_inputs.write_mcap_input(tmp_path / "wall.mcap", frames=8)
    out = tmp_path / "out"
    result = _run(str(log), "--out", str(out), "--quiet", "--align", "scale")
    assert result.exit_code == 0, result.output
    assert "8 frames" in result.output and "scale" in result.output
    assert {"trajectory.mcap", "trajectory.kitti.txt", "report.html"} <= {p.name for p in out.iterdir()}
    report = JobReport.model_validate_json((out / "report.json").read_text())
    assert report.summary.evaluation["classical"].alignment == "scale"


def test_learned_and_both_from_the_command_line(folder, tmp_path):
    checkpoint = job_inputs.write_tiny_checkpoint(tmp_path / "tiny.ckpt")
    out = tmp_path / "out"
    result = _run(str(folder), "--out", str(out), "--quiet", "--estimator", "both", "--checkpoint", str(checkpoint),
                  "--device", "cpu", "--depth", "--params", '{"outputs": {"mcap": false, "plots": false}}')
    assert result.exit_code == 0, result.output
    assert "learned (primary)" in result.output and "disagreement learned vs classical" in result.output
    assert {"depth.zip", "trajectory.classical.kitti.txt"} <= {p.name for p in out.iterdir()}
    saved = json.loads((out / "params.json").read_text())
    assert saved["outputs"]["depth"] is True and saved["device"] == "cpu"


def test_too_few_frames(tmp_path):
    one = job_inputs.write_folder_input(tmp_path / "one", frames=1)
    result = runner.invoke(build_app(), ["run", str(one), "--out", str(tmp_path / "out"), "-q"])
    assert result.exit_code == 2
    assert "at least 2" in result.output


def test_run_on_a_synthetic_kitti_layout(tmp_path):
    """A rendered street in the KITTI odometry layout (synthetic world writer): the real-data path."""
    from model.synthetic import make_scenario
    from model.synthetic.writers import write_scenario

    root = tmp_path / "kitti"
    write_scenario(make_scenario("kitti-like", frames=16, seed=3, size=(128, 416)), root, fmt="kitti")
    out = tmp_path / "out"
    result = _run(str(root), "--out", str(out), "--quiet", "--params", '{"outputs": {"mcap": false}}')
    assert result.exit_code == 0, result.output
    report = JobReport.model_validate_json((out / "report.json").read_text())
    evaluation = report.summary.evaluation["classical"]
    assert report.summary.frames == 16 and report.summary.gt_path_length_m > 5
    assert evaluation.ate_rmse_m < 0.05 * report.summary.gt_path_length_m    # classical VO tracks the street
