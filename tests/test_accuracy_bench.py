"""``tgvo bench accuracy``: every estimator scored on every drive, ablation rows labelled from the configs."""

from __future__ import annotations

import json

import pytest
import torch
from typer.testing import CliRunner

from model.checkpoint import save_checkpoint
from model.networks.framework import VOFramework
from model.training.config import TrainConfig
from services.accuracy_bench import variant_label
from services.cli import build_app
from tests.test_networks import tiny_model_config


def _checkpoint(path, **model_update):
    torch.manual_seed(0)
    config = TrainConfig(preset="test", model=tiny_model_config(64, 160, **model_update))
    net = VOFramework(config.model)
    net.pose_net.pose_estimator.translation[-1].bias.data = torch.tensor([0.0, 0.0, 0.8])  # drive forward
    save_checkpoint(path, net, config)
    return path


@pytest.mark.parametrize("ablation, tape, label", [
    ("baseline", False, "Baseline"), ("baseline+ffg", False, "Baseline+FFG"),
    ("baseline+ifg", True, "Baseline+IFG+TAPE"), ("f2fpe", False, "F2FPE"), ("f2fpe", True, "F2FPE+TAPE"),
])
def test_variant_labels_follow_the_papers_ablation_rows(ablation, tape, label):
    assert variant_label(TrainConfig(model=tiny_model_config(ablation=ablation, tape=tape))) == label


def test_bench_scores_each_estimator_on_each_drive(tmp_path):
    default = _checkpoint(tmp_path / "default.ckpt")
    baseline = _checkpoint(tmp_path / "baseline.ckpt", ablation="baseline", tape=False)
    no_tape = _checkpoint(tmp_path / "no_tape.ckpt", tape=False)
    out = tmp_path / "accuracy.json"
    result = CliRunner().invoke(build_app(), [
        "bench", "accuracy", "--json", str(out), "--checkpoint", str(default), "--variant", str(baseline),
        "--variant", str(no_tape),
        "--kitti-seeds", "7", "--kitti-frames", "25", "--malaga-seeds", "8", "--malaga-frames", "12",
        "--scale", "0.25", "--cache-dir", str(tmp_path / "cache"), "--workers", "1", "--no-progress",
        "--plots", str(tmp_path / "plots"), "--refine", "--mirror-average"])
    assert result.exit_code == 0, result.output
    report = json.loads(out.read_text())
    estimators = ["F2FPE", "F2FPE+refine", "F2FPE+mirror", "TAPE", "Baseline", "F2FPE (no_tape.ckpt)", "classical"]
    assert [(r["preset"], r["estimator"]) for r in report["rows"]] == (
        [("kitti-like", e) for e in estimators] + [("malaga-like", e) for e in estimators])
    assert [s["image_size"] for s in report["sequences"]] == [[94, 310], [192, 256]]
    for row in report["rows"]:
        assert row["frames"] == (25 if row["preset"] == "kitti-like" else 12)
        assert row["ate_rmse_m"] >= 0
    # the untrained nets drive straight ahead 0.8 m per frame: their ATE is far from the classical one's
    kitti = report["summary"]["kitti-like"]
    assert kitti["classical"]["ate_rmse_m"] < kitti["F2FPE"]["ate_rmse_m"]
    assert [(row["row"], row["checkpoint"]) for row in report["ablation"]] == [
        ("Baseline", "baseline.ckpt"), ("F2FPE", "no_tape.ckpt"), ("F2FPE+TAPE", "default.ckpt")]
    assert [(s["preset"], s["seed"]) for s in report["stationary"]] == [("kitti-like", 7), ("malaga-like", 8)]
    for entry in report["stationary"]:
        assert set(entry) >= {"hold", "no_hold"}
        assert entry["no_hold"]["held_frames"] == entry["no_hold"]["lone_moving_frames"] == 0
        assert entry["no_hold"]["slow_step_frames"] == 0
        assert len(entry["hold"]["stop_drift_m"]) == len(entry["no_hold"]["stop_drift_m"]) == entry["stops"]
    assert len(report["plots"]) == 2 and all((tmp_path / "plots").glob("*.png"))


def test_a_missing_variant_is_a_usage_error(tmp_path):
    default = _checkpoint(tmp_path / "default.ckpt")
    result = CliRunner().invoke(build_app(), ["bench", "accuracy", "--json", str(tmp_path / "a.json"),
                                              "--checkpoint", str(default), "--variant", str(tmp_path / "nope.ckpt")])
    assert result.exit_code == 2 and "nope.ckpt" in result.output
