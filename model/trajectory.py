"""Camera trajectories and their files.

A :class:`Trajectory` is a list of timestamped ``T_world_cam`` poses of the left camera (4x4, mapping
camera points into the world frame), each tagged with the source frame index it belongs to.

File formats:
  * KITTI: 12 numbers per line, the row-major top 3x4 of ``T_world_cam``; line i is frame i. The variant
    with 13 numbers starts each line with the frame index and may skip frames.
  * TUM: ``timestamp tx ty tz qx qy qz qw`` per line; ``#`` starts a comment.
  * JSON: ``{"frame_indices": [...], "timestamps_s": [...], "T_world_cam": [[16 numbers row-major], ...]}``.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from model.atomic import atomic_write_text
from model.errors import InputError
from model.geometry import make_transform, matrix_to_quaternion, project_to_rotation, quaternion_to_matrix, se3_inverse

FORMATS = ("kitti", "tum", "json")


@dataclass
class Trajectory:
    """Poses of the left camera in a world frame.

    Attributes:
        T_world_cam: ``(N,4,4)`` float64 transforms, camera -> world.
        timestamps_s: ``(N,)`` seconds.
        frame_indices: ``(N,)`` int64 source frame numbers, strictly increasing.
    """

    T_world_cam: np.ndarray
    timestamps_s: np.ndarray
    frame_indices: np.ndarray

    def __post_init__(self) -> None:
        self.T_world_cam = np.asarray(self.T_world_cam, dtype=np.float64).reshape(-1, 4, 4)
        n = len(self.T_world_cam)
        self.timestamps_s = np.asarray(self.timestamps_s, dtype=np.float64).reshape(n)
        self.frame_indices = np.asarray(self.frame_indices, dtype=np.int64).reshape(n)
        if n > 1 and np.any(np.diff(self.frame_indices) <= 0):
            raise InputError("trajectory frame indices must be strictly increasing", code="bad_trajectory")

    def __len__(self) -> int:
        return len(self.T_world_cam)

    @classmethod
    def from_poses(cls, T_world_cam: np.ndarray, timestamps_s: np.ndarray | None = None,
                   frame_indices: np.ndarray | None = None, rate_hz: float = 10.0) -> "Trajectory":
        """Wrap poses ``(N,4,4)``; missing indices default to ``0..N-1`` and stamps to ``index / rate_hz``."""
        T = np.asarray(T_world_cam, dtype=np.float64).reshape(-1, 4, 4)
        idx = np.arange(len(T)) if frame_indices is None else np.asarray(frame_indices)
        stamps = idx / rate_hz if timestamps_s is None else np.asarray(timestamps_s)
        return cls(T, stamps, idx)

    @classmethod
    def from_relative(cls, T_prev_curr: np.ndarray, timestamps_s: np.ndarray, frame_indices: np.ndarray,
                      T_world_first: np.ndarray | None = None) -> "Trajectory":
        """Integrate relative motions ``T_prev_curr (N-1,4,4)`` (frame t+1 -> frame t) into N poses.

        ``T_world_cam[t+1] = T_world_cam[t] @ T_t_t1``; the first pose is ``T_world_first`` (identity by default).
        """
        T_prev_curr = np.asarray(T_prev_curr, dtype=np.float64).reshape(-1, 4, 4)
        poses = np.empty((len(T_prev_curr) + 1, 4, 4))
        poses[0] = np.eye(4) if T_world_first is None else T_world_first
        for i, T_step in enumerate(T_prev_curr):
            poses[i + 1] = poses[i] @ T_step
        return cls(poses, timestamps_s, frame_indices)

    def relative_motions(self) -> np.ndarray:
        """Consecutive motions ``T_t_t1 = inv(T_world_cam[t]) @ T_world_cam[t+1]``, ``(N-1,4,4)``."""
        return se3_inverse(self.T_world_cam[:-1]) @ self.T_world_cam[1:]

    @property
    def positions(self) -> np.ndarray:
        """Camera centres in the world frame, ``(N,3)`` metres."""
        return self.T_world_cam[:, :3, 3]

    def path_length_m(self) -> float:
        """Sum of distances between consecutive camera centres, metres."""
        if len(self) < 2:
            return 0.0
        return float(np.linalg.norm(np.diff(self.positions, axis=0), axis=1).sum())

    def relative_to_first(self) -> "Trajectory":
        """The same trajectory with its first pose moved to the identity (``inv(T_world_cam[0]) @ T``)."""
        return Trajectory(se3_inverse(self.T_world_cam[0]) @ self.T_world_cam, self.timestamps_s, self.frame_indices)

    def select(self, frame_indices: np.ndarray) -> "Trajectory":
        """The poses at the given frame indices (all must be present)."""
        frame_indices = np.asarray(frame_indices, dtype=np.int64)
        pos = np.searchsorted(self.frame_indices, frame_indices)
        if np.any(pos >= len(self)) or np.any(self.frame_indices[np.minimum(pos, len(self) - 1)] != frame_indices):
            raise KeyError("some frame indices are not in the trajectory")
        return Trajectory(self.T_world_cam[pos], self.timestamps_s[pos], frame_indices)



def match_frames_by_time(reference: Trajectory, trajectory: Trajectory, tolerance_s: float = 0.01) -> Trajectory:
    """``trajectory`` re-keyed to ``reference``'s frame indices by nearest timestamp.

    For formats without frame indices (TUM): each pose takes the index of the reference frame whose stamp is
    closest, within ``tolerance_s`` seconds. Raises InputError naming the first pose with no such frame, or
    two poses that fall on the same reference frame.
    """
    ref_t = reference.timestamps_s
    order = np.argsort(ref_t)
    pos = np.clip(np.searchsorted(ref_t[order], trajectory.timestamps_s), 1, len(ref_t) - 1) if len(ref_t) > 1 \
        else np.zeros(len(trajectory), dtype=np.int64)
    if len(ref_t) > 1:
        left, right = order[pos - 1], order[pos]
        nearest = np.where(np.abs(ref_t[left] - trajectory.timestamps_s) <= np.abs(ref_t[right] - trajectory.timestamps_s),
                           left, right)
    else:
        nearest = order[pos]
    gap = np.abs(ref_t[nearest] - trajectory.timestamps_s)
    if np.any(gap > tolerance_s):
        bad = int(np.argmax(gap > tolerance_s))
        raise InputError(f"pose {bad} at t={trajectory.timestamps_s[bad]:.6f} s has no ground-truth frame within "
                         f"{tolerance_s} s", code="bad_trajectory")
    indices = reference.frame_indices[nearest]
    if np.any(np.diff(indices) <= 0):
        bad = int(np.argmax(np.diff(indices) <= 0)) + 1
        raise InputError(f"poses {bad - 1} and {bad} match the same or an earlier ground-truth frame "
                         f"(index {indices[bad]})", code="bad_trajectory")
    return Trajectory(trajectory.T_world_cam, trajectory.timestamps_s, indices)

# ----------------------------------------------------------------------------------------------------- files


def _parse_rows(path: Path, allowed_widths: tuple[int, ...]) -> list[tuple[int, np.ndarray]]:
    """Numeric rows of a whitespace-separated file as ``(line_number, values)``; comments and blanks skipped."""
    rows: list[tuple[int, np.ndarray]] = []
    try:
        text = path.read_text()
    except UnicodeDecodeError:
        raise InputError(f"{path}: not a text trajectory file", code="bad_trajectory") from None
    for line_no, line in enumerate(text.splitlines(), start=1):
        stripped = line.split("#", 1)[0].strip()
        if not stripped:
            continue
        parts = stripped.replace(",", " ").split()
        try:
            values = np.array([float(p) for p in parts])
        except ValueError:
            raise InputError(f"{path}:{line_no}: non-numeric value in {line.strip()!r}", code="bad_trajectory") from None
        if len(values) not in allowed_widths:
            want = " or ".join(str(w) for w in allowed_widths)
            raise InputError(f"{path}:{line_no}: expected {want} numbers, found {len(values)}", code="bad_trajectory")
        if not np.all(np.isfinite(values)):
            raise InputError(f"{path}:{line_no}: non-finite value", code="bad_trajectory")
        rows.append((line_no, values))
    if not rows:
        raise InputError(f"{path}: no poses in file", code="bad_trajectory")
    return rows


def _check_rotation(path: Path, line_no: int, R: np.ndarray) -> np.ndarray:
    err = np.abs(R @ R.T - np.eye(3)).max()
    if err > 1e-3 or np.linalg.det(R) < 0:
        raise InputError(f"{path}:{line_no}: rotation part is not a rotation (|RR^T - I| = {err:.3g})",
                         code="bad_trajectory")
    return R


def read_kitti(path: str | os.PathLike, rate_hz: float = 10.0) -> Trajectory:
    """Read a KITTI pose file (12 numbers per line, or 13 with a leading frame index that may skip frames).

    Timestamps are ``frame_index / rate_hz`` (the KITTI odometry rate is 10 Hz).
    """
    path = Path(path)
    rows = _parse_rows(path, (12, 13))
    widths = {len(v) for _, v in rows}
    if len(widths) > 1:
        raise InputError(f"{path}: mixes 12- and 13-number lines", code="bad_trajectory")
    indexed = widths == {13}
    poses, indices = [], []
    for i, (line_no, values) in enumerate(rows):
        if indexed:
            if values[0] != int(values[0]) or values[0] < 0:
                raise InputError(f"{path}:{line_no}: frame index {values[0]} is not a non-negative integer",
                                 code="bad_trajectory")
            indices.append(int(values[0]))
            values = values[1:]
        else:
            indices.append(i)
        M = values.reshape(3, 4)
        R = _check_rotation(path, line_no, M[:, :3])
        poses.append(make_transform(R, M[:, 3]))
    indices_arr = np.array(indices)
    if np.any(np.diff(indices_arr) <= 0):
        bad = int(np.argmax(np.diff(indices_arr) <= 0)) + 1
        raise InputError(f"{path}:{rows[bad][0]}: frame index {indices[bad]} does not increase", code="bad_trajectory")
    return Trajectory(np.stack(poses), indices_arr / rate_hz, indices_arr)


def read_tum(path: str | os.PathLike, rate_hz: float | None = None) -> Trajectory:
    """Read a TUM file. Frame indices are the line order unless ``rate_hz`` is given, then ``round(t * rate)``."""
    path = Path(path)
    rows = _parse_rows(path, (8,))
    stamps = np.array([v[0] for _, v in rows])
    if np.any(np.diff(stamps) <= 0):
        bad = int(np.argmax(np.diff(stamps) <= 0)) + 1
        raise InputError(f"{path}:{rows[bad][0]}: timestamp does not increase", code="bad_trajectory")
    q = np.array([v[4:8] for _, v in rows])
    norms = np.linalg.norm(q, axis=1)
    if np.any(np.abs(norms - 1) > 1e-2):
        bad = int(np.argmax(np.abs(norms - 1) > 1e-2))
        raise InputError(f"{path}:{rows[bad][0]}: quaternion is not unit length ({norms[bad]:.4f})",
                         code="bad_trajectory")
    T = make_transform(quaternion_to_matrix(q), np.array([v[1:4] for _, v in rows]))
    idx = np.arange(len(rows)) if rate_hz is None else np.round((stamps - stamps[0]) * rate_hz).astype(np.int64)
    return Trajectory(T, stamps, idx)


def read_json(path: str | os.PathLike) -> Trajectory:
    """Read the JSON trajectory format written by :func:`write_json`."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
        T = np.asarray(data["T_world_cam"], dtype=np.float64).reshape(-1, 4, 4)
        n = len(T)
        idx = np.asarray(data.get("frame_indices", np.arange(n)))
        stamps = np.asarray(data.get("timestamps_s", idx / 10.0))
    except (json.JSONDecodeError, KeyError, ValueError, TypeError) as exc:
        raise InputError(f"{path}: not a tgvo JSON trajectory ({exc})", code="bad_trajectory") from None
    for i in range(n):
        _check_rotation(path, i + 1, T[i, :3, :3])
    return Trajectory(T, stamps, idx)


def read_trajectory(path: str | os.PathLike, fmt: str | None = None, rate_hz: float = 10.0) -> Trajectory:
    """Read a trajectory in ``fmt`` (kitti, tum, json), guessed from the extension and column count if None."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: trajectory file not found", code="not_found")
    if fmt is None:
        fmt = guess_format(path)
    if fmt == "kitti":
        return read_kitti(path, rate_hz)
    if fmt == "tum":
        return read_tum(path)
    if fmt == "json":
        return read_json(path)
    raise InputError(f"unknown trajectory format {fmt!r} (choose from {', '.join(FORMATS)})", code="bad_format")


def guess_format(path: Path) -> str:
    """Format from the extension (.json, .tum) or else from the first data line's column count (8 = TUM)."""
    suffix = path.suffix.lower()
    if suffix == ".json":
        return "json"
    if suffix == ".tum":
        return "tum"
    with open(path, errors="replace") as fh:
        for line in fh:
            stripped = line.split("#", 1)[0].strip()
            if stripped:
                return "tum" if len(stripped.split()) == 8 else "kitti"
    return "kitti"


def write_kitti(trajectory: Trajectory, path: str | os.PathLike, with_index: bool | None = None) -> None:
    """Write KITTI poses; ``with_index`` adds the leading frame index (default: only when frames are skipped)."""
    if with_index is None:
        with_index = not np.array_equal(trajectory.frame_indices, np.arange(len(trajectory)))
    lines = []
    for idx, T in zip(trajectory.frame_indices, trajectory.T_world_cam):
        numbers = " ".join(f"{v:.9e}" for v in T[:3, :4].reshape(-1))
        lines.append(f"{idx} {numbers}" if with_index else numbers)
    atomic_write_text(Path(path), "\n".join(lines) + "\n")


def write_tum(trajectory: Trajectory, path: str | os.PathLike) -> None:
    """Write ``timestamp tx ty tz qx qy qz qw`` lines."""
    q = matrix_to_quaternion(project_to_rotation(trajectory.T_world_cam[:, :3, :3]))
    t = trajectory.positions
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    for stamp, ti, qi in zip(trajectory.timestamps_s, t, q):
        lines.append(" ".join([f"{stamp:.9f}"] + [f"{v:.9e}" for v in ti] + [f"{v:.12f}" for v in qi]))
    atomic_write_text(Path(path), "\n".join(lines) + "\n")


def write_json(trajectory: Trajectory, path: str | os.PathLike) -> None:
    """Write the JSON format (full 4x4 matrices, row-major)."""
    data = {
        "frame_indices": trajectory.frame_indices.tolist(),
        "timestamps_s": trajectory.timestamps_s.tolist(),
        "T_world_cam": trajectory.T_world_cam.reshape(len(trajectory), 16).tolist(),
    }
    atomic_write_text(Path(path), json.dumps(data))


def write_trajectory(trajectory: Trajectory, path: str | os.PathLike, fmt: str) -> None:
    """Write in ``fmt`` (kitti, tum, json)."""
    writers = {"kitti": write_kitti, "tum": write_tum, "json": write_json}
    if fmt not in writers:
        raise InputError(f"unknown trajectory format {fmt!r} (choose from {', '.join(FORMATS)})", code="bad_format")
    writers[fmt](trajectory, path)
