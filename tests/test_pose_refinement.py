"""Direct photometric refinement (model/pose_refinement.py) on rendered frames with the renderer's exact depth,
and the learned estimator's and the service's ``refine`` option."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from api_schemas.jobs import JobParams
from model.geometry import rotation_angle, se3_inverse
from model.inference import LearnedEstimator
from model.pose_refinement import RefinementConfig, refine_relative_poses, rgb_to_gray, se3_exp
from model.synthetic import make_scenario, make_sequence
from model.training.data import resize_rgb
from services.worker.pipeline import DEFAULT_CHECKPOINT

H, W = 96, 320


@pytest.fixture(scope="module")
def moving_pairs():
    """Three consecutive-frame pairs of a kitti-like drive at speed: gray images, exact depth of the second
    frame, K at 96x320 and the true ``T_t_t1``, as tensors."""
    scenario = make_scenario("kitti-like", 40, seed=31, stops="none", lighting="static", size=(188, 620))
    T_world_cam = scenario.ground_truth.T_world_cam
    K = torch.from_numpy(scenario.calibration.scaled_to(W, H).K).float()
    sources, targets, depths, truths = [], [], [], []
    for i in (10, 20, 30):
        first, second = scenario.render(i), scenario.render(i + 1)
        for images, view in ((sources, first), (targets, second)):
            rgb = torch.from_numpy(resize_rgb(view.left, W, H)).permute(2, 0, 1).float() / 255.0
            images.append(rgb_to_gray(rgb[None])[0])
        depths.append(torch.from_numpy(cv2.resize(second.depth_m.astype(np.float32), (W, H),
                                                  interpolation=cv2.INTER_NEAREST))[None])
        truths.append(torch.from_numpy(se3_inverse(T_world_cam[i]) @ T_world_cam[i + 1]).float())
    return (torch.stack(sources), torch.stack(targets), torch.stack(depths), K.expand(3, 3, 3),
            torch.stack(truths))


def _perturbed(truth: torch.Tensor, length_factor: float, yaw_rad: float) -> torch.Tensor:
    """``truth (B,4,4)`` with its translation scaled and a yaw error added."""
    T = truth.clone()
    T[:, :3, 3] *= length_factor
    twist = torch.zeros(T.shape[0], 6)
    twist[:, 4] = yaw_rad
    return se3_exp(twist) @ T


def test_se3_exp_of_a_pure_rotation_and_a_pure_translation():
    twist = torch.tensor([[0.0, 0.0, 0.0, 0.0, 0.0, 0.3], [1.0, -2.0, 0.5, 0.0, 0.0, 0.0]])
    T = se3_exp(twist)
    c, s = np.cos(0.3), np.sin(0.3)
    np.testing.assert_allclose(T[0, :3, :3].numpy(), [[c, -s, 0], [s, c, 0], [0, 0, 1]], atol=1e-6)
    translation = np.eye(4)
    translation[:3, 3] = [1.0, -2.0, 0.5]
    np.testing.assert_allclose(T[1].numpy(), translation, atol=1e-6)


def test_se3_refinement_recovers_a_short_step_and_a_yaw_error(moving_pairs):
    source, target, depth, K, truth = moving_pairs
    assert float(truth[:, :3, 3].norm(dim=1).min()) > 0.5  # the car moves
    initial = _perturbed(truth, 0.85, np.radians(0.3))
    result = refine_relative_poses(source, target, depth, K, initial, RefinementConfig(mode="se3"))
    assert bool(result.accepted.all())
    assert bool((result.error_after < result.error_before).all())
    length_ratio = result.T_source_target[:, :3, 3].norm(dim=1) / truth[:, :3, 3].norm(dim=1)
    np.testing.assert_allclose(length_ratio.numpy(), 1.0, atol=0.02)
    error = torch.linalg.inv(truth.double()) @ result.T_source_target.double()
    assert np.degrees(rotation_angle(error[:, :3, :3].numpy())).max() < 0.1  # from 0.3 degrees


def test_length_refinement_keeps_the_rotation_and_direction_and_fixes_the_length(moving_pairs):
    source, target, depth, K, truth = moving_pairs
    initial = _perturbed(truth, 0.85, 0.0)
    result = refine_relative_poses(source, target, depth, K, initial)  # the default mode: length
    assert RefinementConfig().mode == "length" and bool(result.accepted.all())
    refined = result.T_source_target
    torch.testing.assert_close(refined[:, :3, :3], initial[:, :3, :3])
    direction = torch.nn.functional.cosine_similarity(refined[:, :3, 3], initial[:, :3, 3], dim=1)
    np.testing.assert_allclose(direction.numpy(), 1.0, atol=1e-6)
    length_ratio = refined[:, :3, 3].norm(dim=1) / truth[:, :3, 3].norm(dim=1)
    np.testing.assert_allclose(length_ratio.numpy(), 1.0, atol=0.02)  # from 0.85


def test_a_standing_step_and_a_wrong_depth_keep_the_initial_pose(moving_pairs):
    source, target, depth, K, truth = moving_pairs
    still = truth.clone()
    still[:, :3, 3] *= 1e-3  # 1 mm: no direction to scale
    kept = refine_relative_poses(source, target, depth, K, still)
    assert not bool(kept.accepted.any())
    torch.testing.assert_close(kept.T_source_target, still)
    # half the true depth: the alignment halves the step, as a DepthNet at the wrong scale would make it
    halved = refine_relative_poses(source, target, depth * 0.5, K, truth)
    ratio = halved.T_source_target[:, :3, 3].norm(dim=1) / truth[:, :3, 3].norm(dim=1)
    assert float(ratio.max()) < 0.7


def test_shapes_are_checked(moving_pairs):
    source, target, depth, K, truth = moving_pairs
    with pytest.raises(ValueError, match="gray"):
        refine_relative_poses(source.repeat(1, 3, 1, 1), target, depth, K, truth)
    with pytest.raises(ValueError, match="target_depth"):
        refine_relative_poses(source, target, depth[:, :, :10], K, truth)
    with pytest.raises(ValueError, match="T_source_target"):
        refine_relative_poses(source, target, depth, K, truth[:2])


def test_the_learned_estimator_refines_step_lengths_only():
    drive = make_sequence("kitti-like", 16, seed=23, size=(188, 620), stops="none")
    plain = LearnedEstimator(DEFAULT_CHECKPOINT, device="cpu").estimate(drive)
    refined = LearnedEstimator(DEFAULT_CHECKPOINT, device="cpu", refine=True).estimate(drive)
    assert plain.info["refine"] is False and plain.info["refined_pairs"] is None
    assert refined.info["refine"] is True and refined.info["refined_pairs"] >= 10
    changed = 0
    for a, b in zip(plain.frames[1:], refined.frames[1:]):
        if a["motion"] != "moving":
            continue
        assert b["rotation_deg"] == pytest.approx(a["rotation_deg"], abs=1e-6)
        changed += abs(b["translation_m"] - a["translation_m"]) > 1e-4
    assert changed >= 10


def test_refine_is_a_learned_option():
    assert JobParams(estimator="learned", refine=True).refine is True
    assert JobParams().refine is None  # the pipeline then follows finetune.enabled
    with pytest.raises(ValueError, match="refine applies to the learned estimator"):
        JobParams(estimator="classical", refine=True)
