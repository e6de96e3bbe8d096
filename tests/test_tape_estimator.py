"""TapeEstimator: TAPE's own poses over consecutive windows, each pair predicted exactly once."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from model.checkpoint import save_checkpoint
from model.errors import InputError
from model.networks.framework import VOFramework, flow_scale_px
from model.networks.tape import make_df_groups
from model.sequence import StereoSequence
from model.stop_metrics import ground_truth_stops
from model.synthetic import make_sequence
from model.tape_estimator import TapeEstimator
from model.training.config import DataConfig, TrainConfig
from model.training.data import resize_rgb
from tests import plane_scene as ps
from tests.test_networks import tiny_model_config

H, W = 64, 160
WINDOW = 3


def _saved_model(directory, **model_update) -> tuple:
    """A tiny framework (with ``model_update`` applied to its config) saved to ``directory/model.ckpt``."""
    torch.manual_seed(5)
    config = TrainConfig(preset="test", model=tiny_model_config(H, W, **model_update), data=DataConfig(window=WINDOW))
    net = VOFramework(config.model)
    net.tape.out.bias.data = torch.tensor([0.01, -0.02, 0.015, 0.05, -0.02, 0.4])  # visible, non-zero motions
    path = directory / "model.ckpt"
    save_checkpoint(path, net, config)
    return path, net.eval()


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    return _saved_model(tmp_path_factory.mktemp("tape"))


def _first(seq: StereoSequence, n: int) -> StereoSequence:
    frames = list(seq)[:n]
    return StereoSequence(seq.calibration, lambda: iter(frames), n, None, f"first{n}")


@torch.no_grad()
def _direct_window(net: VOFramework, frames, K: torch.Tensor) -> np.ndarray:
    """TAPE's poses ``(n-1,6)`` for one window, computed here independently of the estimator."""
    x = torch.stack([torch.from_numpy(resize_rgb(f.left, W, H).copy()).permute(2, 0, 1).float() / 255.0
                     for f in frames])
    disparity = net.depth_net(x)[0][:, :1]
    out = net.pose_net(x[:-1], x[1:], K.expand(len(frames) - 1, 3, 3), need_flow=True)
    groups = make_df_groups(disparity[None], out.flows[0][None], net.config.depth.max_disp,
                            flow_scale_px(net.config))
    pair_poses = out.pose[None] if net.tape.refines_pair_poses else None
    return net.tape(groups, K.reshape(1, 3, 3), pair_poses)[0].numpy()


@pytest.mark.parametrize("n", [2, 3, 4, 5, 6, 8])
def test_every_pair_is_predicted_once_by_the_window_that_covers_it(checkpoint, n):
    _check_every_pair_once(*checkpoint, n)


def test_a_tape_that_reads_coordinates_gets_the_sequences_k(tmp_path):
    tape_net = tiny_model_config(H, W).tape_net.model_copy(update={"coordinate_channels": True, "pool_grid": (1, 3)})
    path, net = _saved_model(tmp_path, tape_net=tape_net)
    assert net.tape.coordinate_channels
    _check_every_pair_once(path, net, 5)


def test_a_tape_that_refines_the_pair_poses_reads_f2fpes(tmp_path):
    tape_net = tiny_model_config(H, W).tape_net.model_copy(update={"refines_pair_poses": True})
    path, net = _saved_model(tmp_path, tape_net=tape_net)
    assert net.tape.refines_pair_poses
    _check_every_pair_once(path, net, 5)


def _check_every_pair_once(path, net: VOFramework, n: int) -> None:
    """The estimator's raw poses over the first ``n`` frames are the covering windows' direct predictions."""
    seq = _first(ps.sequence(frames=8, width=200, height=80), n)
    result = TapeEstimator(path, device="cpu", hold_stationary=False).estimate(seq)
    assert len(result.trajectory) == n
    raw = np.array([f["raw_pose"] for f in result.frames[1:]])
    assert raw.shape == (n - 1, 6)
    frames = list(seq)
    K = torch.tensor(seq.calibration.scaled_to(W, H).K, dtype=torch.float32)
    expected = []
    start = 0
    while start + WINDOW <= n:  # full windows share their first frame with the previous window's last
        expected.extend(_direct_window(net, frames[start:start + WINDOW], K))
        start += WINDOW - 1
    remaining = n - 1 - len(expected)
    if remaining:  # the rest comes from the window that ends at the last frame (or all frames)
        expected.extend(_direct_window(net, frames[-WINDOW:] if n >= WINDOW else frames, K)[-remaining:])
    np.testing.assert_allclose(raw, np.array(expected), atol=1e-5)
    # the integrated trajectory is the product of the predicted steps
    from model.geometry import pose_vector_to_matrix

    T = np.eye(4)
    for vector in raw:
        T = T @ pose_vector_to_matrix(vector)
    np.testing.assert_allclose(result.trajectory.T_world_cam[-1], T, atol=1e-9)


def test_a_checkpoint_without_tape_is_refused_by_name(tmp_path):
    config = TrainConfig(preset="test", model=tiny_model_config(H, W, tape=False))
    path = tmp_path / "no_tape.ckpt"
    save_checkpoint(path, VOFramework(config.model), config)
    with pytest.raises(InputError, match="without TAPE"):
        TapeEstimator(path, device="cpu").estimate(ps.sequence(frames=3, width=200, height=80))


def test_stationary_frames_are_held(checkpoint):
    path, _ = checkpoint
    still = ps.sequence(frames=1, width=200, height=80)
    frame = next(iter(still))
    from model.sequence import StereoFrame

    frames = [StereoFrame(i, i / 10.0, frame.left.copy(), frame.right.copy()) for i in range(5)]
    seq = StereoSequence(still.calibration, lambda: iter(frames), 5, None, "still")
    result = TapeEstimator(path, device="cpu").estimate(seq)
    assert all(f["stationary"] for f in result.frames[1:])
    np.testing.assert_allclose(result.trajectory.T_world_cam[-1], np.eye(4))


def test_a_lone_moving_verdict_inside_a_stop_is_held(checkpoint):
    """Cloud shadows over a waiting car (the malaga-like preset) make a lone "moving" verdict now and then;
    TAPE's estimator reads it with its neighbours, as the F2FPE one does
    (model.stationary.settle_with_neighbours)."""
    path, _ = checkpoint
    drive = make_sequence("malaga-like", 90, seed=21, size=(192, 256), stops="1:7")
    ((first, last),) = ground_truth_stops(drive.ground_truth.T_world_cam)
    result = TapeEstimator(path, device="cpu").estimate(drive)
    lone = [i for i, f in enumerate(result.frames) if f.get("lone_moving")]
    assert len(lone) >= 3 and result.info["lone_moving_frames"] == len(lone)
    assert all(first < i <= last for i in lone)
    assert all(result.frames[i]["image_motion"] == "moving" and result.frames[i]["stationary"]
               and result.frames[i]["translation_m"] == 0.0 for i in lone)
    # the untrained TAPE reads every pair as 0.4 m forward: only the held frames keep the pose
    positions = result.trajectory.T_world_cam[:, :3, 3]
    assert np.linalg.norm(positions[last] - positions[first + 10]) < 1e-3


def test_a_slow_step_between_moves_is_integrated(checkpoint):
    """The first step after pulling away reads "rotating" between two "moving" ones; TAPE's estimator keeps its
    translation, as the F2FPE one does (model.stationary.settle_slow_step)."""
    path, _ = checkpoint
    drive = make_sequence("kitti-like", 90, seed=22, size=(188, 620), stops="5.5:2")
    true_steps = np.r_[0.0, np.linalg.norm(drive.ground_truth.relative_motions()[:, :3, 3], axis=1)]
    result = TapeEstimator(path, device="cpu").estimate(drive)
    slow = [i for i, f in enumerate(result.frames) if f.get("slow_step")]
    assert slow and result.info["slow_step_frames"] == len(slow)
    assert all(result.frames[i]["image_motion"] == "rotating" and result.frames[i]["translation_m"] > 0.0
               and true_steps[i] > 0.005 for i in slow), (slow, true_steps[slow])
