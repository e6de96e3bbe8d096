"""Pose distillation (``tgvo distil``): the four forms of a training pair, the mirrored flow against the IFG's
own flow of the mirrored pair, and a run from a checkpoint that fits the pose path to the pose hints and leaves
every other part as it was."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from model.checkpoint import load_framework, save_checkpoint
from model.errors import InputError
from model.geometry import matrix_to_pose_vector, se3_inverse
from model.geometry import pose_vector_to_matrix as pose_matrix
from model.mirror import mirrored_intrinsics
from model.networks.dis_flow import DISFlow
from model.networks.framework import VOFramework
from model.training.config import DataConfig, TrainConfig
from model.training.pose_distillation import (DistillationConfig, DistillationPairs, distil_checkpoint,
                                              distillation_pairs, monitor_errors)
from services.cli import build_app
from tests.stereo_scene import street_sequence
from tests.test_networks import tiny_model_config

H, W = 64, 192


@pytest.fixture(scope="module")
def street():
    """16 rendered frames at 1 m per frame, half KITTI size (the classical estimator's own test drive)."""
    return street_sequence(16, 620, 188, speed_m=1.0, seed=4)


def _tiny_checkpoint(path, ifg: str = "dis", seed: int = 0):
    config = TrainConfig(preset="test", model=tiny_model_config(H, W, ifg=ifg, tape=False),
                         data=DataConfig(batch_size=2))
    torch.manual_seed(seed)
    save_checkpoint(path, VOFramework(config.model, ("depth", "pose")), config, step=3)
    return path


def test_each_form_of_a_pair_carries_its_flow_intrinsics_and_motion():
    rng = np.random.default_rng(0)
    flows = torch.from_numpy(rng.normal(size=(2, 2, 2, 4, 6)).astype(np.float16))
    K = np.tile(np.array([[5.0, 0.0, 2.0], [0.0, 5.0, 1.5], [0.0, 0.0, 1.0]]), (2, 1, 1))
    T = pose_matrix(np.array([[0.001, 0.02, 0.003, 0.1, -0.01, 0.9], [0.0, -0.01, 0.0, 0.0, 0.0, 0.5]]))
    pairs = DistillationPairs(flows, K, T, T.copy())
    picks = np.array([0, 0, 1, 0])
    backward = np.array([False, True, False, True])
    mirrored = np.array([False, False, True, True])
    flow, K_out, T_out = pairs.samples(picks, backward, mirrored)
    assert flow.shape == (4, 2, 4, 6) and flow.dtype == torch.float32
    assert torch.equal(flow[0], flows[0, 0].float()) and torch.equal(flow[1], flows[0, 1].float())
    assert np.allclose(T_out[0].numpy(), T[0], atol=1e-7) and np.allclose(K_out[0].numpy(), K[0])
    assert np.allclose(T_out[1].numpy(), se3_inverse(T[0]), atol=1e-6)
    # mirrored: the flow flipped left to right with its horizontal part negated, cx' = W - 1 - cx, and the
    # motion seen in the mirror: yaw, roll and sideways motion change sign, pitch and forward motion do not
    assert torch.equal(flow[2, 0], -flows[1, 0, 0].float().flip(-1))
    assert torch.equal(flow[2, 1], flows[1, 0, 1].float().flip(-1))
    assert np.allclose(K_out[2].numpy(), mirrored_intrinsics(K[1], 6))
    signs = np.array([1.0, -1.0, -1.0, -1.0, 1.0, 1.0])
    assert np.allclose(matrix_to_pose_vector(T_out[2].double().numpy()), signs * matrix_to_pose_vector(T[1]),
                       atol=1e-6)
    mirrored_backward = matrix_to_pose_vector(se3_inverse(T_out[3].double().numpy()))
    assert np.allclose(mirrored_backward, signs * matrix_to_pose_vector(T[0]), atol=1e-6)
    assert torch.equal(flow[3, 0], -flows[0, 1, 0].float().flip(-1))


def test_the_mirrored_flow_is_the_ifgs_flow_of_the_mirrored_pair(street):
    """The premise of mirroring cached flows: DIS reads a flipped pair as the flipped flow, to a small
    fraction of the motion (measured: the median difference is about a twentieth of the median flow)."""
    frames = list(street)
    dis = DISFlow("medium", upsample=2, passes=2)

    def image(rgb: np.ndarray) -> torch.Tensor:
        small = torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1).float()[None] / 255.0
        return torch.nn.functional.interpolate(small, size=(96, 320), mode="area")

    a, b = image(frames[5].left), image(frames[6].left)
    flow = dis(a, b)[0]
    flow_of_mirrored = dis(a.flip(-1), b.flip(-1))[0]
    mirrored = flow.flip(-1).clone()
    mirrored[0] = -mirrored[0]
    difference = (mirrored - flow_of_mirrored).norm(dim=0).median()
    assert float(flow.norm(dim=0).median()) > 1.0
    assert float(difference) < 0.1 * float(flow.norm(dim=0).median()), float(difference)


def test_distillation_fits_the_pose_path_to_the_hints_and_keeps_the_rest(street, tmp_path):
    start = _tiny_checkpoint(tmp_path / "start.ckpt")
    cache = tmp_path / "cache"
    config = DistillationConfig(steps=80, batch_size=8, lr=1e-3, halvings=0, log_every=20, seed=3)
    result = distil_checkpoint(start, [street], tmp_path / "run", config, [street], cache_dir=cache)

    before, train_config, _ = load_framework(start, ("depth", "pose"))
    after, after_config, payload = load_framework(result.last, ("depth", "pose"))
    assert after_config == train_config
    assert payload["info"]["distillation"] == config.model_dump(mode="json")
    assert payload["info"]["sequences"] == [street.name]
    pairs = distillation_pairs(before.pose_net.ifg, [street], H, W, cache)
    assert len(pairs) == street.length - 1
    error_before = monitor_errors(before, pairs, config.rotation_m_per_rad)
    error_after = monitor_errors(after, pairs, config.rotation_m_per_rad)
    assert error_after["monitor_pose_hints"] < 0.3 * error_before["monitor_pose_hints"], (error_before, error_after)
    step_m = np.linalg.norm(pairs.T_hint[:, :3, 3], axis=1).mean()
    assert error_after["monitor_hint_translation_m"] < 0.25 * step_m, (step_m, error_after)

    states = before.state_dict(), after.state_dict()
    changed = {key for key in states[0] if not torch.equal(states[0][key], states[1][key])}
    assert changed and all(key.startswith(("pose_net.encoder.", "pose_net.pose_estimator.")) for key in changed)
    assert any(key.startswith("pose_net.encoder.") for key in changed)
    assert not any(key.startswith(("depth_net.", "pose_net.ffg.")) for key in changed)

    rows = [json.loads(line) for line in result.log.read_text().splitlines()]
    assert [row["step"] for row in rows] == [0, 20, 40, 60, 80]
    assert rows[0]["monitor_pose_hints"] == pytest.approx(error_before["monitor_pose_hints"], rel=1e-5)
    assert rows[-1]["monitor_pose_hints"] == pytest.approx(error_after["monitor_pose_hints"], rel=1e-5)
    assert np.isfinite(rows[-1]["monitor_truth_rotation_deg"])
    average, _, _ = load_framework(result.average, ("depth", "pose"))
    assert monitor_errors(average, pairs, config.rotation_m_per_rad)["monitor_pose_hints"] \
        < error_before["monitor_pose_hints"]
    (flows_file,) = cache.glob("*-flows-v*.npy")
    assert np.load(flows_file).shape == (street.length - 1, 2, 2, H, W)

    # a second distillation from the first one's weights keeps the chain: the framework's steps and the
    # first distillation's settings
    more = DistillationConfig(steps=4, batch_size=4, lr=5e-4, halvings=0, log_every=4, seed=4)
    again = distil_checkpoint(result.average, [street], tmp_path / "again", more, cache_dir=cache)
    _, _, chained = load_framework(again.average, ("pose",))
    assert chained["step"] == 4 and chained["info"]["distillation"] == more.model_dump(mode="json")
    assert chained["info"]["start_step"] == payload["info"]["start_step"] == 3  # _tiny_checkpoint's step
    assert chained["info"]["earlier_distillations"] == [config.model_dump(mode="json")]


def test_distillation_needs_the_dis_ifg(street, tmp_path):
    start = _tiny_checkpoint(tmp_path / "pwc.ckpt", ifg="pwc")
    with pytest.raises(InputError, match="needs the DIS IFG"):
        distil_checkpoint(start, [street], tmp_path / "run", DistillationConfig(steps=1))


def test_distil_cli_runs_and_refuses_bad_options(street, tmp_path):
    from model.data.folder import write_folder_sequence

    data = write_folder_sequence(street, tmp_path / "street")
    start = _tiny_checkpoint(tmp_path / "start.ckpt")
    out = tmp_path / "run"
    runner = CliRunner()
    result = runner.invoke(build_app(), ["distil", "--checkpoint", str(start), "--data", str(data), "--out", str(out),
                                         "--steps", "4", "--batch-size", "4", "--rotation-weight", "30", "-q"])
    assert result.exit_code == 0, result.output
    printed = json.loads(result.output)
    assert printed["last_row"]["step"] == 4 and (out / "average.ckpt").is_file()
    assert DistillationConfig.model_validate_json((out / "distil_config.json").read_text()).rotation_m_per_rad == 30
    refused = runner.invoke(build_app(), ["distil", "--checkpoint", str(start), "--data", str(data),
                                          "--out", str(out), "--rotation-weight", "0", "-q"])
    assert refused.exit_code == 2 and "rotation_m_per_rad" in refused.output, refused.output
    missing = runner.invoke(build_app(), ["distil", "--checkpoint", str(tmp_path / "none.ckpt"), "--data", str(data),
                                          "--out", str(out), "-q"])
    assert missing.exit_code == 2 and "none.ckpt" in missing.output, missing.output
