"""A tree of coordinate frames with static and time-varying transforms, as ``/tf`` and ``/tf_static`` build it.

Every frame has at most one parent. An edge stores ``T_parent_child`` (maps points in the child frame into the
parent frame): constant for static edges, or timestamped samples for dynamic ones, interpolated linearly in
translation and spherically (slerp) in rotation. :meth:`TransformTree.lookup` composes the edges between any
two connected frames at a batch of stamps, which is how a ground-truth trajectory of a body frame (vehicle,
IMU) becomes the trajectory of the camera rigidly mounted on it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from model.data.mcap_messages import StampedTransform
from model.geometry import make_transform, matrix_to_quaternion, project_to_rotation, quaternion_to_matrix, se3_inverse


@dataclass
class _DynamicEdge:
    parent: str
    stamps: list[int] = field(default_factory=list)
    poses: list[np.ndarray] = field(default_factory=list)  # [tx, ty, tz, qx, qy, qz, qw]
    _arrays: tuple[np.ndarray, np.ndarray] | None = None

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """Samples sorted by stamp, one per stamp: ``(stamps_ns (M,), poses (M,7))``."""
        if self._arrays is None:
            stamps = np.asarray(self.stamps, dtype=np.int64)
            poses = np.asarray(self.poses, dtype=np.float64).reshape(-1, 7)
            order = np.argsort(stamps, kind="stable")
            stamps, poses = stamps[order], poses[order]
            keep = np.ones(len(stamps), dtype=bool)
            keep[1:] = stamps[1:] != stamps[:-1]
            self._arrays = (stamps[keep], poses[keep])
        return self._arrays


def _slerp(q0: np.ndarray, q1: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """Spherical interpolation of unit quaternions ``(N,4)`` at fractions ``alpha (N,)``."""
    dot = np.sum(q0 * q1, axis=1)
    q1 = np.where(dot[:, None] < 0, -q1, q1)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin = np.sin(theta)
    near = sin < 1e-6
    safe = np.where(near, 1.0, sin)
    w0 = np.where(near, 1.0 - alpha, np.sin((1.0 - alpha) * theta) / safe)
    w1 = np.where(near, alpha, np.sin(alpha * theta) / safe)
    q = w0[:, None] * q0 + w1[:, None] * q1
    return q / np.linalg.norm(q, axis=1, keepdims=True)


class TransformTree:
    """Frames and the transforms between them.

    Args:
        max_gap_s: dynamic samples further apart than this are not interpolated across (the stamps between
            them are reported invalid), seconds.
        extrapolate_s: a stamp up to this far before the first or after the last sample of an edge takes that
            sample's value; further out it is invalid, seconds.
    """

    def __init__(self, max_gap_s: float = 1.0, extrapolate_s: float = 0.02) -> None:
        self.max_gap_ns = int(max_gap_s * 1e9)
        self.extrapolate_ns = int(extrapolate_s * 1e9)
        self._static: dict[str, tuple[str, np.ndarray]] = {}
        self._dynamic: dict[str, _DynamicEdge] = {}
        self.conflicts: list[str] = []

    # ------------------------------------------------------------------------------------ building

    def add(self, transform: StampedTransform, static: bool = False) -> bool:
        """Add one ``T_parent_child``; returns False (and records a conflict) when the child already has
        another parent or the transform would close a loop."""
        parent, child = transform.parent, transform.child
        if child is None or not parent or not child or parent == child:
            return False
        known = self.parent_of(child)
        if known is not None and known != parent:
            self.conflicts.append(f"{child} has parents {known} and {parent}; kept {known}")
            return False
        if known is None and child in self.ancestors(parent):
            self.conflicts.append(f"{parent} -> {child} would close a loop; ignored")
            return False
        T = transform.T_parent_child
        if static and child not in self._dynamic:
            self._static[child] = (parent, T)
            return True
        self._static.pop(child, None)
        edge = self._dynamic.setdefault(child, _DynamicEdge(parent))
        q = matrix_to_quaternion(project_to_rotation(T[:3, :3]))
        edge.stamps.append(int(transform.stamp_ns))
        edge.poses.append(np.concatenate([T[:3, 3], q]))
        edge._arrays = None
        return True

    # ------------------------------------------------------------------------------------ structure

    @property
    def frames(self) -> set[str]:
        """Every frame named by an edge."""
        names = set(self._static) | set(self._dynamic)
        names |= {p for p, _ in self._static.values()} | {e.parent for e in self._dynamic.values()}
        return names

    def parent_of(self, frame: str) -> str | None:
        """The frame's parent, or None for a root or an unknown frame."""
        if frame in self._static:
            return self._static[frame][0]
        if frame in self._dynamic:
            return self._dynamic[frame].parent
        return None

    def is_dynamic(self, child: str) -> bool:
        """True when the edge from ``child`` to its parent varies in time."""
        return child in self._dynamic

    def ancestors(self, frame: str) -> list[str]:
        """``[frame, parent, grandparent, ..., root]``."""
        chain = [frame]
        while (parent := self.parent_of(chain[-1])) is not None:
            chain.append(parent)
        return chain

    def root_of(self, frame: str) -> str:
        """The root of the tree that holds ``frame`` (the frame itself when it has no parent)."""
        return self.ancestors(frame)[-1]

    def connected(self, a: str, b: str) -> bool:
        """True when both frames are in the same tree."""
        return self.root_of(a) == self.root_of(b)

    def has_dynamic_between(self, ancestor: str, frame: str) -> bool:
        """True when some edge on the chain from ``frame`` up to ``ancestor`` is dynamic."""
        for child in self.ancestors(frame):
            if child == ancestor:
                return False
            if self.is_dynamic(child):
                return True
        return False

    def time_span_ns(self, child: str) -> tuple[int, int] | None:
        """First and last sample stamps of a dynamic edge."""
        if child not in self._dynamic:
            return None
        stamps, _ = self._dynamic[child].arrays()
        return (int(stamps[0]), int(stamps[-1])) if len(stamps) else None

    # ------------------------------------------------------------------------------------ lookups

    def _edge(self, child: str, stamps_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``T_parent_child`` at each stamp ``(N,4,4)`` and validity ``(N,)``."""
        n = len(stamps_ns)
        if child in self._static:
            return np.broadcast_to(self._static[child][1], (n, 4, 4)).copy(), np.ones(n, dtype=bool)
        stamps, poses = self._dynamic[child].arrays()
        if len(stamps) == 1:
            valid = np.abs(stamps_ns - stamps[0]) <= self.extrapolate_ns
            T = make_transform(quaternion_to_matrix(poses[0, 3:]), poses[0, :3])
            return np.broadcast_to(T, (n, 4, 4)).copy(), valid
        hi = np.clip(np.searchsorted(stamps, stamps_ns, side="left"), 1, len(stamps) - 1)
        lo = hi - 1
        span = (stamps[hi] - stamps[lo]).astype(np.float64)
        alpha = np.clip((stamps_ns - stamps[lo]) / span, 0.0, 1.0)
        inside = (stamps_ns >= stamps[0]) & (stamps_ns <= stamps[-1])
        near_end = (stamps_ns >= stamps[0] - self.extrapolate_ns) & (stamps_ns <= stamps[-1] + self.extrapolate_ns)
        gap_ok = (stamps[hi] - stamps[lo]) <= self.max_gap_ns
        exact = (stamps_ns == stamps[lo]) | (stamps_ns == stamps[hi])
        valid = near_end & (gap_ok | exact | ~inside)
        t = poses[lo, :3] + alpha[:, None] * (poses[hi, :3] - poses[lo, :3])
        q = _slerp(poses[lo, 3:], poses[hi, 3:], alpha)
        return make_transform(quaternion_to_matrix(q), t), valid

    def _from_ancestor(self, ancestor: str, frame: str, stamps_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``T_ancestor_frame`` ``(N,4,4)`` and validity, composing the edges from ``frame`` upwards."""
        n = len(stamps_ns)
        T = np.broadcast_to(np.eye(4), (n, 4, 4)).copy()
        valid = np.ones(n, dtype=bool)
        for child in self.ancestors(frame):
            if child == ancestor:
                return T, valid
            T_parent_child, ok = self._edge(child, stamps_ns)
            T = T_parent_child @ T
            valid &= ok
        raise KeyError(f"{ancestor} is not an ancestor of {frame}")

    def lookup(self, target: str, source: str, stamps_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``T_target_source`` (maps points in ``source`` into ``target``) at each stamp.

        Args:
            target, source: frame names in the same tree.
            stamps_ns: ``(N,)`` integer nanoseconds.

        Returns:
            ``(T (N,4,4), valid (N,) bool)``: invalid where some dynamic edge has no sample near the stamp.

        Raises:
            KeyError: the frames are not connected.
        """
        stamps_ns = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
        up_source = self.ancestors(source)
        up_target = set(self.ancestors(target))
        common = next((f for f in up_source if f in up_target), None)
        if common is None:
            raise KeyError(f"frames {target!r} and {source!r} are not connected")
        T_common_source, ok_s = self._from_ancestor(common, source, stamps_ns)
        T_common_target, ok_t = self._from_ancestor(common, target, stamps_ns)
        return se3_inverse(T_common_target) @ T_common_source, ok_s & ok_t
