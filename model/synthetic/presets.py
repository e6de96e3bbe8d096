"""Named looks of the synthetic world: camera rig, street style, lighting and sensor defaults.

* ``kitti-like``: 1241x376 colour pair, fx = fy = 718.856, baseline 0.54 m (KITTI odometry 00-02);
  central-European street: brick and plaster facades, green trees, soft light, static by default.
* ``malaga-like``: 1024x768 pair, fx = fy = 795.1, baseline 0.12 m (Malaga urban, Bumblebee rig);
  southern street: whitewashed and ochre plaster, narrow setbacks, dense parking, a high hard sun and
  moving cloud shadows by default (``lighting="shadows"``).

Any preset renders smaller on request with :meth:`StereoCalibration.scaled_to`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from model.camera import StereoCalibration
from model.errors import InputError


def _jitter(rng: np.random.Generator, rgb, amount: float) -> tuple[float, float, float]:
    c = np.clip(np.asarray(rgb, dtype=float) * (1.0 + rng.uniform(-amount, amount, 3)), 0.02, 0.98)
    return float(c[0]), float(c[1]), float(c[2])


@dataclass(frozen=True)
class Look:
    """Palettes and densities of the street. Colours are linear RGB albedos in [0, 1]."""

    brick_colours: tuple = ((0.55, 0.25, 0.18), (0.62, 0.36, 0.24), (0.45, 0.22, 0.2), (0.68, 0.5, 0.38))
    plaster_colours: tuple = ((0.8, 0.76, 0.66), (0.7, 0.72, 0.68), (0.85, 0.8, 0.6), (0.6, 0.62, 0.66),
                              (0.78, 0.66, 0.56))
    car_colours: tuple = ((0.8, 0.8, 0.82), (0.1, 0.1, 0.12), (0.55, 0.06, 0.05), (0.12, 0.2, 0.45),
                          (0.5, 0.52, 0.55), (0.85, 0.85, 0.8), (0.2, 0.35, 0.22))
    crown_colour: tuple = (0.22, 0.38, 0.12)
    hedge_colour: tuple = (0.18, 0.34, 0.1)
    wall_colour: tuple = (0.6, 0.58, 0.54)
    trunk_colour: tuple = (0.3, 0.22, 0.15)
    pole_rgb: tuple = (0.45, 0.47, 0.5)
    sign_colours: tuple = ((0.75, 0.1, 0.08), (0.1, 0.25, 0.7), (0.9, 0.75, 0.1))
    asphalt: tuple = (0.26, 0.26, 0.27)
    sidewalk: tuple = (0.55, 0.53, 0.5)
    verge: tuple = (0.3, 0.36, 0.18)
    marking: tuple = (0.85, 0.85, 0.82)
    brick_prob: float = 0.5
    floors: tuple = (2, 6)
    max_setback_m: float = 5.0
    lot_gap_prob: float = 0.12
    car_prob: float = 0.55
    tree_prob: float = 0.45
    sky_horizon: tuple = (0.78, 0.84, 0.9)
    sky_zenith: tuple = (0.35, 0.52, 0.8)
    cloud_cover: float = 0.55

    def facade_rgb(self, rng, brick: bool):
        palette = self.brick_colours if brick else self.plaster_colours
        return _jitter(rng, palette[int(rng.integers(len(palette)))], 0.12)

    def car_rgb(self, rng):
        return _jitter(rng, self.car_colours[int(rng.integers(len(self.car_colours)))], 0.08)

    def crown_rgb(self, rng):
        return _jitter(rng, self.crown_colour, 0.25)

    def hedge_rgb(self, rng):
        return _jitter(rng, self.hedge_colour, 0.2)

    def wall_rgb(self, rng):
        return _jitter(rng, self.wall_colour, 0.15)

    def trunk_rgb(self, rng):
        return _jitter(rng, self.trunk_colour, 0.2)

    def sign_rgb(self, rng):
        return self.sign_colours[int(rng.integers(len(self.sign_colours)))]


@dataclass(frozen=True)
class Lighting:
    """Sun and sky. ``sun_dir`` points from the scene towards the sun in the map frame (y down)."""

    sun_dir: tuple = (0.45, -0.75, 0.48)
    sun: float = 0.75
    ambient: float = 0.45
    shadow_depth: float = 0.55     # fraction of direct light a cloud shadow removes
    shadow_speed_mps: tuple = (3.0, 1.5)


@dataclass(frozen=True)
class Preset:
    """A named configuration: camera rig, look, lighting, defaults for lighting mode and sensor noise."""

    name: str
    calibration: StereoCalibration
    look: Look = field(default_factory=Look)
    lighting: Lighting = field(default_factory=Lighting)
    default_lighting: str = "static"
    default_noise: float = 0.004
    max_grade: float = 0.05


PRESETS: dict[str, Preset] = {
    "kitti-like": Preset(
        name="kitti-like",
        calibration=StereoCalibration(fx=718.856, fy=718.856, cx=607.1928, cy=185.2157, baseline_m=0.54,
                                      width=1241, height=376),
    ),
    "malaga-like": Preset(
        name="malaga-like",
        calibration=StereoCalibration(fx=795.11588, fy=795.11588, cx=517.12973, cy=395.59665, baseline_m=0.12,
                                      width=1024, height=768),
        look=Look(
            brick_colours=((0.72, 0.52, 0.36), (0.66, 0.45, 0.3)),
            plaster_colours=((0.93, 0.92, 0.88), (0.9, 0.78, 0.52), (0.86, 0.7, 0.5), (0.95, 0.9, 0.8),
                             (0.8, 0.55, 0.4)),
            crown_colour=(0.16, 0.3, 0.1),
            hedge_colour=(0.2, 0.3, 0.12),
            wall_colour=(0.85, 0.82, 0.74),
            asphalt=(0.3, 0.29, 0.28),
            sidewalk=(0.66, 0.6, 0.52),
            verge=(0.5, 0.42, 0.3),
            brick_prob=0.15,
            floors=(2, 7),
            max_setback_m=2.0,
            lot_gap_prob=0.08,
            car_prob=0.75,
            tree_prob=0.35,
            sky_horizon=(0.75, 0.83, 0.92),
            sky_zenith=(0.25, 0.45, 0.85),
            cloud_cover=0.3,
        ),
        lighting=Lighting(sun_dir=(-0.35, -0.85, 0.4), sun=1.0, ambient=0.32, shadow_depth=0.7,
                          shadow_speed_mps=(4.0, -2.0)),
        default_lighting="shadows",
        default_noise=0.006,
        max_grade=0.06,
    ),
}


def get_preset(name: str) -> Preset:
    """The preset called ``name``; raises InputError naming the choices otherwise."""
    try:
        return PRESETS[name]
    except KeyError:
        raise InputError(f"unknown synthetic preset {name!r} (choose from {', '.join(PRESETS)})",
                         code="bad_preset") from None


def preset_calibration(name: str, size: tuple[int, int] | None = None) -> StereoCalibration:
    """The rig of preset ``name``, scaled to ``size = (H, W)`` pixels when given."""
    calib = get_preset(name).calibration
    if size is None:
        return calib
    h, w = (int(v) for v in size)
    if h < 8 or w < 8 or h > 4 * calib.height or w > 4 * calib.width:
        raise InputError(f"image size {h}x{w} is out of range for preset {name!r}", code="bad_size")
    return calib.scaled_to(w, h)
