"""Photometric conditions over time: exposure changes, moving cloud shadows, sun dimming, sensor noise.

Lighting modes (``lighting`` argument of :func:`parse_lighting`), joined with ``+``:
  * ``static``: constant sun and exposure (brightness constancy holds exactly up to filtering);
  * ``exposure``: the camera's global gain drifts smoothly (about +-25 %) with occasional auto-exposure
    steps, identical for the left and right image of a frame;
  * ``shadows``: cloud shadows drift across the street with the wind and the sun dims and brightens as
    clouds pass (the Malaga-style illumination change);
  * ``all``: ``exposure+shadows``.
Sensor noise is separate: ``noise`` is the standard deviation (in [0, 1] intensity units) of Gaussian
noise scaled by ``0.5 + intensity``, drawn independently per pixel, image and frame from the seed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from model.errors import InputError

LIGHTING_MODES = ("static", "exposure", "shadows", "all")


@dataclass(frozen=True)
class FramePhotometry:
    """The photometric state of one frame.

    Attributes:
        gain: global exposure factor applied to both images.
        sun_scale: direct sunlight factor (1 = full sun).
        shadows: whether cloud shadows are drawn.
        shadow_offset_m: drift of the cloud-shadow pattern (metres, map x and z).
        cloud_offset_m: drift of the sky's clouds (arbitrary sky units).
        noise_std: sensor noise standard deviation.
    """

    gain: float = 1.0
    sun_scale: float = 1.0
    shadows: bool = False
    shadow_offset_m: tuple[float, float] = (0.0, 0.0)
    cloud_offset_m: tuple[float, float] = (0.0, 0.0)
    noise_std: float = 0.0


def parse_lighting(lighting: str) -> frozenset[str]:
    """The set of effects in a lighting string (see module doc); raises InputError for unknown words."""
    words = {w.strip().lower() for w in str(lighting).split("+") if w.strip()}
    unknown = words - set(LIGHTING_MODES)
    if unknown or not words:
        raise InputError(f"unknown lighting {lighting!r}: use {', '.join(LIGHTING_MODES)} joined with '+'",
                         code="bad_lighting")
    effects = set()
    if "all" in words:
        effects |= {"exposure", "shadows"}
    effects |= words & {"exposure", "shadows"}
    return frozenset(effects)


class PhotometrySchedule:
    """Deterministic per-frame photometry for a lighting mode, a seed and the preset's wind."""

    def __init__(self, lighting: str, seed: int, noise_std: float, wind_mps: tuple[float, float]) -> None:
        self.effects = parse_lighting(lighting)
        if not np.isfinite(noise_std) or noise_std < 0:
            raise InputError(f"noise must be a non-negative number, got {noise_std!r}", code="bad_noise")
        self.noise_std = float(noise_std)
        self.wind = wind_mps
        rng = np.random.default_rng([seed, 303])
        self._freqs = rng.uniform(0.02, 0.25, size=(2, 5))   # Hz
        self._phases = rng.uniform(0, 2 * np.pi, size=(2, 5))
        self._steps = np.sort(rng.uniform(0, 600.0, size=40))  # auto-exposure step times (s)
        self._step_sizes = rng.uniform(-0.15, 0.15, size=40)

    def _smooth(self, k: int, t: float) -> float:
        """A smooth random signal in about [-1, 1]."""
        return float(np.mean(np.sin(2 * np.pi * self._freqs[k] * t + self._phases[k])) * 1.6)

    def at(self, time_s: float) -> FramePhotometry:
        """The photometry at ``time_s`` seconds from the first frame."""
        gain, sun = 1.0, 1.0
        if "exposure" in self.effects:
            steps = self._step_sizes[self._steps <= time_s].sum()
            gain = float(np.exp(0.2 * self._smooth(0, time_s) + np.clip(steps, -0.3, 0.3)))
        shadows = "shadows" in self.effects
        if shadows:
            sun = float(np.clip(0.75 + 0.35 * self._smooth(1, time_s), 0.3, 1.0))
        off = (self.wind[0] * time_s, self.wind[1] * time_s) if shadows else (0.0, 0.0)
        clouds = (0.02 * time_s, 0.01 * time_s)
        return FramePhotometry(gain, sun, shadows, off, clouds, self.noise_std)
