"""model.mirror and test-time mirror averaging: the mirrored rig's reading maps back to the left camera."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from model.geometry import (average_motions, axis_angle_to_matrix, make_transform, pose_vector_to_matrix,
                            se3_inverse)
from model.inference import LearnedEstimator, load_cached
from model.mirror import MIRROR_X, left_motion_from_mirrored, mirrored_intrinsics, mirrored_motion_from_left
from model.training.data import resize_rgb
from tests import plane_scene as ps
from tests.test_inference import H, W, biased_checkpoint

RNG = np.random.default_rng(7)


def _random_motion() -> np.ndarray:
    return make_transform(axis_angle_to_matrix(RNG.normal(0, 0.05, 3)), RNG.normal(0, 0.5, 3))


def test_mirrored_intrinsics_project_the_mirrored_point_to_the_flipped_pixel():
    K = np.array([[300.0, 0, 150.3], [0, 300.0, 48.0], [0, 0, 1]])
    width = 320
    point = np.array([1.3, -0.4, 7.0])
    u = (K @ point)[0] / point[2]
    K_m = mirrored_intrinsics(K, width)
    u_m = (K_m @ (MIRROR_X[:3, :3] @ point))[0] / point[2]
    assert u_m == pytest.approx(width - 1 - u)
    assert K[0, 2] == 150.3  # the input is not changed


def test_the_mirrored_rigs_motion_maps_back_to_the_left_cameras():
    baseline = 0.54
    T_left_right = make_transform(np.eye(3), [baseline, 0.0, 0.0])
    for _ in range(5):
        T_left = _random_motion()
        T_right = se3_inverse(T_left_right) @ T_left @ T_left_right  # the rigidly attached right camera
        seen_in_mirror = MIRROR_X @ T_right @ MIRROR_X  # the flipped right camera is the mirrored rig's left
        np.testing.assert_allclose(left_motion_from_mirrored(seen_in_mirror, baseline), T_left, atol=1e-12)
        np.testing.assert_allclose(mirrored_motion_from_left(T_left, baseline), seen_in_mirror, atol=1e-12)
        # a turn reads as the opposite turn in the mirror, and the rig offset matters while turning
        assert not np.allclose(left_motion_from_mirrored(seen_in_mirror, -baseline), T_left, atol=1e-3)


def test_average_motions_is_the_midpoint_of_two_readings():
    axis = np.array([0.2, 1.0, -0.1]) / np.linalg.norm([0.2, 1.0, -0.1])
    T_a = make_transform(axis_angle_to_matrix(axis * 0.02), [0.1, 0.0, 1.0])
    T_b = make_transform(axis_angle_to_matrix(axis * 0.04), [0.3, 0.2, 1.2])
    mean = average_motions(T_a, T_b)
    np.testing.assert_allclose(mean[:3, :3], axis_angle_to_matrix(axis * 0.03), atol=1e-6)
    np.testing.assert_allclose(mean[:3, 3], [0.2, 0.1, 1.1])
    np.testing.assert_allclose(average_motions(T_a, T_a), T_a, atol=1e-12)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    # clearly non-zero motions that depend on the images and the intrinsics
    return biased_checkpoint(tmp_path_factory.mktemp("ckpt") / "model.ckpt", 5, [0.01, 0.03, -0.02],
                             [0.2, -0.05, 0.6], weight_scale=300.0)


def test_mirror_averaging_means_the_direct_and_the_mirrored_reading(checkpoint):
    """Each step is the mean of the pose network on the left pair and, mapped back through the mirror and the
    rig, on the flipped right pair with the mirrored intrinsics."""
    seq = ps.sequence(frames=5, width=200, height=80)  # not the network size: frames are resized
    # an off-centre principal point, so that the mirrored intrinsics differ (the images need not match it)
    seq = dataclasses.replace(seq, calibration=dataclasses.replace(seq.calibration, cx=seq.calibration.cx + 30))
    calib = seq.calibration.scaled_to(W, H)
    net, _ = load_cached(checkpoint, torch.device("cpu"), ("pose",))
    frames = list(seq)

    def reading(img_t, img_t1, K):
        def tensor(img):
            return torch.from_numpy(resize_rgb(img, W, H)).permute(2, 0, 1)[None].float() / 255

        with torch.no_grad():
            vector = net.pose_net(tensor(img_t), tensor(img_t1), torch.tensor(K, dtype=torch.float32)[None],
                                  need_flow=False).pose[0]
        return pose_vector_to_matrix(vector.double().numpy())

    direct = reading(frames[2].left, frames[3].left, calib.K)
    mirrored = reading(np.ascontiguousarray(frames[2].right[:, ::-1]), np.ascontiguousarray(frames[3].right[:, ::-1]),
                       mirrored_intrinsics(calib.K, W))
    expected = average_motions(direct, left_motion_from_mirrored(mirrored, calib.baseline_m))
    estimator = LearnedEstimator(checkpoint, device="cpu", hold_stationary=False, mirror_average=True)
    result = estimator.estimate(seq)
    np.testing.assert_allclose(result.trajectory.relative_motions()[2], expected, atol=1e-5)
    assert result.info["mirror_average"] is True
    assert np.abs(expected - direct).max() > 1e-3  # the mirrored reading changes the step
