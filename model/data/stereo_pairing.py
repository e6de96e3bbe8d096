"""Pairing the left and right images of a stereo log by their header stamps.

Cameras of one rig are triggered together, but their drivers publish independently: a log holds two
streams of stamped images with drops on either side and a little jitter between the two stamps of a pair.
:func:`pair_by_stamp` matches them as mutual nearest neighbours within a tolerance, so an image whose
partner was dropped stays unmatched instead of stealing the partner of a neighbouring frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Pairing:
    """Matched positions into two stamp streams.

    Attributes:
        left, right: ``(K,)`` int64 positions of the paired images in the left and right streams, increasing.
        unmatched_left, unmatched_right: images of each stream without a partner.
        max_offset_ns: the largest ``|left stamp - right stamp|`` among the pairs, nanoseconds.
    """

    left: np.ndarray
    right: np.ndarray
    unmatched_left: int
    unmatched_right: int
    max_offset_ns: int


def _nearest(sorted_ns: np.ndarray, query_ns: np.ndarray) -> np.ndarray:
    """Position in ``sorted_ns`` of the element nearest to each query (ties go to the earlier one)."""
    hi = np.clip(np.searchsorted(sorted_ns, query_ns), 1, len(sorted_ns) - 1) if len(sorted_ns) > 1 else None
    if hi is None:
        return np.zeros(len(query_ns), dtype=np.int64)
    lo = hi - 1
    pick_hi = np.abs(sorted_ns[hi] - query_ns) < np.abs(query_ns - sorted_ns[lo])
    return np.where(pick_hi, hi, lo).astype(np.int64)


def pair_by_stamp(left_ns: np.ndarray, right_ns: np.ndarray, tolerance_ns: int) -> Pairing:
    """Pair two increasing stamp arrays: ``i`` and ``j`` pair when each is the other's nearest stamp and
    ``|left_ns[i] - right_ns[j]| <= tolerance_ns``.

    Args:
        left_ns, right_ns: strictly increasing integer nanosecond stamps.
        tolerance_ns: the largest accepted stamp difference.
    """
    left_ns = np.asarray(left_ns, dtype=np.int64)
    right_ns = np.asarray(right_ns, dtype=np.int64)
    if len(left_ns) == 0 or len(right_ns) == 0:
        empty = np.zeros(0, dtype=np.int64)
        return Pairing(empty, empty, len(left_ns), len(right_ns), 0)
    right_of_left = _nearest(right_ns, left_ns)
    left_of_right = _nearest(left_ns, right_ns)
    mutual = left_of_right[right_of_left] == np.arange(len(left_ns))
    offset = np.abs(left_ns - right_ns[right_of_left])
    ok = mutual & (offset <= tolerance_ns)
    left = np.flatnonzero(ok).astype(np.int64)
    right = right_of_left[ok]
    return Pairing(left, right, len(left_ns) - len(left), len(right_ns) - len(right),
                   int(offset[ok].max()) if len(left) else 0)


def nearest_offset_ns(left_ns: np.ndarray, right_ns: np.ndarray) -> int | None:
    """The smallest ``|left - right|`` stamp difference between the streams (for error messages)."""
    if len(left_ns) == 0 or len(right_ns) == 0:
        return None
    left_ns = np.asarray(left_ns, dtype=np.int64)
    right_ns = np.asarray(right_ns, dtype=np.int64)
    return int(np.abs(left_ns - right_ns[_nearest(right_ns, left_ns)]).min())


def count_dropped(stamps_ns: np.ndarray) -> int:
    """Frames a stream appears to have lost: gaps of ``k`` median periods count ``k - 1`` (0 for < 3 stamps)."""
    stamps_ns = np.asarray(stamps_ns, dtype=np.int64)
    if len(stamps_ns) < 3:
        return 0
    gaps = np.diff(stamps_ns).astype(np.float64)
    period = float(np.median(gaps))
    if period <= 0:
        return 0
    return int(np.maximum(np.rint(gaps / period) - 1, 0).sum())


def median_rate_hz(stamps_ns: np.ndarray) -> float | None:
    """Frame rate from the median stamp interval, Hz (None for fewer than 2 stamps)."""
    stamps_ns = np.asarray(stamps_ns, dtype=np.int64)
    if len(stamps_ns) < 2:
        return None
    period = float(np.median(np.diff(stamps_ns)))
    return 1e9 / period if period > 0 else None
