"""scripts/warm_start.py: an exported checkpoint turned into one that ``Trainer.run(resume=...)`` continues."""

import pytest
import torch

from model.checkpoint import export_checkpoint, read_checkpoint
from model.errors import InputError
from model.training.trainer import AVERAGE_NAME, CHECKPOINT_NAME, LOG_NAME, Trainer
from tests import plane_scene as ps
from tests.script_module import load_script
from tests.test_training import _log, tiny_train_config


@pytest.fixture(scope="module")
def script():
    return load_script("warm_start")


def test_an_exported_average_continues_with_a_changed_config_and_a_fresh_optimiser(script, tmp_path):
    seq = ps.sequence(frames=5, width=160, height=64)
    cfg = tiny_train_config(steps=2, depth_fraction=0.0, weight_average=0.9)
    Trainer(cfg, [seq], tmp_path / "first", device="cpu").run()
    export_checkpoint(tmp_path / "first" / AVERAGE_NAME, tmp_path / "exported.ckpt")
    exported = read_checkpoint(tmp_path / "exported.ckpt")
    with pytest.raises(InputError, match="weight average"):  # why the script exists
        Trainer(cfg, [seq], tmp_path / "refused", device="cpu").run(resume=tmp_path / "exported.ckpt", steps=4)

    start = script.warm_start_payload(exported, {"loss.rigid_flow": 0.5})
    torch.save(start, tmp_path / "start.ckpt")
    assert start["optimizer"] is None and start["weight_average"]["updates"] == 2 and start["step"] == 2
    result = Trainer(cfg, [seq], tmp_path / "continued", device="cpu").run(resume=tmp_path / "start.ckpt", steps=4)
    continued = read_checkpoint(result.checkpoint)
    assert continued["step"] == 4 and continued["config"]["loss"]["rigid_flow"] == 0.5
    assert continued["weight_average"]["updates"] == 4 and (tmp_path / "continued" / AVERAGE_NAME).is_file()
    assert [r["step"] for r in _log(tmp_path / "continued" / LOG_NAME)] == [3, 4]
    key = "pose_net.pose_estimator.translation.4.weight"
    assert not torch.equal(continued["state_dict"][key], exported["state_dict"][key])  # it trained on
    assert (tmp_path / "continued" / CHECKPOINT_NAME) == result.checkpoint


def test_an_unknown_config_field_is_refused(script, tmp_path):
    seq = ps.sequence(frames=5, width=160, height=64)
    Trainer(tiny_train_config(steps=1, depth_fraction=0.0), [seq], tmp_path / "run", device="cpu").run()
    payload = read_checkpoint(tmp_path / "run" / CHECKPOINT_NAME)
    with pytest.raises(KeyError, match="loss.rigid_flw"):
        script.warm_start_payload(payload, {"loss.rigid_flw": 0.5})
