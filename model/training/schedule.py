"""The staged training schedule of the seed paper.

Stage ``depth``: the DepthNet alone, trained with the stereo losses until it is useful (the paper trains it
"separately until it is converged"). Stage ``full``: the whole framework. Within each stage the learning
rate starts at ``lr`` and halves after every ``1 / halvings`` of that stage's steps (the paper: "goes down
by half for every 1/5 of the total iterations"). The pose-consistency weight ramps up at the start of stage
``full`` (:meth:`StagedSchedule.pose_consistency_factor`).
"""

from __future__ import annotations

from dataclasses import dataclass

STAGES = ("depth", "full")


@dataclass(frozen=True)
class StagedSchedule:
    """Steps ``0 .. depth_steps-1`` are stage ``depth``, ``depth_steps .. total_steps-1`` stage ``full``.

    Attributes:
        total_steps: optimiser steps of both stages.
        depth_steps: steps of the first stage (may be 0).
        lr: initial learning rate of each stage.
        halvings: the rate halves every ``stage_steps / halvings`` steps.
    """

    total_steps: int
    depth_steps: int
    lr: float
    halvings: int = 5
    pc_warmup_steps: int = 0

    @classmethod
    def from_fraction(cls, total_steps: int, depth_fraction: float, lr: float, halvings: int = 5,
                      pc_warmup_fraction: float = 0.0) -> "StagedSchedule":
        """A schedule whose first stage takes ``depth_fraction`` of ``total_steps`` (rounded) and whose
        pose-consistency warm-up takes ``pc_warmup_fraction`` of the second stage. A fraction below 1 leaves
        the second stage at least one step; a fraction of 1 (or more) makes every step a DepthNet step."""
        if total_steps < 1:
            raise ValueError("a schedule needs at least one step")
        most = total_steps if depth_fraction >= 1.0 else total_steps - 1
        depth_steps = min(most, round(total_steps * depth_fraction)) if depth_fraction > 0 else 0
        depth_steps = max(depth_steps, 0)
        warmup = round((total_steps - depth_steps) * max(pc_warmup_fraction, 0.0))
        return cls(total_steps, depth_steps, lr, halvings, warmup)

    def pose_consistency_factor(self, step: int) -> float:
        """Factor in [0, 1] on ``l_pc`` at ``step``: 0 in stage ``depth``, then a linear ramp over
        ``pc_warmup_steps`` steps, then 1."""
        if step < self.depth_steps:
            return 0.0
        if self.pc_warmup_steps <= 0:
            return 1.0
        return min(1.0, (step - self.depth_steps + 1) / self.pc_warmup_steps)

    def stage(self, step: int) -> str:
        """``depth`` or ``full`` for the 0-based ``step``."""
        return "depth" if step < self.depth_steps else "full"

    def learning_rate(self, step: int) -> float:
        """Learning rate at the 0-based ``step``: ``lr * 0.5 ** floor(k / (stage_steps / halvings))``."""
        if step < self.depth_steps:
            k, length = step, self.depth_steps
        else:
            k, length = step - self.depth_steps, self.total_steps - self.depth_steps
        period = max(length / max(self.halvings, 1), 1.0)
        return self.lr * 0.5 ** int(k // period)
