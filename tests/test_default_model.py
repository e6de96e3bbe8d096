"""The packaged learned model (model/assets/default.ckpt): what it is, that it runs out of the box, and that
the stationary hold keeps it still at stops and holds no frame where the car moves."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from model.checkpoint import load_checkpoint_config, read_checkpoint
from model.inference import LearnedEstimator
from model.stationary import StationaryConfig
from model.stop_metrics import STILL_M, ground_truth_stops, moving_step_error, stop_drift_m
from model.synthetic import make_sequence
from model.synthetic.motion import MotionConfig
from services.cli import build_app
from services.worker.pipeline import DEFAULT_CHECKPOINT

ASSETS = DEFAULT_CHECKPOINT.parent


def test_the_default_checkpoint_is_the_cpu_preset_with_its_config_and_recipe():
    assert DEFAULT_CHECKPOINT.is_file(), "model/assets/default.ckpt is part of the package"
    assert DEFAULT_CHECKPOINT.stat().st_size < 20 * 2**20
    payload = read_checkpoint(DEFAULT_CHECKPOINT)
    assert payload["optimizer"] is None and payload["rng"] is None  # an inference copy
    config = load_checkpoint_config(DEFAULT_CHECKPOINT)
    # scripts/train_default.sh ships its no-TAPE run (at this training length it beats the TAPE run), trained
    # for all its steps, then its F2FPE pose path distilled into the classical estimator's steps twice, the
    # second time from the first one's averaged weights at half the learning rate (README)
    assert config.preset == "cpu" and not config.model.tape and payload["info"]["start_step"] == config.steps
    assert config.data.mirror_prob > 0 and config.loss.rigid_flow > 0
    distillation = payload["info"]["distillation"]
    assert payload["step"] == distillation["steps"] and distillation["rotation_m_per_rad"] > 0
    saved = json.loads((ASSETS / "default.json").read_text())
    assert saved["config"] == json.loads(config.to_json())
    assert saved["distillation"]["config"] == distillation
    earlier = payload["info"]["earlier_distillations"]
    assert [block["config"] for block in saved["earlier_distillations"]] == earlier
    assert len(earlier) == 1 and distillation["lr"] == earlier[0]["lr"] / 2
    assert "scripts/train_default.sh" in saved["command"] and "tgvo distil" in saved["distillation"]["command"]
    assert "seeds 1000-1009 (training), 1000-1029 (pose distillation)" in payload["info"]["data"]


@pytest.fixture(scope="module")
def drive_with_a_stop():
    """A kitti-like drive (held-out seed) that stops for 3 s after 2 s of driving."""
    return make_sequence("kitti-like", 70, seed=21, size=(188, 620), stops="2:3")


def test_run_with_the_default_checkpoint_uses_the_learned_model(drive_with_a_stop, tmp_path):
    from model.data.folder import write_folder_sequence

    folder = write_folder_sequence(make_sequence("kitti-like", 12, seed=22, size=(188, 620)), tmp_path / "seq")
    result = CliRunner().invoke(build_app(), ["run", str(folder), "--checkpoint", "default", "--out",
                                              str(tmp_path / "out"), "--quiet"])
    assert result.exit_code == 0, result.output
    summary = json.loads((tmp_path / "out" / "report.json").read_text())["summary"]
    assert summary["estimators"] == ["learned"]
    assert len(np.loadtxt(tmp_path / "out" / "trajectory.kitti.txt")) == 12


def test_stationary_hold_stops_the_drift_and_costs_the_moving_frames_nothing(drive_with_a_stop):
    gt = drive_with_a_stop.ground_truth
    assert ground_truth_stops(gt.T_world_cam), "the drive has a stop"
    held_result = LearnedEstimator(DEFAULT_CHECKPOINT, device="cpu").estimate(drive_with_a_stop)
    held = held_result.trajectory
    free = LearnedEstimator(DEFAULT_CHECKPOINT, device="cpu", hold_stationary=False).estimate(
        drive_with_a_stop).trajectory
    assert max(stop_drift_m(gt, held)) < 0.05
    # the car settles on its suspension after stopping: those frames rotate, and only their position is held
    settling = [f for f in held_result.frames if f.get("motion") == "rotating"]
    assert settling and all(f["translation_m"] == 0.0 and f["rotation_deg"] > 0.0 for f in settling)
    assert held_result.info["rotation_only_frames"] == len(settling)
    moving_held, moving_free = moving_step_error(gt, held), moving_step_error(gt, free)
    # Where the car moves, the hold changes only the frames it holds, and those only while the car creeps.
    # The image test calls the last 1.4 cm step before the stop stationary; the network's step (1.1 cm)
    # overrules it (model.stationary.confirm_motion), and never a frame where the car stands still. The
    # first step as the car pulls away (4 mm) reads as rotation alone after standing still: the detector
    # calls it moving, so its step is kept.
    true_steps = np.linalg.norm(gt.relative_motions()[:, :3, 3], axis=1)
    image_verdicts = [f.get("image_motion") for f in held_result.frames[1:]]
    assert held_result.info["overruled_frames"] == sum(v is not None for v in image_verdicts)
    overruled_still = [i for i, v in enumerate(image_verdicts) if v == "stationary"]
    assert overruled_still and all(true_steps[i] >= 0.005 for i in overruled_still), true_steps[overruled_still]
    held_still = [true_steps[i] for i, f in enumerate(held_result.frames[1:]) if f["stationary"]]
    assert max(held_still) < 0.005, max(held_still)
    # No frame where the car moves is held, so the moving frames' error is the network's own
    held_pairs = [i for i, f in enumerate(held_result.frames[1:]) if f["stationary"] or f.get("motion") == "rotating"]
    held_moving = [true_steps[i] for i in held_pairs if true_steps[i] >= STILL_M]
    assert held_moving == []
    assert moving_held["mean_m"] == pytest.approx(moving_free["mean_m"], abs=1e-12), (moving_held, moving_free)


@pytest.mark.parametrize("seed, rule", [(22, "slow step between moves"), (23, "slow step into the stop")])
def test_the_slow_steps_around_a_stop_are_integrated(seed, rule):
    """Steps of about a centimetre show too little parallax to read as moving. Seed 22's first step after
    pulling away reads "rotating" between two "moving" ones (model.stationary.settle_slow_step); seed 23's last
    step into its stop reads "rotating" by its parallax, but a rotation leaves too much of its image motion
    unexplained (StationaryConfig.min_translation_share). Both are integrated, and no frame where the car moves
    is held."""
    drive = make_sequence("kitti-like", 90, seed=seed, size=(188, 620), stops="5.5:2")
    gt = drive.ground_truth
    true_steps = np.r_[0.0, np.linalg.norm(gt.relative_motions()[:, :3, 3], axis=1)]
    held = LearnedEstimator(DEFAULT_CHECKPOINT, device="cpu").estimate(drive)
    assert max(stop_drift_m(gt, held.trajectory)) < 0.05
    held_moving = [i for i, f in enumerate(held.frames[1:], 1)
                   if (f["stationary"] or f.get("motion") == "rotating") and true_steps[i] >= STILL_M]
    assert held_moving == [], true_steps[held_moving]
    if rule == "slow step between moves":
        slow = [i for i, f in enumerate(held.frames) if f.get("slow_step")]
        assert slow and held.info["slow_step_frames"] == len(slow)
        assert all(held.frames[i]["image_motion"] == "rotating" and held.frames[i]["motion"] == "moving"
                   and true_steps[i] > 0.005 for i in slow), (slow, true_steps[slow])
    else:
        unruled = LearnedEstimator(DEFAULT_CHECKPOINT, device="cpu",
                                   stationary=StationaryConfig(min_translation_share=np.inf)).estimate(drive)
        creeping = [i for i, (f, g) in enumerate(zip(held.frames, unruled.frames))
                    if f.get("motion") == "moving" and g.get("motion") == "rotating"]
        assert creeping and all(true_steps[i] > 0.01 for i in creeping), (creeping, true_steps[creeping])


def test_a_gentle_creep_to_a_stop_is_integrated():
    """Braking at 1 m/s^2, the car creeps to the stop in steps the image calls stationary (25 and 15 mm on
    seed 24). The network's step overrules the first; the second follows an overruled one with a shorter step
    and is checked too (model.stationary.confirm_motion), so neither is held."""
    drive = make_sequence("kitti-like", 90, seed=24, size=(188, 620), stops="5.5:2",
                          motion=MotionConfig(brake_mps2=1.0))
    gt = drive.ground_truth
    true_steps = np.r_[0.0, np.linalg.norm(gt.relative_motions()[:, :3, 3], axis=1)]
    held = LearnedEstimator(DEFAULT_CHECKPOINT, device="cpu").estimate(drive)
    overruled = [i for i, f in enumerate(held.frames) if f.get("image_motion") == "stationary"
                 and f["motion"] == "moving"]
    assert any(i - 1 in overruled for i in overruled), overruled  # a chain of creeping steps
    assert all(true_steps[i] > 0.01 for i in overruled), (overruled, true_steps[overruled])
    held_creep = [i for i, f in enumerate(held.frames[1:], 1) if f["stationary"] and true_steps[i] >= 0.01]
    assert held_creep == [], true_steps[held_creep]
    assert max(stop_drift_m(gt, held.trajectory)) < 0.05


def test_cloud_shadows_over_a_stop_do_not_move_the_held_pose():
    """On the malaga-like preset cloud shadows drift over the scene while the car waits: the tracked corners
    creep against the still reference until one frame reads as moving, and the next reads still again. That
    lone verdict is held (model.stationary.settle_lone_moving); the default network, which never saw this rig,
    reads those still pairs as centimetres of motion."""
    drive = make_sequence("malaga-like", 90, seed=21, size=(192, 256), stops="1:7")
    gt = drive.ground_truth
    ((first, last),) = ground_truth_stops(gt.T_world_cam)
    held = LearnedEstimator(DEFAULT_CHECKPOINT, device="cpu").estimate(drive)
    free = LearnedEstimator(DEFAULT_CHECKPOINT, device="cpu", hold_stationary=False).estimate(drive)
    true_steps = np.r_[0.0, np.linalg.norm(gt.relative_motions()[:, :3, 3], axis=1)]
    lone = [i for i, f in enumerate(held.frames) if f.get("lone_moving")]
    assert len(lone) >= 3 and held.info["lone_moving_frames"] == len(lone)
    assert all(first < i <= last and true_steps[i] < 1e-4 for i in lone), (lone, true_steps[lone])
    assert all(held.frames[i]["image_motion"] == "moving" and held.frames[i]["stationary"]
               and held.frames[i]["translation_m"] == 0.0 for i in lone)
    saved = sum(np.linalg.norm(free.frames[i]["raw_pose"][3:]) for i in lone)
    assert saved > 0.05, saved  # what integrating those frames would have cost
    # once the body has settled, nothing moves the held pose until the car drives off
    positions = held.trajectory.T_world_cam[:, :3, 3]
    settled = first + 10
    assert np.linalg.norm(positions[last] - positions[settled]) < 1e-3
