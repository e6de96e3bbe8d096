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
        self._mean = float(pyramid[-1][0, 0])
        # Every level is stored with one more (wrapped) row and column, so the four texels of a bilinear cell
        # are at i, i + 1, i + stride, i + stride + 1. Two tables: the level alone (float32), and the level
        # with the difference to its parent resampled onto its grid (complex64: real = level l, imag = level
        # l+1 minus level l), so that one gather per corner serves both levels of a trilinear lookup.
        flat, pairs = [], []
        for lvl, p in enumerate(pyramid):
            parent = _upsample2(pyramid[lvl + 1]) if lvl + 1 < len(pyramid) else p
            flat.append(_pad_wrap(p).ravel())
            pairs.append(_pad_wrap(p + 1j * (parent - p)).astype(np.complex64).ravel())
        self._flat = np.concatenate(flat).astype(np.float32)
        self._pairs = np.concatenate(pairs)
        sizes = np.array([p.shape[0] for p in pyramid], dtype=np.int64)
        self._sizes = sizes
        self._offsets = np.concatenate([[0], np.cumsum((sizes + 1) ** 2)[:-1]]).astype(np.int32)
        self._texel0 = self.period_m / size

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
        c = self._bilinear(u, v, level, self._pairs)
        out = c.imag * lod
        out += c.real
        return out

    def sample_level(self, u: np.ndarray, v: np.ndarray, level: int) -> np.ndarray:
        """Bilinear lookup at one fixed mip ``level`` (cheaper; for deliberately blurry lookups)."""
        return self._bilinear(u, v, int(np.clip(level, 0, self.levels - 1)), self._flat)

    def _bilinear(self, u: np.ndarray, v: np.ndarray, level, table: np.ndarray) -> np.ndarray:
        """Bilinear lookup in ``table`` (the padded float32 levels or complex64 level pairs) at mip ``level``
        (an int, or int32 per sample) of surface coordinates ``u, v`` (metres, wrapping)."""
        if np.isscalar(level):
            per_m = np.float32(2.0 ** -level / self._texel0)
            mask = np.int32(self._sizes[level] - 1)
            offset = self._offsets[level]
        else:
            per_m = np.ldexp(np.float32(1.0 / self._texel0), -level)
            mask = np.right_shift(np.int32(self.size), level)
            mask -= 1
            offset = self._offsets.take(level)
        x = u * per_m  # texel j of level l sits at u = j * texel_l (corner-aligned)
        y = v * per_m
        x0 = np.floor(x)
        y0 = np.floor(y)
        x -= x0  # fractions inside the cell
        y -= y0
        step = mask + 2  # one padded row
        i = y0.astype(np.int32)
        i &= mask
        i *= step
        j = x0.astype(np.int32)
        j &= mask
        i += j
        i += offset
        a = table.take(i)
        i += 1
        b = table.take(i)
        i += step
        d = table.take(i)
        i -= 1
        c = table.take(i)
        # corners a (x0, y0), b (x1, y0), c (x0, y1), d (x1, y1): along x, then along y
        b -= a
        b *= x
        a += b
        d -= c
        d *= x
        c += d
        c -= a
        c *= y
        c += a
        return c

    def mean(self) -> float:
        """The texture's average value (its coarsest mip level)."""
        return self._mean


def _pad_wrap(level: np.ndarray) -> np.ndarray:
    """``(s+1, s+1)`` copy of a ``(s, s)`` tileable level with its first row and column repeated at the end."""
    return np.concatenate([level, level[:1]], axis=0)[:, list(range(level.shape[1])) + [0]]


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


class Footprint:
    """A filter width prepared once for the several :func:`box` / :func:`pulse` filters along one coordinate.

    Attributes:
        f: the footprint (metres, float32 array), at least 0.1 mm; half: ``f / 2``; inv: ``1 / f``.
    """

    __slots__ = ("f", "half", "inv")

    def __init__(self, footprint: np.ndarray) -> None:
        self.f = np.maximum(footprint, np.float32(1e-4))
        self.half = self.f * np.float32(0.5)
        self.inv = np.float32(1.0) / self.f

    def take(self, index: np.ndarray) -> "Footprint":
        """The footprints of the samples ``index`` (a 1-D integer array)."""
        out = Footprint.__new__(Footprint)
        out.f, out.half, out.inv = self.f.take(index), self.half.take(index), self.inv.take(index)
        return out


def _footprint(footprint) -> Footprint:
    return footprint if isinstance(footprint, Footprint) else Footprint(footprint)


def pulse(x: np.ndarray, period, width, footprint, inv_period=None) -> np.ndarray:
    """Box-filtered periodic pulse: the fraction of ``[x - f/2, x + f/2]`` inside stripes ``[kP, kP + width)``.

    Args:
        x: coordinate along the pattern, metres (any shape, float32).
        period: stripe period P (metres); width: stripe width (metres, 0 <= width <= P); scalars or arrays
            like ``x``.
        footprint: filter width f per sample (metres, like ``x``), or a :class:`Footprint`.
        inv_period: ``1 / period`` when the caller has it already (float32).
    Returns:
        coverage in [0, 1] (float32); tends to ``width / period`` when the footprint spans many periods.
    """
    if np.ndim(x) == 0 and np.ndim(footprint) == 0 and not isinstance(footprint, Footprint):
        return float(pulse(np.array([x], np.float32), period, width, np.array([footprint], np.float32))[0])
    fp = _footprint(footprint)
    p = np.float32(period) if np.ndim(period) == 0 else period
    w = np.float32(width) if np.ndim(width) == 0 else width
    inv_p = inv_period if inv_period is not None else (
        np.float32(1.0 / period) if np.ndim(period) == 0 else np.float32(1.0) / period)
    # a = start of the footprint relative to the stripe period it falls in, b = a + f
    a = x - fp.half
    k = a * inv_p
    np.floor(k, out=k)
    k *= p
    a -= k
    b = a + fp.f
    # integral of the stripe indicator from 0 to b, minus that from 0 to a (a < P, so that is min(a, w))
    kb = b * inv_p
    np.floor(kb, out=kb)
    kb *= p
    b -= kb
    np.minimum(b, w, out=b)
    kb *= w * inv_p
    b += kb
    np.minimum(a, w, out=a)
    b -= a
    b *= fp.inv
    return b


def box(x: np.ndarray, lo, hi, footprint) -> np.ndarray:
    """Box-filtered indicator of ``lo <= x < hi``: fraction of ``[x - f/2, x + f/2]`` inside ``[lo, hi)``.

    ``footprint``: filter widths (metres, like ``x``) or a :class:`Footprint`; ``lo``, ``hi``: scalars or arrays.
    """
    if np.ndim(x) == 0 and np.ndim(footprint) == 0 and not isinstance(footprint, Footprint):
        return float(box(np.array([x], np.float32), lo, hi, np.array([footprint], np.float32))[0])
    fp = _footprint(footprint)
    top = x + fp.half
    np.minimum(top, hi, out=top)
    bottom = x - fp.half
    np.maximum(bottom, lo, out=bottom)
    top -= bottom
    top *= fp.inv
    np.clip(top, 0.0, 1.0, out=top)
    return top


def bands(x: np.ndarray, edges, footprint) -> list[np.ndarray]:
    """Box-filtered indicators of the adjacent intervals ``[edges[i], edges[i+1])`` (increasing scalar edges),
    the same as :func:`box` for each (from one cumulative coverage per edge), then the rest: the fraction of the
    footprint outside ``[edges[0], edges[-1])``."""
    fp = _footprint(footprint)
    start = x - fp.half
    below = []  # fraction of the footprint below each edge
    for e in edges:
        c = np.float32(e) - start
        c *= fp.inv
        np.clip(c, 0.0, 1.0, out=c)
        below.append(c)
    out = [hi - lo for lo, hi in zip(below[:-1], below[1:])]
    rest = below[0] - below[-1]
    rest += np.float32(1.0)
    out.append(rest)
    return out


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
