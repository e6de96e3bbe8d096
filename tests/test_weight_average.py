"""WeightAverage: the warm-up decay, averaged parameters and BatchNorm statistics, copied integer buffers, apply."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from model.training.weight_average import WeightAverage


def _net() -> nn.Sequential:
    torch.manual_seed(0)
    return nn.Sequential(nn.Linear(3, 2), nn.BatchNorm1d(2))


def test_the_average_follows_the_warm_up_decay_and_apply_loads_it():
    net = _net()
    start = {k: v.clone() for k, v in net.state_dict().items()}
    average = WeightAverage(net, decay=0.98)
    average.apply()  # nothing averaged yet: a no-op
    torch.testing.assert_close(net[0].weight, start["0.weight"])

    iterates = []
    for step in range(3):
        with torch.no_grad():
            net[0].weight.add_(1.0)
        net.train()(torch.randn(8, 3))  # moves the BatchNorm statistics and its integer batch counter
        iterates.append({k: v.clone() for k, v in net.state_dict().items()})
        assert average.current_decay() == pytest.approx((1 + step) / (10 + step))
        average.update()
    expected = start["0.weight"]
    for step, state in enumerate(iterates):
        keep = (1 + step) / (10 + step)
        expected = keep * expected + (1 - keep) * state["0.weight"]
    torch.testing.assert_close(average.state["0.weight"], expected)
    assert not torch.allclose(average.state["0.weight"], iterates[-1]["0.weight"])  # an average, not the last
    assert average.state["1.running_mean"].abs().sum() > 0  # BatchNorm statistics are averaged too
    assert int(average.state["1.num_batches_tracked"]) == 3  # the integer counter is copied

    average.apply()
    torch.testing.assert_close(net[0].weight, expected)
    assert int(net[1].num_batches_tracked) == 3


def test_the_long_run_decay_and_a_constant_network():
    net = _net()
    average = WeightAverage(net, decay=0.5)
    for _ in range(20):
        average.update()
    assert average.current_decay() == 0.5  # the warm-up has reached the long-run decay
    torch.testing.assert_close(average.state["0.weight"], net[0].weight)  # averaging a constant changes nothing
    for bad in (1.0, -0.1):
        with pytest.raises(ValueError, match="decay"):
            WeightAverage(net, bad)
