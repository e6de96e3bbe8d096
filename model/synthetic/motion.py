"""KITTI-like vehicle motion along the road: speed profile with stops, and the stereo rig's poses.

The vehicle drives in the right lane of the road at 10 Hz frames. Its speed follows random cruise targets
(up to ``max_speed_mps``) with bounded acceleration, slows for bends (bounded lateral acceleration) and
comes to rest for the requested stops. The camera rig is rigidly mounted ``camera_height_m`` above the
road, looking along the driving direction, tilted with the terrain; the optional suspension adds pitch
from longitudinal acceleration, roll from lateral acceleration and small speed-dependent vibration, all of
which vanish while the vehicle stands still: from 0.4 s after a stop begins until it ends the camera pose
is exactly constant.

Stops format (``stops`` argument of :func:`plan_drive`):
  * ``"none"`` or ``[]``: no stops;
  * ``"auto"``: random stops, about one per 40 s of driving, each 2-8 s long (never in the first 3 s);
  * a list of ``(start_s, duration_s)`` pairs, or the string ``"START:DURATION,START:DURATION"``: the
    vehicle is at rest from ``start_s`` to ``start_s + duration_s`` (seconds from the first frame), braking
    at up to ``brake_mps2`` beforehand. E.g. ``"5:20"`` waits 20 s at a light from t = 5 s.
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass, field

import numpy as np

from model.errors import InputError
from model.geometry import axis_angle_to_matrix, make_transform
from model.synthetic.road import Road, Terrain

FRAME_RATE_HZ = 10.0
_SUBSTEPS = 10  # integration steps per frame


@dataclass(frozen=True)
class MotionConfig:
    """Driving style.

    Attributes:
        max_speed_mps: cruise targets are drawn up to this speed (m/s).
        min_speed_mps: lowest cruise target (m/s).
        accel_mps2, brake_mps2: bounds on speeding up / slowing down (m/s^2).
        lateral_mps2: bound on lateral acceleration in bends (m/s^2), limits the speed there.
        lane_offset_m: lateral position of the vehicle, metres right of the centreline.
        camera_height_m: optical centre above the road surface (m).
        suspension: add pitch/roll from accelerations and vibration.
        pitch_per_mps2, roll_per_mps2: suspension gains (radians per m/s^2).
        vibration_rad: amplitude of speed-dependent vibration at 15 m/s (radians).
        start_speed_mps: speed at the first frame.
    """

    max_speed_mps: float = 15.0
    min_speed_mps: float = 5.0
    accel_mps2: float = 1.5
    brake_mps2: float = 2.5
    lateral_mps2: float = 3.0
    lane_offset_m: float = 1.8
    camera_height_m: float = 1.65
    suspension: bool = True
    pitch_per_mps2: float = 0.004
    roll_per_mps2: float = 0.003
    vibration_rad: float = 0.0015
    start_speed_mps: float = 6.0


@dataclass
class Drive:
    """A planned drive of ``frames`` frames at 10 Hz.

    Attributes:
        T_map_cam: ``(N,4,4)`` left-camera poses in the map frame (camera -> map).
        timestamps_s: ``(N,)`` seconds, ``index / 10``.
        s_m: ``(N,)`` centreline arc length at each frame (metres).
        speed_mps: ``(N,)`` vehicle speed (m/s).
        stationary: ``(N,)`` bool, True where the pose equals the previous frame's exactly.
        stops: the stop windows used, ``[(start_s, duration_s), ...]``.
    """

    T_map_cam: np.ndarray
    timestamps_s: np.ndarray
    s_m: np.ndarray
    speed_mps: np.ndarray
    stationary: np.ndarray
    stops: list[tuple[float, float]] = field(default_factory=list)


def parse_stops(stops, frames: int, rng: np.random.Generator) -> list[tuple[float, float]]:
    """Normalise the ``stops`` argument (see module doc) to a sorted list of ``(start_s, duration_s)``."""
    duration = frames / FRAME_RATE_HZ
    if stops is None or (isinstance(stops, str) and stops.strip().lower() in ("none", "")):
        return []
    if isinstance(stops, str) and stops.strip().lower() == "auto":
        out = []
        t = float(rng.uniform(8.0, 30.0))
        while t < duration - 2.0:
            length = float(rng.uniform(2.0, 8.0))
            out.append((t, length))
            t += length + float(rng.uniform(20.0, 60.0))
        return out
    if isinstance(stops, str):
        pairs = []
        for k, item in enumerate(stops.split(",")):
            parts = item.strip().split(":")
            try:
                if len(parts) != 2:
                    raise ValueError
                pairs.append((float(parts[0]), float(parts[1])))
            except ValueError:
                raise InputError(f"stops entry {k + 1} {item.strip()!r} is not START:DURATION in seconds "
                                 "(e.g. '5:20,40:3')", code="bad_stops") from None
        stops = pairs
    out = []
    for k, pair in enumerate(stops):
        try:
            start, length = (float(v) for v in pair)
        except (TypeError, ValueError):
            raise InputError(f"stops entry {k + 1} {pair!r} is not a (start_s, duration_s) pair",
                             code="bad_stops") from None
        if not (np.isfinite(start) and np.isfinite(length)) or start < 0 or length <= 0:
            raise InputError(f"stops entry {k + 1} {pair!r}: need start >= 0 and duration > 0 seconds",
                             code="bad_stops")
        out.append((start, length))
    out.sort()
    for (a0, l0), (a1, _) in zip(out, out[1:]):
        if a1 < a0 + l0:
            raise InputError(f"stops overlap: ({a0}, {l0}) and the one starting at {a1}", code="bad_stops")
    return out


def _speed_limit_profile(road: Road, config: MotionConfig, step_m: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Allowed speed vs centreline arc length: the bend limit, with braking distance taken into account."""
    s = np.arange(0.0, road.length + step_m, step_m)
    _, _, _, kappa = road.pose(np.minimum(s, road.length))
    radius = np.where(np.abs(kappa) > 1e-9, 1.0 / np.maximum(np.abs(kappa), 1e-9), np.inf)
    v_bend = np.minimum(np.sqrt(config.lateral_mps2 * radius), config.max_speed_mps)
    v = v_bend.copy()
    for i in range(len(v) - 2, -1, -1):  # reach each bend's limit by braking beforehand
        v[i] = min(v[i], np.sqrt(v[i + 1] ** 2 + 2.0 * config.brake_mps2 * step_m))
    return s, v


def plan_speed(road: Road, frames: int, config: MotionConfig, stops: list[tuple[float, float]],
               rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Integrate the speed profile; returns per-substep ``(s_m, speed_mps)`` arrays of length ``frames*10 - 9``."""
    dt = 1.0 / (FRAME_RATE_HZ * _SUBSTEPS)
    n = (frames - 1) * _SUBSTEPS + 1
    s_grid, v_grid = _speed_limit_profile(road, config)
    starts = [p.s0 for p in road.pieces]
    kappas = [p.kappa for p in road.pieces]
    s = np.zeros(n)
    v = np.zeros(n)
    speed = min(config.start_speed_mps, config.max_speed_mps)
    target = float(rng.uniform(config.min_speed_mps, config.max_speed_mps))
    next_change = float(rng.uniform(4.0, 12.0))
    jerk = 3.0  # m/s^3
    pos = 0.0
    accel = 0.0
    for i in range(n):
        t = i * dt
        if t >= next_change:
            target = float(rng.uniform(config.min_speed_mps, config.max_speed_mps))
            next_change = t + float(rng.uniform(4.0, 12.0))
        want = min(target, float(np.interp(pos, s_grid, v_grid)))
        in_stop = False
        stop_cap = np.inf
        for start, length in stops:
            if start <= t < start + length:
                in_stop = True
            elif t < start:  # brake in time: speed <= brake * time-to-stop, which reaches 0 at the start
                stop_cap = min(stop_cap, config.brake_mps2 * (start - t))
        if in_stop:
            speed = 0.0
            accel = 0.0
        else:
            want = min(want, stop_cap)
            desired = float(np.clip(0.8 * (want - speed), -config.brake_mps2, config.accel_mps2))
            accel += float(np.clip(desired - accel, -jerk * dt, jerk * dt))
            speed = min(max(speed + accel * dt, 0.0), stop_cap)
        s[i] = pos
        v[i] = speed
        # the centreline advances slower than the vehicle outside a bend, faster inside
        kappa = kappas[bisect.bisect_right(starts, pos) - 1]
        pos += speed * dt / max(1.0 - kappa * config.lane_offset_m, 0.2)
    if s[-1] > road.length:
        raise ValueError(f"road of {road.length:.0f} m is too short for this drive ({s[-1]:.0f} m)")
    return s, v


def _rig_rotation(forward: np.ndarray, up: np.ndarray) -> np.ndarray:
    """Rotations ``(N,3,3)`` camera -> map with camera z along ``forward`` (made orthogonal to ``up``), y = -up."""
    y = -up / np.linalg.norm(up, axis=-1, keepdims=True)
    z = forward - np.sum(forward * y, axis=-1, keepdims=True) * y
    z /= np.linalg.norm(z, axis=-1, keepdims=True)
    x = np.cross(y, z)
    return np.stack([x, y, z], axis=-1)


def plan_drive(road: Road, terrain: Terrain, frames: int, config: MotionConfig, stops, seed: int) -> Drive:
    """Plan ``frames`` frames of driving along ``road`` over ``terrain``; see the module doc for ``stops``."""
    if frames < 1:
        raise InputError(f"frames must be >= 1, got {frames}", code="bad_frames")
    rng = np.random.default_rng([seed, 101])
    stop_list = parse_stops(stops, frames, rng)
    s_sub, v_sub = plan_speed(road, frames, config, stop_list, rng)
    dt = 1.0 / (FRAME_RATE_HZ * _SUBSTEPS)
    # accelerations for the suspension, smoothed over a finite window (settles exactly after a stop)
    a_long = np.gradient(v_sub, dt) if len(v_sub) > 1 else np.zeros_like(v_sub)
    a_long[v_sub == 0] = 0.0
    _, _, _, kappa = road.pose(s_sub)
    a_lat = v_sub**2 * kappa
    window = 41  # causal 0.4 s box filter of the raw acceleration: the body lags and settles in finite time
    kernel = np.ones(window) / window
    a_long = np.convolve(a_long, kernel, mode="full")[: len(a_long)]
    a_lat = np.convolve(a_lat, kernel, mode="full")[: len(a_lat)]

    idx = np.arange(frames) * _SUBSTEPS
    s = s_sub[idx]
    v = v_sub[idx]
    x, z, theta = road.offset_point(s, np.full_like(s, config.lane_offset_m))
    y_ground = terrain.height_y(x, z)
    up = terrain.normal_up(x, z)
    forward = np.stack([np.sin(theta), np.zeros_like(theta), np.cos(theta)], axis=-1)
    R = _rig_rotation(forward, up)
    if config.suspension:
        # vibration: a fixed bump pattern along the road, scaled by speed (zero when standing still)
        bump_rng = np.random.default_rng([seed, 202])
        freqs = bump_rng.uniform(0.2, 1.5, size=(2, 4))  # cycles per metre of road
        phases = bump_rng.uniform(0, 2 * np.pi, size=(2, 4))
        vib = np.stack([np.sin(2 * np.pi * freqs[k][:, None] * s[None, :] + phases[k][:, None]).mean(axis=0)
                        for k in range(2)])
        scale = config.vibration_rad * np.minimum(v / 15.0, 1.5)
        # camera axes: x right, y down, z forward. A positive angle about x lifts the nose, so braking
        # (a_long < 0) dips it; a positive angle about z lowers the right side, so the body leaning out of
        # a right turn (a_lat > 0, centre on the right) is a negative roll.
        pitch = config.pitch_per_mps2 * a_long[idx] + scale * vib[0]
        roll = -config.roll_per_mps2 * a_lat[idx] + scale * vib[1]
        R_pitch = axis_angle_to_matrix(np.stack([pitch, np.zeros_like(pitch), np.zeros_like(pitch)], -1))
        R_roll = axis_angle_to_matrix(np.stack([np.zeros_like(roll), np.zeros_like(roll), roll], -1))
        R = R @ R_roll @ R_pitch
    centre = np.stack([x, y_ground, z], axis=-1) + config.camera_height_m * up
    T = make_transform(R, centre)
    stationary = np.zeros(frames, dtype=bool)
    if frames > 1:
        stationary[1:] = np.all(T[1:] == T[:-1], axis=(1, 2))
    return Drive(T, idx / (FRAME_RATE_HZ * _SUBSTEPS), s, v, stationary, stop_list)


def drive_length_m(frames: int, config: MotionConfig) -> float:
    """An upper bound on the centreline length a drive of ``frames`` frames can need (metres)."""
    return (frames / FRAME_RATE_HZ) * config.max_speed_mps * 1.25 + 50.0
