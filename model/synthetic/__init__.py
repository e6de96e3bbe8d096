"""Synthetic stereo driving sequences with exact ground truth.

A procedural street (road with markings, sidewalks, facades, parked cars, poles, signs, hedges, trees,
sky) is built along a random road (:func:`make_world`); a KITTI-like drive along it is planned
(:mod:`model.synthetic.motion`); frames are ray cast on demand (:func:`render_frame`), giving per pixel
colour, metric depth, disparity and optical flow to the next frame.

Quick use::

    from model.synthetic import make_sequence, make_scenario
    seq = make_sequence("kitti-like", frames=100, seed=0, size=(256, 512))   # a streaming StereoSequence
    scenario = make_scenario("kitti-like", frames=100, seed=0, size=(256, 512))
    view = scenario.render(10)           # RenderedView: left, right, depth_m, disparity_px, flow_px, ...

Arguments shared by :func:`make_sequence` and :func:`make_scenario`:
  * ``preset``: ``"kitti-like"`` (1241x376, fx 718.856, baseline 0.54 m) or ``"malaga-like"`` (1024x768,
    fx 795.1, baseline 0.12 m); see :mod:`model.synthetic.presets`.
  * ``size``: ``(H, W)`` to render smaller (or larger); intrinsics are scaled with
    :meth:`StereoCalibration.scaled_to`.
  * ``stops``: ``"auto"`` (default), ``"none"``, ``"START:DURATION,..."`` in seconds or a list of
    ``(start_s, duration_s)`` pairs; see :mod:`model.synthetic.motion`.
  * ``lighting``: ``"static"``, ``"exposure"``, ``"shadows"``, ``"all"`` or ``+``-joined; ``None`` takes the
    preset's default; see :mod:`model.synthetic.photometric`.
  * ``noise``: sensor noise std in [0, 1] units; ``None`` takes the preset's default.
  * ``suspension``: pitch/roll of the rig from accelerations and road vibration.

Ground truth: ``T_world_cam`` of the left camera with the first frame at the identity, 10 Hz stamps.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, replace

import numpy as np

from model.camera import StereoCalibration
from model.errors import InputError
from model.geometry import se3_inverse
from model.sequence import StereoFrame, StereoSequence
from model.synthetic.motion import Drive, MotionConfig, drive_length_m, plan_drive
from model.synthetic.photometric import FramePhotometry, PhotometrySchedule
from model.synthetic.presets import PRESETS, Preset, get_preset, preset_calibration
from model.synthetic.render import RenderedView, Renderer
from model.synthetic.scene import World, make_world, with_origin
from model.trajectory import Trajectory

__all__ = [
    "PRESETS", "Preset", "World", "Drive", "RenderedView", "Scenario", "MotionConfig", "FramePhotometry",
    "make_world", "make_scenario", "make_sequence", "render_frame", "get_preset", "preset_calibration",
]

VIEW_MARGIN_M = 350.0  # road beyond the drive's end, so the last frames still look down a populated street


@dataclass
class Scenario:
    """A world, a drive through it and the rendering setup: everything needed to render any frame.

    Attributes:
        world: the street, with ``T_map_world`` at the drive's first camera.
        drive: the planned drive (poses in the map frame, speeds, stops).
        ground_truth: ``Trajectory`` of the left camera's ``T_world_cam`` (first frame = identity).
        calibration: the stereo rig at the requested size.
        photometry: per-frame photometric schedule.
        preset, seed, lighting: what it was built from.
        recipe: the :func:`make_scenario` arguments that rebuild it (worker processes use it).
    """

    world: World
    drive: Drive
    ground_truth: Trajectory
    calibration: StereoCalibration
    photometry: PhotometrySchedule
    preset: Preset
    seed: int
    lighting: str
    recipe: dict
    _renderer: Renderer | None = None

    @property
    def frames(self) -> int:
        """Number of frames."""
        return len(self.ground_truth)

    @property
    def renderer(self) -> Renderer:
        """The cached :class:`Renderer` for this world and calibration."""
        if self._renderer is None:
            self._renderer = Renderer(self.world, self.calibration)
        return self._renderer

    def render(self, index: int, with_flow: bool = True) -> RenderedView:
        """Render frame ``index``; with ``with_flow`` (and a next frame) add the flow to frame ``index + 1``."""
        if not 0 <= index < self.frames:
            raise IndexError(f"frame {index} outside 0..{self.frames - 1}")
        T = self.drive.T_map_cam
        nxt = T[index + 1] if with_flow and index + 1 < self.frames else None
        phot = self.photometry.at(float(self.drive.timestamps_s[index]))
        return self.renderer.render(T[index], phot, nxt, noise_seed=(self.seed, 404, index))

    def iter_frames(self) -> Iterator[StereoFrame]:
        """Render all frames in order as :class:`StereoFrame` s (lazily)."""
        for i in range(self.frames):
            view = self.render(i, with_flow=False)
            yield StereoFrame(i, float(self.ground_truth.timestamps_s[i]), view.left, view.right)

    def sequence(self) -> StereoSequence:
        """A streaming :class:`StereoSequence` of this scenario (frames render when iterated)."""
        info = {
            "source": "synthetic",
            "preset": self.preset.name,
            "seed": self.seed,
            "lighting": self.lighting,
            "noise": self.photometry.noise_std,
            "stops": [list(s) for s in self.drive.stops],
            "stationary_frames": np.flatnonzero(self.drive.stationary).tolist(),
            "path_length_m": self.ground_truth.path_length_m(),
        }
        return StereoSequence(self.calibration, self.iter_frames, self.frames, self.ground_truth,
                              name=f"synthetic-{self.preset.name}-seed{self.seed}", info=info)


def make_scenario(preset: str = "kitti-like", frames: int = 100, seed: int = 0,
                  size: tuple[int, int] | None = None, stops="auto", lighting: str | None = None,
                  noise: float | None = None, suspension: bool = True,
                  motion: MotionConfig | None = None) -> Scenario:
    """Build a world and a drive of ``frames`` frames at 10 Hz (see the module doc for the arguments)."""
    if not isinstance(seed, (int, np.integer)) or seed < 0:
        raise InputError(f"seed must be a non-negative integer, got {seed!r}", code="bad_seed")
    recipe = dict(preset=preset, frames=frames, seed=seed, size=size, stops=stops, lighting=lighting, noise=noise,
                  suspension=suspension, motion=motion)
    p = get_preset(preset)
    calib = preset_calibration(preset, size)
    config = replace(motion or MotionConfig(), suspension=suspension)
    world = make_world(p, seed, drive_length_m(frames, config) + VIEW_MARGIN_M)
    drive = plan_drive(world.road, world.terrain, frames, config, stops, seed)
    T_map_world = drive.T_map_cam[0]
    world = with_origin(world, T_map_world)
    T_world_cam = se3_inverse(T_map_world)[None] @ drive.T_map_cam
    T_world_cam[0] = np.eye(4)
    gt = Trajectory(T_world_cam, drive.timestamps_s, np.arange(frames))
    lighting = p.default_lighting if lighting is None else lighting
    noise = p.default_noise if noise is None else float(noise)
    schedule = PhotometrySchedule(lighting, seed, noise, p.lighting.shadow_speed_mps)
    return Scenario(world, drive, gt, calib, schedule, p, seed, lighting, recipe)


def make_sequence(preset: str = "kitti-like", frames: int = 100, seed: int = 0,
                  size: tuple[int, int] | None = None, stops="auto", lighting: str | None = None,
                  noise: float | None = None, suspension: bool = True, workers: int = 1,
                  motion: MotionConfig | None = None) -> StereoSequence:
    """A streaming synthetic :class:`StereoSequence` with ``ground_truth`` and calibration set.

    Frames render lazily while iterating (well under 0.1 s of CPU per pair at 256x512, about 0.3 s at 1241x376);
    ``workers > 1`` renders them in that many processes (same frames, in order). See the module doc for
    the other arguments; :func:`make_scenario` gives the same drive with access to depth and flow.
    """
    scenario = make_scenario(preset, frames, seed, size, stops, lighting, noise, suspension, motion)
    if workers <= 1:
        return scenario.sequence()
    from model.synthetic.parallel import parallel_sequence

    return parallel_sequence(scenario, workers)


def render_frame(world: World, T_world_cam: np.ndarray, calibration: StereoCalibration,
                 T_world_cam_next: np.ndarray | None = None, photometry: FramePhotometry | None = None,
                 noise_seed: tuple[int, ...] = (0,)) -> RenderedView:
    """Render the stereo pair seen by a left camera at ``T_world_cam`` (camera -> world frame of ``world``).

    ``T_world_cam_next`` adds the optical flow to that pose. ``photometry`` defaults to static lighting
    without noise. For many frames prefer :class:`Scenario` (it caches the renderer).
    """
    T_map_cam = world.T_map_world @ np.asarray(T_world_cam, dtype=np.float64)
    nxt = None if T_world_cam_next is None else world.T_map_world @ np.asarray(T_world_cam_next, dtype=np.float64)
    return Renderer(world, calibration).render(T_map_cam, photometry or FramePhotometry(), nxt, noise_seed)
