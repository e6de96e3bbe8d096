"""Training: configs and presets, the staged schedule, data windows, the trainer (logs, checkpoints, resume),
``tgvo train``, and a short run on a synthetic drive whose losses fall and whose pose error drops."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from model.camera import StereoCalibration
from model.checkpoint import read_checkpoint
from model.errors import InputError
from model.geometry import make_transform, matrix_to_pose_vector
from model.inference import LearnedEstimator
from model.losses import masked_mean, photometric_error
from model.networks.framework import VOFramework
from model.synthetic import make_sequence
from model.training.config import DataConfig, IFGConfig, ModelConfig, OptimConfig, TrainConfig, preset
from model.training.data import FrameStore, WindowSampler, mirror_window, open_training_sequences, shift_window
from model.training.schedule import StagedSchedule
from model.training.trainer import AVERAGE_NAME, CHECKPOINT_NAME, CONFIG_NAME, LOG_NAME, Trainer, clip_gradients
from model.warping import warp_by_disparity, warp_by_pose
from services.cli import build_app
from tests import plane_scene as ps
from tests.test_networks import tiny_model_config


def _log(path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def tiny_train_config(steps: int, h: int = 64, w: int = 160, **update) -> TrainConfig:
    fields = dict(preset="test", model=tiny_model_config(h, w), steps=steps, depth_fraction=0.3, log_every=1,
                  checkpoint_every=1000, data=DataConfig(batch_size=2))
    return TrainConfig(**{**fields, **update})


# ------------------------------------------------------------------------------------------ config, schedule


def test_presets_validate_and_round_trip_through_json():
    for name in ("paper", "cpu"):
        cfg = preset(name)
        assert TrainConfig.from_json(cfg.to_json()) == cfg
    assert preset("cpu").model.ifg.kind == "dis"
    with pytest.raises(InputError, match="unknown training preset"):
        preset("gpu-huge")
    with pytest.raises(ValueError, match="TAPE reads flow"):
        ModelConfig(ablation="baseline", tape=True)
    with pytest.raises(ValueError, match="multiples of 32"):
        ModelConfig(height=100, width=320)
    with pytest.raises(ValueError, match="extra"):
        TrainConfig.model_validate({"steps": 3, "stpes": 4})


def test_configs_saved_before_dis_upsampling_keep_plain_dis():
    """A checkpoint config written before ``dis_upsample`` / ``dis_passes`` existed builds the IFG it was trained
    with."""
    from model.networks.framework import build_ifg

    saved = json.loads(preset("cpu").to_json())
    del saved["model"]["ifg"]["dis_upsample"]
    del saved["model"]["ifg"]["dis_passes"]
    saved["model"]["ifg"]["dis_preset"] = "fast"
    old = TrainConfig.from_json(json.dumps(saved))
    ifg = build_ifg(old.model)
    assert (ifg.preset, ifg.upsample, ifg.passes) == ("fast", 1, 1)
    new = build_ifg(preset("cpu").model)
    assert (new.preset, new.upsample) == ("medium", 2)
    with pytest.raises(ValueError, match="dis_upsample"):
        IFGConfig(dis_upsample=0)
    with pytest.raises(ValueError, match="dis_passes"):
        IFGConfig(dis_passes=0)


def test_pose_consistency_weight_follows_the_paper():
    loss = preset("paper").loss
    assert (loss.smoothness, loss.left_right, loss.regularisation, loss.alpha) == (0.1, 0.4, 0.02, 0.85)
    assert loss.pose_consistency_weight("f2fpe") == 1.0
    assert loss.pose_consistency_weight("baseline+ifg") == 1.0
    assert loss.pose_consistency_weight("baseline+ffg") == 10.0
    assert loss.model_copy(update={"pose_consistency": 0.5}).pose_consistency_weight("f2fpe") == 0.5


def test_staged_schedule_halves_every_fifth_of_a_stage():
    s = StagedSchedule.from_fraction(1000, 0.2, 2e-4)
    assert s.depth_steps == 200
    assert (s.stage(0), s.stage(199), s.stage(200), s.stage(999)) == ("depth", "depth", "full", "full")
    assert s.learning_rate(0) == 2e-4 and s.learning_rate(39) == 2e-4 and s.learning_rate(40) == 1e-4
    assert s.learning_rate(199) == 2e-4 / 16
    assert s.learning_rate(200) == 2e-4 and s.learning_rate(359) == 2e-4 and s.learning_rate(360) == 1e-4
    assert s.learning_rate(999) == 2e-4 / 16
    assert StagedSchedule.from_fraction(10, 0.0, 1e-3).stage(0) == "full"
    ramp = StagedSchedule.from_fraction(100, 0.2, 1e-3, pc_warmup_fraction=0.25)  # 20 ramp steps from step 20
    factors = [ramp.pose_consistency_factor(k) for k in (0, 19, 20, 29, 39, 40, 99)]
    assert factors == [0.0, 0.0, 0.05, 0.5, 1.0, 1.0, 1.0]
    depth_only = StagedSchedule.from_fraction(100, 1.0, 1e-3)
    assert depth_only.depth_steps == 100 and {depth_only.stage(k) for k in range(100)} == {"depth"}
    assert depth_only.learning_rate(19) == 1e-3 and depth_only.learning_rate(20) == 5e-4
    assert StagedSchedule.from_fraction(100, 0.999, 1e-3).depth_steps == 99  # below 1: a full step is left


# ------------------------------------------------------------------------------------------ data


def test_frame_store_resizes_caches_and_carries_ground_truth(tmp_path):
    seq = ps.sequence(frames=5, width=200, height=80)
    store = FrameStore.from_sequence(seq, 64, 160, cache_dir=tmp_path)
    assert store.frames.shape == (5, 2, 64, 160, 3) and store.frames.dtype == np.uint8
    assert store.calibration == seq.calibration.scaled_to(160, 64)
    np.testing.assert_allclose(store.T_gt, seq.ground_truth.relative_motions())
    assert len(list(tmp_path.glob("*.u8"))) == 1
    reads = []
    again = FrameStore.from_sequence(seq, 64, 160, cache_dir=tmp_path, on_frame=lambda: reads.append(1))
    assert reads == []  # served from the memory-mapped cache
    np.testing.assert_array_equal(np.asarray(again.frames), np.asarray(store.frames))


def test_frame_store_caches_drives_of_one_name_length_and_rig_apart(tmp_path):
    """Every KITTI-format folder's sequence 00 of one rig has the same name, length and calibration."""
    slow = ps.sequence(frames=4, width=160, height=64, step_m=0.3, name="kitti-00")
    fast = ps.sequence(frames=4, width=160, height=64, step_m=0.6, name="kitti-00")
    first = FrameStore.from_sequence(slow, 64, 160, cache_dir=tmp_path)
    second = FrameStore.from_sequence(fast, 64, 160, cache_dir=tmp_path)
    assert len(list(tmp_path.glob("*.u8"))) == 2
    assert not np.array_equal(np.asarray(first.frames[-1]), np.asarray(second.frames[-1]))
    np.testing.assert_array_equal(np.asarray(second.frames),
                                  np.asarray(FrameStore.from_sequence(fast, 64, 160).frames))


def test_window_sampler_batches_and_augments_all_images_of_a_window_alike():
    store = FrameStore.from_sequence(ps.sequence(frames=6, width=160, height=64), 64, 160)
    sampler = WindowSampler([store], DataConfig(window=3, augment_prob=1.0), seed=1)
    batch = sampler.sample(4)
    assert batch.left.shape == (4, 3, 3, 64, 160) and batch.right.shape == batch.left.shape
    assert batch.K.shape == (4, 3, 3) and batch.T_gt.shape == (4, 2, 4, 4)
    assert float(batch.left.min()) >= 0 and float(batch.left.max()) <= 1
    plain = WindowSampler([store], DataConfig(window=3, augment_prob=0.0), seed=1).sample(4)
    ratio = (batch.left + 1e-3) / (plain.left + 1e-3)
    assert not torch.allclose(batch.left, plain.left)
    # the same draw for left and right images of a window: a stereo pair stays photometrically consistent
    mean_ratio_left = ratio.mean(dim=(1, 3, 4))
    mean_ratio_right = ((batch.right + 1e-3) / (plain.right + 1e-3)).mean(dim=(1, 3, 4))
    torch.testing.assert_close(mean_ratio_left, mean_ratio_right, atol=0.05, rtol=0.05)
    with pytest.raises(InputError, match="too short"):
        WindowSampler([store], DataConfig(window=7))


def test_a_mirrored_window_is_the_mirror_world_seen_through_the_same_rig():
    """Flipped and swapped images, ``cx' = W-1-cx`` and ``M T M``: the pose and stereo warps of the mirrored
    window reconstruct its images (with the true depth), and the unmirrored pose does not."""
    calib = StereoCalibration(fx=128.0, fy=128.0, cx=70.0, cy=47.5, baseline_m=0.5, width=160, height=96)
    T_0_1 = ps.pose(ry=0.03, tz=0.6, tx=0.1)
    T_left_right = make_transform(np.eye(3), [calib.baseline_m, 0.0, 0.0])
    views = [[ps.render(T, calib) for T in (T_world, T_world @ T_left_right)] for T_world in (np.eye(4), T_0_1)]
    frames = np.array([[(rgb * 255 + 0.5).astype(np.uint8) for rgb, _ in frame] for frame in views])
    mirrored, K_m, T_m = mirror_window(frames, calib.K, T_0_1[None])
    np.testing.assert_array_equal(mirrored[1, 0], frames[1, 1, :, ::-1])  # new left = flipped right
    assert K_m[0, 2] == 159 - 70.0 and K_m[1, 2] == calib.cy
    rx, ry, rz, tx, ty, tz = matrix_to_pose_vector(T_m[0])
    assert ry == pytest.approx(-0.03) and tx == pytest.approx(-0.1) and tz == pytest.approx(0.6)
    image = (lambda a: torch.from_numpy(np.ascontiguousarray(a)).permute(2, 0, 1)[None].float() / 255.0)
    depth_new_left_1 = torch.from_numpy(views[1][1][1][:, ::-1].copy())[None, None].float()

    def pose_error(T: np.ndarray, K: np.ndarray) -> float:
        synthesised, valid = warp_by_pose(image(mirrored[0, 0]), depth_new_left_1, torch.from_numpy(T).float()[None],
                                          torch.from_numpy(K).float()[None])
        return float(masked_mean(photometric_error(synthesised, image(mirrored[1, 0])), valid))

    assert pose_error(T_m[0], K_m) < 5e-3 < pose_error(T_0_1, calib.K)
    disparity_px = calib.fx * calib.baseline_m / depth_new_left_1
    left_hat, valid = warp_by_disparity(image(mirrored[1, 1]), -disparity_px)
    assert float(masked_mean(photometric_error(left_hat, image(mirrored[1, 0])), valid)) < 5e-3


def test_the_sampler_mirrors_windows_with_mirror_prob():
    store = FrameStore.from_sequence(ps.sequence(frames=6, width=160, height=64), 64, 160)
    plain = WindowSampler([store], DataConfig(window=3, augment_prob=0.0), seed=3).sample(4)
    mirrored = WindowSampler([store], DataConfig(window=3, augment_prob=0.0, mirror_prob=1.0), seed=3).sample(4)
    torch.testing.assert_close(mirrored.left, plain.right.flip(-1))
    torch.testing.assert_close(mirrored.right, plain.left.flip(-1))
    torch.testing.assert_close(mirrored.K[:, 0, 2], 159 - plain.K[:, 0, 2])
    torch.testing.assert_close(mirrored.T_gt[..., 0, 2], -plain.T_gt[..., 0, 2])  # the turn changes side
    assert bool((plain.T_gt[..., 0, 2] > 0).all())
    half = WindowSampler([store], DataConfig(window=3, augment_prob=0.0, mirror_prob=0.5), seed=3).sample(64)
    assert 0.25 < float((half.T_gt[:, 0, 0, 2] < 0).float().mean()) < 0.75


def test_shift_window_moves_the_images_hints_and_principal_point_alike():
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 255, (3, 2, 4, 12, 3), dtype=np.uint8)
    hints = rng.uniform(0.01, 0.1, (3, 2, 4, 12)).astype(np.float16)
    K = np.array([[10.0, 0.0, 5.2], [0.0, 10.0, 2.0], [0.0, 0.0, 1.0]])
    for shift in (3, -2):
        moved, K_moved, moved_hints = shift_window(frames, K, hints, shift)
        kept = slice(max(shift, 0), 12 + min(shift, 0))  # the columns that hold shifted content
        source = slice(max(-shift, 0), 12 - max(shift, 0))
        np.testing.assert_array_equal(moved[:, :, :, kept], frames[:, :, :, source])
        np.testing.assert_array_equal(moved_hints[..., kept], hints[..., source])
        band = slice(0, shift) if shift > 0 else slice(12 + shift, 12)
        assert np.isnan(moved_hints[..., band]).all()
        edge = frames[:, :, :, :1] if shift > 0 else frames[:, :, :, -1:]
        np.testing.assert_array_equal(moved[:, :, :, band], np.broadcast_to(edge, moved[:, :, :, band].shape))
        assert K_moved[0, 2] == pytest.approx(5.2 + shift) and K[0, 2] == 5.2
    assert shift_window(frames, K, None, 0)[0] is frames
    with pytest.raises(ValueError, match="leaves nothing"):
        shift_window(frames, K, None, 12)


def test_the_sampler_can_keep_the_rigs_cx_in_mirrored_windows_and_shift_every_window():
    store = FrameStore.from_sequence(ps.sequence(frames=6, width=160, height=64), 64, 160)
    store = dataclasses.replace(store, calibration=dataclasses.replace(store.calibration, cx=75.2))
    config = DataConfig(window=3, augment_prob=0.0, mirror_prob=1.0)
    mirrored = WindowSampler([store], config, seed=3).sample(4)
    kept = WindowSampler([store], config.model_copy(update={"mirror_keeps_cx": True}), seed=3).sample(4)
    torch.testing.assert_close(mirrored.K[:, 0, 2], torch.full((4,), 159 - 75.2))
    shift = round(2 * 75.2 - 159)  # -9: the mirrored content moves 9 px to the left
    torch.testing.assert_close(kept.K[:, 0, 2], torch.full((4,), 159 - 75.2 + shift))
    assert float((kept.K[:, 0, 2] - 75.2).abs().max()) <= 0.5
    torch.testing.assert_close(kept.left[..., :160 + shift], mirrored.left[..., -shift:])
    torch.testing.assert_close(kept.T_gt, mirrored.T_gt)  # the motion is the mirrored world's either way
    shifted = WindowSampler([store], DataConfig(window=3, augment_prob=0.0, shift_px=4), seed=3).sample(64)
    offsets = (shifted.K[:, 0, 2] - 75.2).round()
    assert float(offsets.abs().max()) <= 4 and len(set(offsets.tolist())) > 4


def test_the_sampler_mirrors_windows_of_sequences_without_ground_truth():
    """Fine-tuning data (an upload) usually has no poses: mirroring must not need them."""
    store = FrameStore.from_sequence(ps.sequence(frames=6, width=160, height=64), 64, 160)
    store = dataclasses.replace(store, T_gt=None)
    plain = WindowSampler([store], DataConfig(window=3, augment_prob=0.0), seed=3).sample(4)
    mirrored = WindowSampler([store], DataConfig(window=3, augment_prob=0.0, mirror_prob=1.0), seed=3).sample(4)
    assert plain.T_gt is None and mirrored.T_gt is None
    torch.testing.assert_close(mirrored.left, plain.right.flip(-1))


def test_synthetic_specs_open_through_make_sequence():
    (seq,) = open_training_sequences(["synthetic:kitti-like:frames=3:seed=2:size=64x160"])
    assert seq.length == 3 and (seq.calibration.width, seq.calibration.height) == (160, 64)
    with pytest.raises(InputError, match="bad synthetic spec"):
        open_training_sequences(["synthetic:kitti-like:frame=3"])


# ------------------------------------------------------------------------------------------ trainer


def test_trainer_logs_checkpoints_and_resumes(tmp_path):
    seq = ps.sequence(frames=5, width=160, height=64)
    cfg = tiny_train_config(steps=3, checkpoint_every=2)
    out = tmp_path / "run"
    result = Trainer(cfg, [seq], out, device="cpu").run()
    assert (out / CONFIG_NAME).is_file() and result.checkpoint == out / CHECKPOINT_NAME
    assert TrainConfig.from_json((out / CONFIG_NAME).read_text()) == cfg
    log = _log(out / LOG_NAME)
    assert [r["step"] for r in log] == [1, 2, 3] and log[0]["stage"] == "depth" and log[-1]["stage"] == "full"
    assert {"total", "stereo", "pose", "flow", "pose_consistency", "tape_pose", "lr",
            "translation_error_m", "rotation_error_deg"} <= set(log[-1])
    # each network's gradient norm before clipping; in stage depth only DepthNet has a gradient
    assert all(log[-1][f"grad_norm_{name}"] > 0.0 for name in ("depth_net", "pose_net", "tape"))
    assert log[0]["grad_norm_depth_net"] > 0.0 and "grad_norm_pose_net" not in log[0]
    payload = read_checkpoint(result.checkpoint)
    assert payload["step"] == 3 and payload["optimizer"]["state"] and payload["rng"]["numpy_sampler"]
    # resuming continues the step count, the log and the optimiser state
    resumed = Trainer(preset("cpu"), [seq], out, device="cpu").run(resume=result.checkpoint, steps=5)
    assert resumed.steps == 5 and read_checkpoint(resumed.checkpoint)["step"] == 5
    assert [r["step"] for r in _log(out / LOG_NAME)] == [1, 2, 3, 4, 5]
    assert TrainConfig.from_json((out / CONFIG_NAME).read_text()).preset == "test"  # the checkpoint's config


def test_resume_reproduces_an_uninterrupted_run(tmp_path):
    seq = ps.sequence(frames=5, width=160, height=64)
    cfg = tiny_train_config(steps=4, depth_fraction=0.0)
    full = Trainer(cfg, [seq], tmp_path / "full", device="cpu").run()
    Trainer(cfg, [seq], tmp_path / "split", device="cpu").run(steps=2)
    split = Trainer(cfg, [seq], tmp_path / "split", device="cpu").run(resume=tmp_path / "split" / CHECKPOINT_NAME,
                                                                     steps=4)
    a, b = read_checkpoint(full.checkpoint)["state_dict"], read_checkpoint(split.checkpoint)["state_dict"]
    for key in a:
        torch.testing.assert_close(a[key], b[key], atol=1e-5, rtol=1e-4, msg=key)


def test_the_weight_average_is_saved_beside_the_iterate_and_survives_a_resume(tmp_path):
    from model.checkpoint import export_checkpoint, load_framework

    seq = ps.sequence(frames=5, width=160, height=64)
    cfg = tiny_train_config(steps=4, depth_fraction=0.0, weight_average=0.9)
    full = Trainer(cfg, [seq], tmp_path / "full", device="cpu").run()
    average = read_checkpoint(tmp_path / "full" / AVERAGE_NAME)
    last = read_checkpoint(full.checkpoint)
    assert average["step"] == 4 and average["optimizer"] is None and average["info"]["weight_average_updates"] == 4
    assert last["weight_average"]["updates"] == 4
    key = "pose_net.pose_estimator.translation.4.weight"
    assert not torch.allclose(average["state_dict"][key], last["state_dict"][key])  # an average, not the iterate
    # a run stopped after 2 steps and resumed ends with the same average as the uninterrupted one
    Trainer(cfg, [seq], tmp_path / "split", device="cpu").run(steps=2)
    Trainer(cfg, [seq], tmp_path / "split", device="cpu").run(resume=tmp_path / "split" / CHECKPOINT_NAME, steps=4)
    resumed = read_checkpoint(tmp_path / "split" / AVERAGE_NAME)["state_dict"]
    for name in average["state_dict"]:
        torch.testing.assert_close(average["state_dict"][name], resumed[name], atol=1e-5, rtol=1e-4, msg=name)
    # the exported copy of the iterate carries no averaging state; the average itself exports like any run
    export_checkpoint(full.checkpoint, tmp_path / "last.ckpt")
    assert "weight_average" not in read_checkpoint(tmp_path / "last.ckpt")
    export_checkpoint(tmp_path / "full" / AVERAGE_NAME, tmp_path / "average.ckpt")
    loaded, _, _ = load_framework(tmp_path / "average.ckpt", ("pose",))  # strict: every weight is there
    torch.testing.assert_close(loaded.state_dict()[key], average["state_dict"][key])
    # a config that asks for an average cannot resume a checkpoint written without one
    Trainer(tiny_train_config(steps=2, depth_fraction=0.0), [seq], tmp_path / "plain", device="cpu").run()
    plain = read_checkpoint(tmp_path / "plain" / CHECKPOINT_NAME)
    plain["config"]["weight_average"] = 0.9
    torch.save(plain, tmp_path / "plain" / "asks.ckpt")
    with pytest.raises(InputError, match="weight average"):
        Trainer(cfg, [seq], tmp_path / "plain", device="cpu").run(resume=tmp_path / "plain" / "asks.ckpt")


def test_gradients_are_clipped_together_or_per_network():
    net = VOFramework(tiny_model_config(64, 160))
    names = ("depth_net", "pose_net", "tape")
    assert {name for name, _ in net.named_children()} == set(names)
    before = dict(zip(names, (1.0, 30.0, 40.0)))

    def set_gradients() -> None:  # each network's gradient has the norm in ``before``
        for name, norm in before.items():
            params = list(getattr(net, name).parameters())
            for p in params:
                p.grad = torch.full_like(p, norm / sum(q.numel() for q in params) ** 0.5)

    def norms_now() -> list[float]:
        return [float(torch.linalg.vector_norm(torch.cat([p.grad.flatten() for p in getattr(net, name).parameters()])))
                for name in names]

    params = list(net.parameters())
    set_gradients()
    assert clip_gradients(net, params, 10.0, per_network=False) == pytest.approx(before, rel=1e-3)
    scale = 10.0 / (1 + 30**2 + 40**2) ** 0.5  # together, all three shrink by the same factor
    assert norms_now() == pytest.approx([scale, 30 * scale, 40 * scale], rel=1e-3)
    set_gradients()
    assert clip_gradients(net, params, 10.0, per_network=True) == pytest.approx(before, rel=1e-3)
    # each network is capped on its own: DepthNet's small gradient is left as it was
    assert norms_now() == pytest.approx([1.0, 10.0, 10.0], rel=1e-3)
    # only the parameters being trained are clipped, and a network with none of them is left out
    set_gradients()
    assert clip_gradients(net, list(net.pose_net.parameters()), 10.0, per_network=True) == pytest.approx(
        {"pose_net": 30.0}, rel=1e-3)
    assert norms_now()[1:] == pytest.approx([10.0, 40.0], rel=1e-3)


def test_train_cli_on_a_folder_sequence(tmp_path):
    from model.data.folder import write_folder_sequence

    data = write_folder_sequence(ps.sequence(frames=4, width=160, height=64), tmp_path / "plane")
    out = tmp_path / "run"
    runner = CliRunner()
    result = runner.invoke(build_app(), ["train", "--config", "cpu", "--data", str(data), "--steps", "1",
                                         "--out", str(out), "--seed", "3", "--ablation", "baseline+ifg",
                                         "--l-rigid", "0.3", "--rigid-max-px", "12", "--pose-all-pixels",
                                         "--size", "64x160", "--dis-passes", "1", "--far-disparity-px", "0",
                                         "--clip-per-network", "--tape-coordinates", "--tape-pool-grid", "1x3",
                                         "--tape-refines-pairs", "-q"])
    assert result.exit_code == 0, result.output
    assert (out / "last.ckpt").is_file() and (out / "config.json").is_file()
    config = TrainConfig.from_json((out / "config.json").read_text())
    assert (config.preset, config.seed, config.model.ablation, config.steps) == ("cpu", 3, "baseline+ifg", 1)
    # the options turn the cpu preset's in-view masking, far field and second DIS pass off
    assert (config.loss.rigid_flow, config.loss.rigid_flow_max_px, config.loss.pose_in_view_only) == (0.3, 12.0, False)
    assert (config.model.height, config.model.width, config.model.ifg.dis_passes) == (64, 160, 1)
    assert config.loss.far_disparity_px is None and preset("cpu").loss.far_disparity_px == 1.5
    assert config.optim.grad_clip_per_network and not preset("cpu").optim.grad_clip_per_network
    paper_tape = preset("cpu").model.tape_net
    assert (config.model.tape_net.coordinate_channels, config.model.tape_net.pool_grid) == (True, (1, 3))
    assert (paper_tape.coordinate_channels, paper_tape.pool_grid) == (False, (1, 1))
    assert config.model.tape_net.refines_pair_poses and not paper_tape.refines_pair_poses
    for grid in ("1x0", "3", "ax3"):
        bad_grid = runner.invoke(build_app(), ["train", "--config", "cpu", "--data", str(data), "--tape-pool-grid",
                                               grid, "--out", str(tmp_path / "grid"), "-q"])
        assert bad_grid.exit_code == 2 and "--tape-pool-grid" in bad_grid.output, bad_grid.output
    not_positive = runner.invoke(build_app(), ["train", "--config", "cpu", "--data", str(data),
                                               "--far-disparity-px", "-1", "--out", str(tmp_path / "far"), "-q"])
    assert not_positive.exit_code == 2 and "far_disparity_px" in not_positive.output, not_positive.output
    too_many = runner.invoke(build_app(), ["train", "--config", "cpu", "--data", str(data), "--dis-passes", "5",
                                           "--out", str(tmp_path / "passes"), "-q"])
    assert too_many.exit_code == 2 and "dis_passes" in too_many.output, too_many.output
    whole = runner.invoke(build_app(), ["train", "--config", "cpu", "--data", str(data), "--weight-average", "1",
                                        "--out", str(tmp_path / "average"), "-q"])
    assert whole.exit_code == 2 and "weight_average" in whole.output, whole.output
    for size, problem in (("96x300", "multiples of 32"), ("96", "HxW")):
        wrong = runner.invoke(build_app(), ["train", "--config", "cpu", "--data", str(data), "--size", size,
                                            "--out", str(tmp_path / "wrong"), "-q"])
        assert wrong.exit_code == 2 and problem in wrong.output, wrong.output
    zero = runner.invoke(build_app(), ["train", "--config", "cpu", "--data", str(data), "--rigid-max-px", "0",
                                       "--out", str(tmp_path / "zero"), "-q"])
    assert zero.exit_code == 2 and "rigid_flow_max_px" in zero.output
    bad = runner.invoke(build_app(), ["train", "--config", "cpu", "--data", str(tmp_path / "missing"),
                                      "--out", str(out)])
    assert bad.exit_code == 2 and "error:" in bad.output


def train_depth_only_on_the_plane(tmp_path, *options: str):
    """``tgvo train`` of the ``cpu`` preset at 64x160, DepthNet only, 2 steps on a 4-frame plane drive written
    as a folder sequence, with ``options`` added; returns the run's folder."""
    from model.data.folder import write_folder_sequence

    data = write_folder_sequence(ps.sequence(frames=4, width=160, height=64), tmp_path / "plane")
    out = tmp_path / "run"
    result = CliRunner().invoke(build_app(), ["train", "--config", "cpu", "--data", str(data), "--steps", "2",
                                              "--out", str(out), "--size", "64x160", "--depth-only", *options,
                                              "-q"])
    assert result.exit_code == 0, result.output
    return out


def test_train_cli_depth_only_with_a_wider_depth_net(tmp_path):
    out = train_depth_only_on_the_plane(tmp_path, "--depth-width", "32")
    config = TrainConfig.from_json((out / "config.json").read_text())
    assert config.depth_fraction == 1.0
    assert config.model.depth.encoder_width == 32 and preset("cpu").model.depth.encoder_width == 16
    assert config.model.depth.decoder_widths == tuple(2 * w for w in preset("cpu").model.depth.decoder_widths)
    stages = [json.loads(line)["stage"] for line in (out / "train_log.jsonl").read_text().splitlines()]
    assert stages == ["depth"]


# ------------------------------------------------------------------------------------------ learning


@pytest.mark.slow
def test_short_training_lowers_losses_and_pose_error(tmp_path):
    """~2 minutes on 2 cores: a tiny framework on a 40-frame synthetic drive at 64x192."""
    torch.manual_seed(0)
    seq = make_sequence("kitti-like", frames=40, seed=3, size=(64, 192), stops="none")
    cfg = tiny_train_config(steps=TRAIN_STEPS, h=64, w=192, optim=OptimConfig(lr=1e-3, halvings=1),
                            depth_fraction=0.25)
    out = tmp_path / "run"
    untrained = Trainer(cfg.model_copy(update={"steps": 1, "depth_fraction": 0.0}), [seq], tmp_path / "init",
                        device="cpu")
    untrained.run()
    before = LearnedEstimator(tmp_path / "init" / CHECKPOINT_NAME, device="cpu", hold_stationary=False).estimate(seq)
    Trainer(cfg, [seq], out, device="cpu").run()
    log = _log(out / LOG_NAME)
    depth_stage = [r for r in log if r["stage"] == "depth"]
    full_stage = [r for r in log if r["stage"] == "full"]

    def mean(rows, key):
        return float(np.mean([r[key] for r in rows]))

    assert mean(depth_stage[-5:], "stereo") < 0.9 * mean(depth_stage[:5], "stereo")
    assert mean(full_stage[-10:], "total") < 0.9 * mean(full_stage[:10], "total")
    assert mean(full_stage[-10:], "translation_error_m") < 0.5 * mean(full_stage[:5], "translation_error_m")

    after = LearnedEstimator(out / CHECKPOINT_NAME, device="cpu", hold_stationary=False).estimate(seq)
    gt = seq.ground_truth.relative_motions()

    def step_error(result) -> float:
        return float(np.mean(np.linalg.norm(result.trajectory.relative_motions()[:, :3, 3] - gt[:, :3, 3], axis=1)))

    assert step_error(after) < 0.5 * step_error(before)


TRAIN_STEPS = 120
