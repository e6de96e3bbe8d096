"""Pose hints: the classical stereo VO's relative motions as a training target for F2FPE (beyond the paper).

The paper trains F2FPE from photometric terms alone. Their optimum sits where DepthNet's depth puts it, and
DepthNet's depth errors (docs/accuracy.md, "DepthNet's depth: the loss or the fit?") bias it: a short step and a roll
that the network learns. The classical estimator (:class:`model.classical.ClassicalStereoVO`) measures each
training pair's motion from the stereo images alone (KLT tracks, stereo triangulation, PnP), with no ground
truth and no learned part, far more precisely than the network: on the ten training drives of
``scripts/train_default.sh`` its moving steps are off by 4.9 mm and 0.013 deg on average, with no bias over
0.003 deg per frame in any angle and 0.07 % in length (``scripts/pose_hint_error.py``), where the framework
run under the packaged default left its training windows off by 5.4 cm and 0.060 deg (``default.json``'s last
training-log rows; that log read angles below 0.026 deg high, see :func:`model.geometry_torch.rotation_angle`).
:mod:`model.training.pose_distillation` trains F2FPE's pose path on the hints alone.
Using an older method's output to supervise a learned one is Klodt and Vedaldi's idea (ECCV 2018,
"Supervising the new with the old"); stereo hints (:mod:`model.training.stereo_hints`) do the same for
DepthNet.

A hint is ``T_t_t1`` between consecutive stored frames, read off the classical trajectory
``inv(T_world_t) @ T_world_t1``. A pair with a frame whose pose the estimator did not measure (``fallback`` is
the motion prior: tracking lost, an implausible motion, a blank image) gets NaN and is left out of the term;
held poses at a stop (``fallback`` stationary) are measurements of no motion and are kept.
"""

from __future__ import annotations

import numpy as np

from model.classical import FALLBACK_MOTION_PRIOR, ClassicalStereoVO
from model.errors import InputError
from model.sequence import StereoSequence

POSE_HINTS_VERSION = 1
"""Bumped whenever the hints of a sequence would change; part of their cache file's name."""


def sequence_pose_hints(sequence: StereoSequence, frame_indices: np.ndarray) -> np.ndarray:
    """The classical estimator's ``T_t_t1`` between consecutive frames of ``frame_indices``.

    Args:
        sequence: the stereo sequence, at its own resolution (the estimator reads it as a user's job would).
        frame_indices: ``(n,)`` the source frame numbers of the stored frames, increasing.

    Returns:
        ``(n-1,4,4)`` float64 transforms (metres), NaN where the estimator fell back to its motion prior at
        either frame of the pair or at any frame between the two.
    """
    result = ClassicalStereoVO().estimate(sequence)
    try:
        hints = result.trajectory.select(frame_indices).relative_motions()
    except KeyError:
        raise InputError(f"sequence {sequence.name!r}: the classical estimator gave no pose for some stored "
                         "frames", code="pose_hints_missing") from None
    rows = np.searchsorted(result.trajectory.frame_indices, frame_indices)
    measured = np.array([frame["fallback"] != FALLBACK_MOTION_PRIOR for frame in result.frames])
    for k, (a, b) in enumerate(zip(rows[:-1], rows[1:])):
        if not measured[a:b + 1].all():
            hints[k] = np.nan
    return hints
