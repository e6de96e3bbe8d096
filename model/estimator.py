"""The interface every trajectory estimator implements (classical, learned).

An estimator consumes a :class:`~model.sequence.StereoSequence` frame by frame and returns the left
camera's trajectory (``T_world_cam``, first frame at the identity) plus per-frame diagnostics.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

from model.errors import CancelledError
from model.sequence import StereoSequence
from model.trajectory import Trajectory

ProgressFn = Callable[[int, "int | None"], None]
"""``progress(done_frames, total_frames_or_None)``, called every few frames."""

CancelFn = Callable[[], bool]
"""``should_cancel() -> True`` asks the estimator to stop; it then raises :class:`CancelledError`."""


@dataclass
class EstimateResult:
    """What an estimator returns.

    Attributes:
        trajectory: ``T_world_cam`` per processed frame (first at the identity), source frame indices.
        frames: one JSON-serialisable diagnostics dict per trajectory entry (index-aligned), e.g.
            ``{"index": 12, "stationary": False, "fallback": None, "time_ms": 31.0, ...}``.
        info: estimator-level facts (name, checkpoint, device, timings), JSON-serialisable.
    """

    trajectory: Trajectory
    frames: list[dict[str, Any]] = field(default_factory=list)
    info: dict[str, Any] = field(default_factory=dict)


class Estimator(Protocol):
    """A stereo VO estimator."""

    name: str

    def estimate(self, sequence: StereoSequence, progress: ProgressFn | None = None,
                 should_cancel: CancelFn | None = None) -> EstimateResult:
        """Estimate the trajectory of ``sequence``; raises CancelledError when ``should_cancel()`` is true."""
        ...


def check_cancel(should_cancel: CancelFn | None) -> None:
    """Raise :class:`CancelledError` when the caller asked to stop."""
    if should_cancel is not None and should_cancel():
        raise CancelledError("cancelled by request")
