"""Checkpoints: weights + config + version, strict loading with named keys, partial (pose-only) loading."""

from __future__ import annotations

import pytest
import torch

from model.checkpoint import (FORMAT_VERSION, CheckpointMismatchError, load_checkpoint_config, load_framework,
                              load_state_strict, read_checkpoint, save_checkpoint)
from model.errors import InputError
from model.networks.framework import VOFramework
from model.training.config import TrainConfig
from tests.test_networks import tiny_model_config


@pytest.fixture()
def saved(tmp_path):
    torch.manual_seed(0)
    config = TrainConfig(preset="test", model=tiny_model_config(), steps=7)
    net = VOFramework(config.model)
    path = tmp_path / "model.ckpt"
    save_checkpoint(path, net, config, step=5, info={"note": "unit test"})
    return path, net, config


def _inputs(net: VOFramework) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(1)
    h, w = net.config.height, net.config.width
    img0, img1 = torch.rand(2, 3, h, w, generator=g), torch.rand(2, 3, h, w, generator=g)
    K = torch.tensor([[0.8 * w, 0, w / 2], [0, 0.8 * w, h / 2], [0, 0, 1.0]]).expand(2, 3, 3)
    return img0, img1, K


@torch.no_grad()
def _pose(net: VOFramework) -> torch.Tensor:
    return net.pose_net(*_inputs(net), need_flow=False).pose


@torch.no_grad()
def _depth(net: VOFramework) -> torch.Tensor:
    return net.depth_net(_inputs(net)[0])[0]


def test_round_trip_restores_weights_config_and_step(saved):
    path, net, config = saved
    loaded, loaded_config, payload = load_framework(path)
    assert loaded_config == config
    assert load_checkpoint_config(path) == config
    assert payload["step"] == 5 and payload["format_version"] == FORMAT_VERSION
    assert payload["info"]["note"] == "unit test"
    net.eval()
    torch.testing.assert_close(_pose(net), _pose(loaded), rtol=0, atol=0)
    torch.testing.assert_close(_depth(net), _depth(loaded), rtol=0, atol=0)


def test_pose_only_load_builds_nothing_else(saved):
    path, net, _ = saved
    pose_only, _, _ = load_framework(path, parts=("pose",))
    assert pose_only.depth_net is None and pose_only.tape is None
    assert pose_only.built_prefixes == ("pose_net.",)
    torch.testing.assert_close(_pose(net.eval()), _pose(pose_only), rtol=0, atol=0)


def test_mismatched_architecture_names_the_keys(saved):
    path, _, _ = saved
    payload = read_checkpoint(path)
    wider = VOFramework(tiny_model_config(tape_net=tiny_model_config().tape_net.model_copy(update={"d_ff": 96})))
    with pytest.raises(CheckpointMismatchError, match=r"shape mismatches .*tape\.ffn\.0\.weight") as info:
        load_state_strict(wider, payload["state_dict"], "model.ckpt")
    assert info.value.code == "checkpoint_mismatch"
    with_ffg_removed = VOFramework(tiny_model_config(ablation="baseline+ifg"))
    with pytest.raises(CheckpointMismatchError, match=r"unexpected keys: pose_net\.ffg\."):
        load_state_strict(with_ffg_removed, payload["state_dict"])
    state = dict(payload["state_dict"])
    del state["depth_net.disp_heads.0.1.weight"]
    with pytest.raises(CheckpointMismatchError, match=r"missing keys: depth_net\.disp_heads\.0\.1\.weight"):
        load_state_strict(VOFramework(tiny_model_config()), state)
    # a part that is not built is not checked: the pose network alone still loads from the damaged state
    load_state_strict(VOFramework(tiny_model_config(), parts=("pose",)), state)


def test_config_that_disagrees_with_weights_fails_on_load(saved, tmp_path):
    path, net, config = saved
    other = config.model_copy(update={"model": tiny_model_config(tape=False)})
    bad_path = tmp_path / "bad.ckpt"
    save_checkpoint(bad_path, net, other)  # weights with TAPE, config without: an unexpected 'tape.' block
    with pytest.raises(CheckpointMismatchError, match="unexpected keys: tape"):
        load_framework(bad_path)


def test_files_that_are_not_checkpoints(tmp_path, saved):
    with pytest.raises(InputError, match="not found"):
        read_checkpoint(tmp_path / "missing.ckpt")
    junk = tmp_path / "junk.ckpt"
    junk.write_bytes(b"not a torch file at all")
    with pytest.raises(InputError, match="not a readable checkpoint"):
        read_checkpoint(junk)
    foreign = tmp_path / "foreign.ckpt"
    torch.save({"state_dict": {}}, foreign)
    with pytest.raises(InputError, match="not a tgvo checkpoint"):
        read_checkpoint(foreign)
    path, _, _ = saved
    future = read_checkpoint(path)
    future["format_version"] = FORMAT_VERSION + 1
    torch.save(future, tmp_path / "future.ckpt")
    with pytest.raises(InputError, match="format version 2 is not supported"):
        read_checkpoint(tmp_path / "future.ckpt")


def test_export_drops_the_training_state_and_keeps_the_model(saved, tmp_path):
    from model.checkpoint import export_checkpoint

    path, net, config = saved
    optimizer = torch.optim.Adam(net.parameters())
    net.pose_net(*_inputs(net), need_flow=False).pose.sum().backward()
    optimizer.step()
    save_checkpoint(path, net, config, step=5, optimizer_state=optimizer.state_dict(), rng_state={"torch": [1]})
    exported = tmp_path / "export.ckpt"
    info = export_checkpoint(path, exported, {"data": "unit test"})
    assert info["data"] == "unit test" and info["exported_from_step"] == 5
    payload = read_checkpoint(exported)
    assert payload["optimizer"] is None and payload["rng"] is None
    assert exported.stat().st_size < path.stat().st_size
    loaded, loaded_config, _ = load_framework(exported, ("pose",))
    assert loaded_config == config
    torch.testing.assert_close(_pose(loaded), _pose(net))
