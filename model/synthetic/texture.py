"""Band-limited procedural textures for the synthetic world.

Two tools keep the rendered images free of aliasing, so that warping one view into another with the true
geometry reproduces it closely:

* :class:`MipTexture`: a tileable single-channel noise image baked once per world from random Fourier
  phases (so it tiles exactly), with a corner-aligned mip pyramid (tent filter, then every second texel).
  Sampling is trilinear: the level is chosen from the pixel's footprint on the surface, so detail finer
  than a pixel is averaged away, and the result is continuous in position and in level of detail.
* :func:`pulse`: the exact box-filtered value of a periodic 0/1 stripe pattern (road markings, mortar
  joints, window grids), integrated analytically over the pixel footprint.

Coordinates are surface coordinates in metres; footprints are the side of the pixel's footprint on the
surface in metres along that coordinate. All arrays are float32 for speed.
"""

from __future__ import annotations

import numpy as np


class MipTexture:
    """A tileable noise texture of ``period_m`` metres with a trilinear mip-mapped lookup.

    Attributes:
        period_m: side of one tile in metres (the texture repeats with this period along u and v).
        size: texels per side at level 0 (a power of two).
        levels: number of mip levels (level l has ``size >> l`` texels per side).
    """

    def __init__(self, image: np.ndarray, period_m: float) -> None:
        image = np.asarray(image, dtype=np.float32)
        size = image.shape[0]
        if image.shape != (size, size) or size & (size - 1):
            raise ValueError(f"texture must be square with a power-of-two side, got {image.shape}")
        self.period_m = float(period_m)
        self.size = size
        pyramid = [image]
        while pyramid[-1].shape[0] > 1:
            pyramid.append(_downsample2(pyramid[-1]))
        self.levels = len(pyramid)
        self._flat = np.concatenate([p.ravel() for p in pyramid]).astype(np.float32)
        # each level paired with its parent resampled onto its grid: one complex64 gather serves both levels
        # of a trilinear lookup (real = level l, imag = level l+1 at the same place)
        pairs = []
        for lvl, p in enumerate(pyramid):
            parent = _upsample2(pyramid[lvl + 1]) if lvl + 1 < len(pyramid) else p
            pairs.append((p + 1j * parent).astype(np.complex64).ravel())
        self._pairs = np.concatenate(pairs)
        sizes = np.array([p.shape[0] for p in pyramid], dtype=np.int64)
        self._offsets = np.concatenate([[0], np.cumsum(sizes * sizes)[:-1]]).astype(np.int64)
        self._sizes = sizes
        self._texel0 = self.period_m / size
        self._scales = (2.0 ** -np.arange(self.levels)).astype(np.float32)
        self._masks = (sizes - 1).astype(np.int32)
        self._offsets32 = self._offsets.astype(np.int32)
        self._shifts = np.log2(sizes).astype(np.int32)

    def sample(self, u: np.ndarray, v: np.ndarray, footprint: np.ndarray) -> np.ndarray:
        """Trilinear lookup at surface coordinates ``u, v`` (metres, any shape) with footprints (metres).

        The level of detail is ``log2(footprint / texel)``; the two mip levels around it are blended.
        Returns values of the same shape as ``u`` (float32, the texture's range, here [0, 1]).
        """
        lod = np.maximum(footprint, np.float32(1e-6))
        lod *= np.float32(1.0 / self._texel0)
        np.log2(lod, out=lod)
        np.clip(lod, 0.0, self.levels - 1.0001, out=lod)
        level = lod.astype(np.int32)
        lod -= level  # fraction towards the coarser level
        inv_texel = np.float32(1.0 / self._texel0)
        c = self._bilinear(u * inv_texel, v * inv_texel, level, self._pairs)
        lo = c.real
        out = c.imag - lo
        out *= lod
        out += lo
        return out

    def sample_level(self, u: np.ndarray, v: np.ndarray, level: int) -> np.ndarray:
        """Bilinear lookup at one fixed mip ``level`` (cheaper; for deliberately blurry lookups)."""
        level = int(np.clip(level, 0, self.levels - 1))
        inv_texel = np.float32(1.0 / self._texel0)
        return self._bilinear(u * inv_texel, v * inv_texel, level)

    def _bilinear(self, us: np.ndarray, vs: np.ndarray, level, table: np.ndarray | None = None) -> np.ndarray:
        """Bilinear lookup at mip ``level`` (int or int32 array) of level-0 texel coordinates ``us, vs`` (wrapping),
        in ``table`` (the float32 pyramid by default, or the complex64 level pairs)."""
        if np.isscalar(level):
            scale = np.float32(2.0 ** -level)
            mask = np.int32(self._sizes[level] - 1)
            offset = np.int32(self._offsets[level])
            shift = np.int32(int(np.log2(self._sizes[level])))
        else:
            level = np.minimum(level, self.levels - 1)
            scale = self._scales.take(level)
            mask = self._masks.take(level)
            offset = self._offsets32.take(level)
            shift = self._shifts.take(level)
        x = us * scale  # texel j of level l sits at u = j * texel_l (corner-aligned)
        y = vs * scale
        x0f = np.floor(x)
        y0f = np.floor(y)
        fx = x - x0f
        fy = y - y0f
        x0 = x0f.astype(np.int32)
        y0 = y0f.astype(np.int32)
        x1 = x0 + 1
        y1 = y0 + 1
        x0 &= mask
        x1 &= mask
        y0 &= mask
        y1 &= mask
        y0 <<= shift
        y1 <<= shift
        y0 += offset
        y1 += offset
        flat = self._flat if table is None else table
        a = flat.take(y0 + x0)
        b = flat.take(y0 + x1)
        c = flat.take(y1 + x0)
        d = flat.take(y1 + x1)
        b -= a
        b *= fx
        a += b
        d -= c
        d *= fx
        c += d
        c -= a
        c *= fy
        c += a
        return c

    def mean(self) -> float:
        """The texture's average value (its coarsest mip level)."""
        return float(self._flat[-1])


def _downsample2(image: np.ndarray) -> np.ndarray:
    """Next mip level: tent filter ``[1/4, 1/2, 1/4]`` (wrapping) kept at the even texels.

    Texel j of the coarse level sits on texel 2j of the fine one (corner-aligned pyramid), so a bilinear
    function on the coarse grid is exactly a bilinear function on the fine grid (see :func:`_upsample2`).
    """
    def down(a: np.ndarray, axis: int) -> np.ndarray:
        tent = 0.5 * a + 0.25 * (np.roll(a, 1, axis=axis) + np.roll(a, -1, axis=axis))
        return tent.take(np.arange(0, a.shape[axis], 2), axis=axis)

    return down(down(image, 0), 1)


def _upsample2(image: np.ndarray) -> np.ndarray:
    """The coarse level's bilinear function sampled on the fine grid (exact): even texels copy, odd average."""
    def up(a: np.ndarray, axis: int) -> np.ndarray:
        out = np.stack([a, 0.5 * (a + np.roll(a, -1, axis=axis))], axis=axis + 1)
        shape = list(a.shape)
        shape[axis] *= 2
        return out.reshape(shape)

    return up(up(image, 0), 1)


def fourier_noise(rng: np.random.Generator, size: int, beta: float = 2.0, low_cut: float = 1.0,
                  high_cut: float | None = None) -> np.ndarray:
    """A tileable Gaussian random field ``(size, size)`` with power spectrum ``~ 1/f^beta``, zero mean, unit std.

    ``low_cut`` / ``high_cut`` bound the spatial frequency in cycles per tile.
    """
    fy = np.fft.fftfreq(size)[:, None] * size
    fx = np.fft.rfftfreq(size)[None, :] * size
    f = np.sqrt(fx * fx + fy * fy)
    amp = np.where(f >= low_cut, np.maximum(f, 1e-9) ** (-beta / 2.0), 0.0)
    if high_cut is not None:
        amp = np.where(f <= high_cut, amp, 0.0)
    spectrum = amp * (rng.standard_normal(amp.shape) + 1j * rng.standard_normal(amp.shape))
    field = np.fft.irfft2(spectrum, s=(size, size))
    field -= field.mean()
    std = field.std()
    return field / (std if std > 0 else 1.0)


def squash(field: np.ndarray, contrast: float = 1.0) -> np.ndarray:
    """Map a zero-mean unit-std field to [0, 1] smoothly (``0.5 + 0.5 * tanh(contrast * x / 2)``)."""
    return (0.5 + 0.5 * np.tanh(0.5 * contrast * field)).astype(np.float32)


def pulse(x: np.ndarray, period: float, width: float, footprint: np.ndarray) -> np.ndarray:
    """Box-filtered periodic pulse: the fraction of ``[x - f/2, x + f/2]`` inside stripes ``[kP, kP + width)``.

    Args:
        x: coordinate along the pattern, metres (any shape, float32).
        period: stripe period P (metres); width: stripe width (metres, 0 <= width <= P).
        footprint: filter width f per sample (metres), same shape as ``x`` or broadcastable.
    Returns:
        coverage in [0, 1] (float32); tends to ``width / period`` when the footprint spans many periods.
    """
    if np.ndim(x) == 0 and np.ndim(footprint) == 0:
        return float(pulse(np.array([x], np.float32), period, width, np.array([footprint], np.float32))[0])
    f = np.maximum(footprint, np.float32(1e-4))
    inv_p = np.float32(1.0 / period)
    p = np.float32(period)
    w = np.float32(width)
    # a = start of the footprint relative to the stripe period it falls in, b = a + f
    a = x - np.float32(0.5) * f
    k = a * inv_p
    np.floor(k, out=k)
    k *= p
    a -= k
    b = a + f
    # integral of the stripe indicator from 0 to b, minus that from 0 to a (a < P, so that is min(a, w))
    kb = b * inv_p
    np.floor(kb, out=kb)
    kb *= p
    b -= kb
    np.minimum(b, w, out=b)
    kb *= np.float32(width / period)
    b += kb
    np.minimum(a, w, out=a)
    b -= a
    b /= f
    return b


def box(x: np.ndarray, lo: float | np.ndarray, hi: float | np.ndarray, footprint: np.ndarray) -> np.ndarray:
    """Box-filtered indicator of ``lo <= x < hi``: fraction of ``[x - f/2, x + f/2]`` inside ``[lo, hi)``."""
    if np.ndim(x) == 0 and np.ndim(footprint) == 0:
        return float(box(np.array([x], np.float32), lo, hi, np.array([footprint], np.float32))[0])
    f = np.maximum(footprint, np.float32(1e-4))
    half = np.float32(0.5) * f
    top = x + half
    np.minimum(top, hi, out=top)
    bottom = x - half
    np.maximum(bottom, lo, out=bottom)
    top -= bottom
    top /= f
    np.clip(top, 0.0, 1.0, out=top)
    return top


def hash01(*ints: np.ndarray, seed: int = 0) -> np.ndarray:
    """Deterministic hash of integer lattice coordinates to floats in [0, 1) (float32)."""
    h = np.full(np.shape(ints[0]), (seed * 0x9E3779B1 + 0x85EBCA6B) & 0xFFFFFFFF, dtype=np.uint32)
    for k in ints:
        h ^= np.asarray(k).astype(np.uint32) * np.uint32(0xCC9E2D51)
        h = (h << np.uint32(13)) | (h >> np.uint32(19))
        h = h * np.uint32(5) + np.uint32(0xE6546B64)
    h ^= h >> np.uint32(16)
    h *= np.uint32(0x85EBCA6B)
    h ^= h >> np.uint32(13)
    h *= np.uint32(0xC2B2AE35)
    h ^= h >> np.uint32(16)
    return (h >> np.uint32(8)).astype(np.float32) * np.float32(1.0 / (1 << 24))


_LATTICE_TABLE = np.random.default_rng(20240917).random(4096).astype(np.float32)


def lattice_hash(i: np.ndarray, j: np.ndarray, k: np.ndarray | int = 0) -> np.ndarray:
    """Cheap pseudo-random floats in [0, 1) for integer lattice cells ``(i, j, k)`` (int32 arrays or ints).

    Large odd multipliers spread neighbouring cells over a fixed random table of 4096 values; several times
    cheaper than :func:`hash01`, for per-cell variation (bricks, slabs, windows) in the renderer.
    """
    h = np.asarray(i, dtype=np.int32) * np.int32(-1640531535)
    h ^= np.asarray(j, dtype=np.int32) * np.int32(805459861)
    h ^= np.asarray(k, dtype=np.int32) * np.int32(-1029444631)
    h ^= h >> np.int32(15)
    h &= np.int32(4095)
    return _LATTICE_TABLE.take(h)
