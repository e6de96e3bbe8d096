"""A tiny ray-cast street for the classical-VO and stationary tests (test helper, not library code).

The street is three textured planes in the world frame (x right, y down, z forward, metres): the ground at
``y = +1.65`` and two house fronts at ``x = -5`` and ``x = +7``. Each pixel's ray is intersected with the
planes and the nearest hit samples a periodic procedural texture (a 40 m tile), so any path along +z can be
rendered exactly: the images are consistent with the given ``T_world_cam`` poses by construction.
"""

from __future__ import annotations

import cv2
import numpy as np

from model.camera import StereoCalibration
from model.geometry import euler_to_matrix, make_transform
from model.sequence import StereoFrame, StereoSequence
from model.trajectory import Trajectory

TEXTURE_PX = 2048
TEXTURE_M_PER_PX = 0.02

# (normal axis, plane offset, texture axes (u, v)) for each plane, world frame.
_PLANES = ((1, 1.65, (0, 2)), (0, -5.0, (2, 1)), (0, 7.0, (2, 1)))


def make_texture(seed: int) -> np.ndarray:
    """Multi-scale noise texture ``(TEXTURE_PX, TEXTURE_PX)`` float32 in [0, 255], periodic."""
    rng = np.random.default_rng(seed)
    tex = np.zeros((TEXTURE_PX, TEXTURE_PX), np.float32)
    for cells, weight in ((16, 1.0), (64, 0.8), (256, 0.6), (512, 0.4)):
        coarse = rng.random((cells, cells)).astype(np.float32)
        tiled = np.tile(coarse, (3, 3))
        up = cv2.resize(tiled, (3 * TEXTURE_PX, 3 * TEXTURE_PX), interpolation=cv2.INTER_CUBIC)
        tex += weight * up[TEXTURE_PX:2 * TEXTURE_PX, TEXTURE_PX:2 * TEXTURE_PX]
    tex -= tex.min()
    return (tex * (230.0 / tex.max()) + 15.0).astype(np.float32)


def kitti_like_calibration(width: int = 620, height: int = 188) -> StereoCalibration:
    """KITTI 00-02 intrinsics and 0.54 m baseline, scaled to ``width x height``."""
    full = StereoCalibration(fx=718.856, fy=718.856, cx=607.19, cy=185.22, baseline_m=0.54, width=1241, height=376)
    return full if (width, height) == (1241, 376) else full.scaled_to(width, height)


class StreetRenderer:
    """Renders left/right views of the street for camera poses ``T_world_cam`` (left camera -> world)."""

    def __init__(self, calibration: StereoCalibration, seed: int = 0) -> None:
        self.calibration = calibration
        self.textures = [make_texture(seed * 10 + i) for i in range(len(_PLANES))]
        c = calibration
        u, v = np.meshgrid(np.arange(c.width, dtype=np.float64), np.arange(c.height, dtype=np.float64))
        self._rays_cam = np.stack([(u - c.cx) / c.fx, (v - c.cy) / c.fy, np.ones_like(u)], axis=-1)
        sky = np.linspace(200, 160, c.height, dtype=np.float32)[:, None]
        self._sky = np.repeat(sky, c.width, axis=1)

    def render(self, T_world_cam: np.ndarray) -> np.ndarray:
        """Gray image ``(H,W)`` float32 in [0,255] seen by a camera at ``T_world_cam``."""
        R = T_world_cam[:3, :3]
        origin = T_world_cam[:3, 3]
        rays = self._rays_cam @ R.T
        best_t = np.full(rays.shape[:2], np.inf)
        image = self._sky.copy()
        for (axis, offset, (ua, va)), tex in zip(_PLANES, self.textures):
            with np.errstate(divide="ignore", invalid="ignore"):
                t = (offset - origin[axis]) / rays[..., axis]
            hit = (t > 0.1) & (t < best_t)
            if not hit.any():
                continue
            pu = (origin[ua] + t * rays[..., ua]) / TEXTURE_M_PER_PX
            pv = (origin[va] + t * rays[..., va]) / TEXTURE_M_PER_PX
            pu = np.where(hit, np.mod(pu, TEXTURE_PX), 0).astype(np.float32)
            pv = np.where(hit, np.mod(pv, TEXTURE_PX), 0).astype(np.float32)
            sample = cv2.remap(tex, pu, pv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
            image = np.where(hit, sample, image)
            best_t = np.where(hit, t, best_t)
        return image

    def stereo(self, T_world_cam: np.ndarray, noise_std: float = 0.0, gain: float = 1.0,
               rng: np.random.Generator | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Left and right ``(H,W,3)`` uint8 RGB images; optional Gaussian noise (grey levels) and gain."""
        out = []
        for T in (T_world_cam, T_world_cam @ self.calibration.T_left_right):
            img = self.render(T) * gain
            if noise_std > 0:
                img = img + (rng or np.random.default_rng()).normal(0, noise_std, img.shape)
            gray = np.clip(np.rint(img), 0, 255).astype(np.uint8)
            out.append(np.repeat(gray[:, :, None], 3, axis=2))
        return out[0], out[1]


def street_path(frames: int, speed_m: float = 1.0, stop: tuple[int, int] | None = None, seed: int = 0) -> np.ndarray:
    """Poses ``T_world_cam (frames,4,4)`` of a camera driving along +z with gentle sway and yaw.

    ``stop = (first, count)`` holds the camera still for ``count`` frames starting at frame ``first``
    (speed ramps down over the 5 frames before and up over the 5 after).
    """
    rng = np.random.default_rng(seed)
    phase = rng.uniform(0, 2 * np.pi, 3)
    speeds = np.full(frames, speed_m)
    if stop is not None:
        first, count = stop
        for k in range(5):
            f = (k + 1) / 6
            if 0 <= first - 5 + k < frames:
                speeds[first - 5 + k] = speed_m * (1 - f)
            if 0 <= first + count + k < frames:
                speeds[first + count + k] = speed_m * f
        speeds[first:first + count] = 0.0
    s = np.concatenate([[0.0], np.cumsum(speeds[1:])])
    x = 0.8 * np.sin(s / 25.0 + phase[0])
    x -= x[0]
    y = 0.05 * np.sin(s / 9.0 + phase[1])
    y -= y[0]
    yaw = 0.8 / 25.0 * np.cos(s / 25.0 + phase[0])  # heading follows the sway (dx/ds)
    pitch = 0.01 * np.sin(s / 13.0 + phase[2])
    poses = np.empty((frames, 4, 4))
    for i in range(frames):
        poses[i] = make_transform(euler_to_matrix([pitch[i], yaw[i], 0.0]), [x[i], y[i], s[i]])
    return np.linalg.inv(poses[0]) @ poses


def street_sequence(frames: int, width: int = 620, height: int = 188, speed_m: float = 1.0,
                    stop: tuple[int, int] | None = None, seed: int = 0, noise_std: float = 1.0,
                    replace: dict[int, tuple[np.ndarray, np.ndarray]] | None = None) -> StereoSequence:
    """A rendered :class:`StereoSequence` of the street with ground truth (10 Hz).

    ``replace`` maps frame numbers to ``(left, right)`` image pairs that stand in for the rendered ones
    (for degenerate-frame tests). Frames are rendered once and kept in memory (tests are short).
    """
    calib = kitti_like_calibration(width, height)
    poses = street_path(frames, speed_m, stop, seed)
    renderer = StreetRenderer(calib, seed)
    rng = np.random.default_rng(seed + 1000)
    pairs = [renderer.stereo(T, noise_std=noise_std, rng=rng) for T in poses]
    for i, pair in (replace or {}).items():
        pairs[i] = pair
    stamps = np.arange(frames) / 10.0

    def open_frames():
        for i, (left, right) in enumerate(pairs):
            yield StereoFrame(i, float(stamps[i]), left, right)

    gt = Trajectory(poses, stamps, np.arange(frames))
    return StereoSequence(calib, open_frames, frames, gt, name=f"street-{seed}")
