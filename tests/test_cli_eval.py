"""``tgvo eval`` end to end through typer's CliRunner, on real trajectory files."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from model.geometry import axis_angle_to_matrix, make_transform
from model.trajectory import Trajectory, write_json, write_kitti, write_tum
from services.cli import build_app
from tests.trajectory_factory import drive

REQUIRED_KEYS = {"alignment", "n_frames", "n_gt_frames", "path_length_m", "t_err_pct", "r_err_deg_per_100m",
                 "reason", "ate_rmse_m", "rpe_trans_m", "rpe_rot_deg", "n_segments", "per_length", "per_speed",
                 "scale", "name"}


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict[str, Path]:
    folder = tmp_path_factory.mktemp("eval")
    gt = drive(1100, step_m=1.1, seed=6)
    rng = np.random.default_rng(0)
    steps = gt.relative_motions()
    noise = make_transform(axis_angle_to_matrix(rng.normal(0, 1e-4, (len(steps), 3))), rng.normal(0, 0.01, (len(steps), 3)))
    pred = Trajectory.from_relative(steps @ noise, gt.timestamps_s, gt.frame_indices)
    paths = {"gt": folder / "gt.txt", "pred": folder / "pred.txt", "pred_tum": folder / "pred.tum",
             "skip": folder / "skip.txt", "json": folder / "pred.json", "bad": folder / "bad.txt",
             "long": folder / "long.txt"}
    write_kitti(gt, paths["gt"])
    write_kitti(pred, paths["pred"])
    write_tum(pred, paths["pred_tum"])
    write_json(pred, paths["json"])
    write_kitti(pred.select(np.arange(0, 1100, 2)), paths["skip"])  # 13 numbers, every other frame
    lines = paths["pred"].read_text().splitlines()
    lines[6] = lines[6].replace(lines[6].split()[3], "x1.0", 1)
    paths["bad"].write_text("\n".join(lines) + "\n")
    write_kitti(drive(1200, seed=1), paths["long"])
    return paths


def _run(*args: str):
    return CliRunner().invoke(build_app(), ["eval", *args])


def test_single_prediction_json_has_the_report_keys(files, tmp_path):
    out = tmp_path / "report.json"
    result = _run("--gt", str(files["gt"]), "--pred", str(files["pred"]), "--align", "7dof", "--json", str(out))
    assert result.exit_code == 0, result.output
    data = json.loads(out.read_text())
    assert REQUIRED_KEYS <= set(data)
    assert data["name"] == "pred" and data["alignment"] == "7dof" and data["n_frames"] == 1100
    assert 0 < data["t_err_pct"] < 10 and data["per_length"][0]["length_m"] == 100.0
    assert "t_err %" in result.stdout and "pred" in result.stdout  # the table is still printed


def test_json_to_stdout(files):
    result = _run("--gt", str(files["gt"]), "--pred", str(files["json"]), "--json", "-")
    assert result.exit_code == 0, result.output
    assert REQUIRED_KEYS <= set(json.loads(result.stdout))


def test_several_predictions_give_a_results_list_and_plots(files, tmp_path):
    out, plots = tmp_path / "all.json", tmp_path / "plots"
    result = _run("--gt", str(files["gt"]), "--pred", str(files["pred"]), "--pred", str(files["skip"]),
                  "--pred", str(files["pred_tum"]), "--name", "full", "--name", "half", "--name", "tum",
                  "--align", "scale", "--json", str(out), "--plots", str(plots))
    assert result.exit_code == 0, result.output
    data = json.loads(out.read_text())
    assert [r["name"] for r in data["results"]] == ["full", "half", "tum"]
    assert all(REQUIRED_KEYS <= set(r) for r in data["results"])
    full, half, tum = data["results"]
    assert half["n_frames"] == 550 and half["n_segments"] < full["n_segments"]
    assert tum["t_err_pct"] == pytest.approx(full["t_err_pct"], rel=1e-6)
    for name in ("top_view.png", "errors_vs_length.png", "errors_vs_speed.png"):
        image = cv2.imread(str(plots / name))
        assert image is not None and image.size > 100_000
    lines = result.stdout.splitlines()
    assert any(line.startswith("full ") for line in lines) and any(line.startswith("half ") for line in lines)


def test_table_without_json_and_null_errors_for_short_runs(files, tmp_path):
    short = tmp_path / "short.txt"
    write_kitti(drive(40, seed=2), short)
    result = _run("--gt", str(short), "--pred", str(short))
    assert result.exit_code == 0, result.output
    assert "n/a" in result.stdout and "no KITTI error" in result.stdout


@pytest.mark.parametrize("case", ["malformed", "missing", "frames_not_in_gt", "bad_align", "bad_format", "names"])
def test_bad_input_exits_2_with_a_message(files, case):
    args = {
        "malformed": ["--gt", str(files["gt"]), "--pred", str(files["bad"])],
        "missing": ["--gt", str(files["gt"]), "--pred", str(files["gt"].parent / "nope.txt")],
        "frames_not_in_gt": ["--gt", str(files["gt"]), "--pred", str(files["long"])],
        "bad_align": ["--gt", str(files["gt"]), "--pred", str(files["pred"]), "--align", "9dof"],
        "bad_format": ["--gt", str(files["gt"]), "--pred", str(files["pred"]), "--format", "csv"],
        "names": ["--gt", str(files["gt"]), "--pred", str(files["pred"]), "--name", "a", "--name", "b"],
    }[case]
    result = _run(*args)
    assert result.exit_code == 2, result.output
    expected = {"malformed": "bad.txt:7", "missing": "not found", "frames_not_in_gt": "not in the ground truth",
                "bad_align": "9dof", "bad_format": "csv", "names": "--name"}[case]
    assert expected in result.stderr and result.stderr.startswith("error: ")
    assert "Traceback" not in result.output
    assert result.exception is None or isinstance(result.exception, SystemExit)


def test_console_entry_point_reports_bad_file_without_traceback(files):
    """The real process: ``services.cli:main`` is what the ``tgvo`` console script runs."""
    proc = subprocess.run([sys.executable, "-c", "from services.cli import main; main()", "eval",
                           "--gt", str(files["gt"]), "--pred", str(files["bad"])],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert "bad.txt:7" in proc.stderr and "non-numeric" in proc.stderr and "Traceback" not in proc.stderr
