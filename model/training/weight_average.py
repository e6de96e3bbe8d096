"""An exponential moving average of a network's weights (Polyak averaging), for short noisy runs.

Fine-tuning on a few hundred frames moves the weights by about as much from one step to the next as the whole
adaptation does; the last iterate is then one sample of a wandering estimate. :class:`WeightAverage` keeps the
average of the recent iterates instead; :meth:`WeightAverage.apply` writes it into the network. The trainer
keeps one beside the iterate when ``TrainConfig.weight_average`` is set (``tgvo train --weight-average``).
"""

from __future__ import annotations

import torch
from torch import nn


class WeightAverage:
    """Exponential moving average of ``module``'s floating-point state (parameters and BatchNorm statistics).

    After ``n`` updates the decay is ``min(decay, (1 + n) / (10 + n))``: the first updates mostly take the new
    weights, so the average does not stay near the starting point of a short run. Integer buffers (BatchNorm's
    batch counter) are copied, not averaged.

    Args:
        module: the network whose weights are averaged (read at every :meth:`update`, written by :meth:`apply`).
        decay: the long-run decay per update, in [0, 1) (0.98 averages over about the last 50 steps).
    """

    def __init__(self, module: nn.Module, decay: float) -> None:
        if not 0.0 <= decay < 1.0:
            raise ValueError(f"decay must be in [0, 1), got {decay!r}")
        self.module = module
        self.decay = decay
        self.updates = 0
        self.state = {k: v.detach().clone() for k, v in module.state_dict().items()}

    def current_decay(self) -> float:
        """The decay the next :meth:`update` uses."""
        return min(self.decay, (1.0 + self.updates) / (10.0 + self.updates))

    @torch.no_grad()
    def update(self) -> None:
        """Blend the module's current weights into the average."""
        keep = self.current_decay()
        for key, value in self.module.state_dict().items():
            if value.is_floating_point():
                self.state[key].mul_(keep).add_(value.detach(), alpha=1.0 - keep)
            else:
                self.state[key].copy_(value)
        self.updates += 1

    def state_dict(self) -> dict:
        """The average and its update count, for a checkpoint (tensors on the CPU)."""
        return {"updates": self.updates, "state": {k: v.detach().cpu().clone() for k, v in self.state.items()}}

    def load_state_dict(self, saved: dict) -> None:
        """Continue from :meth:`state_dict`'s output (every key of the module must be present)."""
        missing = set(self.state) - set(saved["state"])
        if missing:
            raise KeyError(f"the saved weight average lacks {sorted(missing)[:8]}")
        for key, value in self.state.items():
            value.copy_(saved["state"][key].to(value.device))
        self.updates = int(saved["updates"])

    def apply(self) -> None:
        """Load the average into the module (a no-op before the first update)."""
        if self.updates:
            self.module.load_state_dict(self.state)
