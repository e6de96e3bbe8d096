"""Frame-by-frame disagreement between two trajectory estimates of the same sequence.

When a job runs two estimators (``estimator="both"``), the places where they disagree are where at least one
of them is probably wrong: a frame with little texture, a moving object, a stop. For every pair of
consecutive frames ``(t, t1)`` present in both trajectories we compare the two relative motions
``T_t_t1`` (maps points of frame t1 into frame t) through their difference

    ``D = inv(T_t_t1_a) @ T_t_t1_b``

which is the identity when the estimates agree. Its translation norm (metres) and rotation angle (degrees)
are the disagreement of that pair; a pair is flagged when the translation exceeds a threshold in metres.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from api_schemas.jobs import DisagreementSummary
from model.geometry import rotation_angle, se3_inverse
from model.trajectory import Trajectory


@dataclass
class Disagreement:
    """Disagreement of estimates ``a`` and ``b`` per consecutive frame pair (frames common to both).

    Attributes:
        names: labels of the two estimates ``(a, b)``.
        frame_indices: ``(M,)`` source index of the later frame t1 of each pair.
        previous_indices: ``(M,)`` source index of the earlier frame t of each pair.
        translation_m: ``(M,)`` norm of the translation of ``inv(T_t_t1_a) @ T_t_t1_b``, metres.
        rotation_deg: ``(M,)`` rotation angle of the same difference, degrees.
        threshold_m: pairs with ``translation_m > threshold_m`` are flagged.
    """

    names: tuple[str, str]
    frame_indices: np.ndarray
    previous_indices: np.ndarray
    translation_m: np.ndarray
    rotation_deg: np.ndarray
    threshold_m: float

    @property
    def flagged(self) -> np.ndarray:
        """``(M,)`` bool: the pair's translation disagreement exceeds ``threshold_m``."""
        return self.translation_m > self.threshold_m

    def summary(self) -> DisagreementSummary:
        """Counts and extremes for the job summary (the per-pair values are in :meth:`rows`)."""
        n = len(self.frame_indices)
        return DisagreementSummary(
            estimators=self.names,
            threshold_m=self.threshold_m,
            n_pairs=n,
            n_flagged=int(self.flagged.sum()),
            flagged_frames=[int(i) for i in self.frame_indices[self.flagged]],
            mean_translation_m=float(self.translation_m.mean()) if n else None,
            max_translation_m=float(self.translation_m.max()) if n else None,
            mean_rotation_deg=float(self.rotation_deg.mean()) if n else None,
            max_rotation_deg=float(self.rotation_deg.max()) if n else None,
        )

    def rows(self) -> list[dict[str, Any]]:
        """One JSON-ready dict per pair: ``index`` (t1), ``previous_index`` (t), ``translation_m``,
        ``rotation_deg``, ``flagged``."""
        flagged = self.flagged
        return [
            {
                "index": int(self.frame_indices[k]),
                "previous_index": int(self.previous_indices[k]),
                "translation_m": float(self.translation_m[k]),
                "rotation_deg": float(self.rotation_deg[k]),
                "flagged": bool(flagged[k]),
            }
            for k in range(len(self.frame_indices))
        ]


def compare_trajectories(a: Trajectory, b: Trajectory, threshold_m: float,
                         names: tuple[str, str] = ("a", "b")) -> Disagreement:
    """Per-pair relative-motion disagreement of ``a`` and ``b`` (both ``T_world_cam``).

    Only frames present in both trajectories are compared; a pair is two consecutive such frames, so a frame
    one estimator skipped makes the pair around it span the gap. Fewer than two common frames give no pairs.

    Args:
        a, b: trajectories of the same sequence (matched by ``frame_indices``; their world frames may differ,
            since only relative motions are compared).
        threshold_m: translation disagreement in metres above which a pair is flagged (> 0).
        names: labels stored with the result, e.g. ``("learned", "classical")``.
    """
    if not threshold_m > 0:
        raise ValueError(f"threshold_m must be > 0, got {threshold_m}")
    common = np.intersect1d(a.frame_indices, b.frame_indices)
    if len(common) < 2:
        empty = np.zeros(0)
        return Disagreement(names, empty.astype(np.int64), empty.astype(np.int64), empty, empty, float(threshold_m))
    motion_a = a.select(common).relative_motions()
    motion_b = b.select(common).relative_motions()
    diff = se3_inverse(motion_a) @ motion_b
    return Disagreement(
        names=names,
        frame_indices=common[1:].astype(np.int64),
        previous_indices=common[:-1].astype(np.int64),
        translation_m=np.linalg.norm(diff[:, :3, 3], axis=1),
        rotation_deg=np.degrees(rotation_angle(diff[:, :3, :3])),
        threshold_m=float(threshold_m),
    )
