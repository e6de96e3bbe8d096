"""LearnedEstimator: batched F2FPE pose path, integration, diagnostics, cancellation, caching, stationarity."""

from __future__ import annotations

import os

import numpy as np
import pytest
import torch

from model import inference
from model.checkpoint import save_checkpoint
from model.errors import CancelledError, InputError
from model.estimator import Estimator
from model.geometry import pose_vector_to_matrix
from model.inference import LearnedEstimator, load_cached
from model.networks.framework import VOFramework
from model.sequence import StereoFrame, StereoSequence
from model.training.config import TrainConfig
from model.training.data import resize_rgb
from tests import plane_scene as ps
from tests.test_networks import tiny_model_config

H, W = 64, 160


def biased_checkpoint(path, seed: int, rotation_bias, translation_bias, weight_scale: float = 1.0):
    """A tiny untrained framework at ``H x W`` whose pose head's last layers have the given biases and weights
    scaled by ``weight_scale`` (clearly non-zero motions; the larger the scale, the more they depend on the
    images), saved at ``path``."""
    torch.manual_seed(seed)
    config = TrainConfig(preset="test", model=tiny_model_config(H, W))
    net = VOFramework(config.model)
    head = net.pose_net.pose_estimator
    for layer, bias in ((head.rotation[-1], rotation_bias), (head.translation[-1], translation_bias)):
        layer.weight.data *= weight_scale
        layer.bias.data = torch.tensor(bias, dtype=torch.float32)
    save_checkpoint(path, net, config)
    return path


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    # the untrained pose head produces clearly non-zero motions, so integration is visible
    return biased_checkpoint(tmp_path_factory.mktemp("ckpt") / "model.ckpt", 3, [0.02, -0.01, 0.03],
                             [0.1, -0.05, 0.5])


@pytest.fixture(scope="module")
def sequence():
    return ps.sequence(frames=7, width=200, height=80)  # not the network size: frames are resized


def _with_indices(seq: StereoSequence, indices: list[int], repeat: dict[int, int] | None = None) -> StereoSequence:
    """The sequence's frames renumbered to ``indices``; ``repeat[i] = j`` replaces frame i's images by frame j's."""
    frames = list(seq)
    repeat = repeat or {}

    def open_frames():
        for i, (frame, index) in enumerate(zip(frames, indices)):
            src = frames[repeat.get(i, i)]
            yield StereoFrame(index, index / 10.0, src.left.copy(), src.right.copy())

    return StereoSequence(seq.calibration, open_frames, len(indices), None, "renumbered")


def test_implements_the_estimator_protocol(checkpoint, sequence):
    estimator: Estimator = LearnedEstimator(checkpoint, device="cpu", batch_size=4)
    assert estimator.name == "learned"
    calls = []
    result = estimator.estimate(sequence, progress=lambda done, total: calls.append((done, total)))
    traj = result.trajectory
    assert len(traj) == 7 and np.array_equal(traj.frame_indices, np.arange(7))
    np.testing.assert_allclose(traj.timestamps_s, np.arange(7) / 10.0)
    np.testing.assert_allclose(traj.T_world_cam[0], np.eye(4))
    assert len(result.frames) == 7 and [f["index"] for f in result.frames] == list(range(7))
    assert all({"stationary", "time_ms", "translation_m", "rotation_deg"} <= set(f) for f in result.frames[1:])
    assert result.info["name"] == "learned" and result.info["pairs"] == 6 and result.info["ifg"] == "dis"
    assert calls[-1] == (7, 7) and [c[0] for c in calls] == sorted(c[0] for c in calls) and len(calls) >= 2


def test_steps_are_the_pose_networks_T_t_t1_integrated(checkpoint, sequence):
    result = LearnedEstimator(checkpoint, device="cpu", batch_size=4, hold_stationary=False).estimate(sequence)
    net, config = load_cached(checkpoint, torch.device("cpu"), ("pose",))
    frames = list(sequence)
    calib = sequence.calibration.scaled_to(W, H)

    def tensor(img):
        return torch.from_numpy(resize_rgb(img, W, H)).permute(2, 0, 1)[None].float() / 255

    with torch.no_grad():
        vector = net.pose_net(tensor(frames[2].left), tensor(frames[3].left),
                              torch.tensor(calib.K, dtype=torch.float32)[None], need_flow=False).pose[0]
    T_2_3 = pose_vector_to_matrix(vector.double().numpy())
    steps = result.trajectory.relative_motions()
    np.testing.assert_allclose(steps[2], T_2_3, atol=1e-5)
    assert np.linalg.norm(steps[2][:3, 3]) > 0.3  # the biased head moves: integration is not trivially identity
    np.testing.assert_allclose(result.trajectory.T_world_cam[3],
                               result.trajectory.T_world_cam[2] @ T_2_3, atol=1e-5)


def test_batch_size_does_not_change_the_result(checkpoint, sequence):
    one = LearnedEstimator(checkpoint, device="cpu", batch_size=1).estimate(sequence)
    many = LearnedEstimator(checkpoint, device="cpu", batch_size=16).estimate(sequence)
    np.testing.assert_allclose(one.trajectory.T_world_cam, many.trajectory.T_world_cam, atol=1e-5)


def test_frame_indices_with_gaps_are_kept(checkpoint, sequence):
    gappy = _with_indices(sequence, [0, 1, 2, 5, 6, 9, 10])
    result = LearnedEstimator(checkpoint, device="cpu").estimate(gappy)
    assert result.trajectory.frame_indices.tolist() == [0, 1, 2, 5, 6, 9, 10]


def test_stationary_frames_hold_the_pose(checkpoint, sequence):
    still = _with_indices(sequence, list(range(7)), repeat={3: 2, 4: 2})  # frames 2, 3, 4 identical
    held = LearnedEstimator(checkpoint, device="cpu").estimate(still)
    steps = held.trajectory.relative_motions()
    np.testing.assert_allclose(steps[2], np.eye(4), atol=1e-12)
    np.testing.assert_allclose(steps[3], np.eye(4), atol=1e-12)
    assert [f["stationary"] for f in held.frames] == [False, False, False, True, True, False, False]
    assert held.info["stationary_frames"] == 2
    free = LearnedEstimator(checkpoint, device="cpu", hold_stationary=False).estimate(still)
    assert np.linalg.norm(free.trajectory.relative_motions()[2][:3, 3]) > 0.3
    assert not any(f["stationary"] for f in free.frames)


def test_cancellation_is_checked_every_batch(checkpoint, sequence):
    calls = []

    def should_cancel() -> bool:
        calls.append(1)
        return len(calls) > 1

    with pytest.raises(CancelledError):
        LearnedEstimator(checkpoint, device="cpu", batch_size=2).estimate(sequence, should_cancel=should_cancel)
    assert len(calls) == 2


def test_depth_output_when_asked(checkpoint, sequence):
    received = {}
    result = LearnedEstimator(checkpoint, device="cpu", with_depth=True,
                              depth_sink=lambda index, depth: received.setdefault(index, depth)).estimate(sequence)
    assert sorted(received) == list(range(7))
    assert all(d.shape == (H, W) and d.dtype == np.float32 and np.all(d > 0) for d in received.values())
    assert all(f["median_depth_m"] > 0 for f in result.frames)
    plain = LearnedEstimator(checkpoint, device="cpu").estimate(sequence)
    assert "median_depth_m" not in plain.frames[0]


def test_loaded_models_are_cached_until_the_file_changes(checkpoint, tmp_path):
    inference.clear_cache()
    copy = tmp_path / "copy.ckpt"
    copy.write_bytes(checkpoint.read_bytes())
    first, _ = load_cached(copy, torch.device("cpu"), ("pose",))
    again, _ = load_cached(copy, torch.device("cpu"), ("pose",))
    assert first is again
    assert first.depth_net is None and first.tape is None  # pose path only
    with_depth, _ = load_cached(copy, torch.device("cpu"), ("pose", "depth"))
    assert with_depth is not first and with_depth.depth_net is not None
    stat = copy.stat()
    copy.write_bytes(checkpoint.read_bytes())
    os.utime(copy, ns=(stat.st_atime_ns, stat.st_mtime_ns + 10**9))
    reloaded, _ = load_cached(copy, torch.device("cpu"), ("pose",))
    assert reloaded is not first


def test_missing_checkpoint_is_an_input_error_at_estimate_time(tmp_path, sequence):
    estimator = LearnedEstimator(tmp_path / "nope.ckpt", device="cpu")  # lazy: constructing does not load
    with pytest.raises(InputError, match="not found"):
        estimator.estimate(sequence)
