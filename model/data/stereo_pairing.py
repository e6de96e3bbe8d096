"""Pairing the left and right images of a stereo log by their header stamps.

Cameras of one rig are triggered together, but their drivers publish independently: a log holds two
streams of stamped images with drops on either side and a little jitter between the two stamps of a pair.
Left ``i`` and right ``j`` pair when each is the other's nearest stamp (ties go to the earlier one) and
their stamps differ by at most a tolerance, so an image whose partner was dropped stays unmatched instead
of stealing the partner of a neighbouring frame.

:class:`StreamingPairer` decides this pairing while the stamps arrive, so a reader can pair and decode in
one pass over a log holding only the few images that wait for a decision; :func:`pair_by_stamp` is the
same pairing of two whole stamp arrays.
"""

from __future__ import annotations

from array import array
from bisect import bisect_left
from dataclasses import dataclass

import numpy as np

LEFT, RIGHT = 0, 1
"""Stream numbers of :class:`StreamingPairer`."""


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


class StreamingPairer:
    """The mutual-nearest pairing of two stamp streams, decided as the stamps arrive.

    Feed each stream's stamps (integer nanoseconds, strictly increasing within a stream; the two streams
    interleaved in any order) with :meth:`add`, then call :meth:`finish`. Every call returns the decisions it
    made: ``(i, j)`` left ``i`` pairs with right ``j``, ``(i, -1)`` left ``i`` is unmatched, ``(-1, j)`` right
    ``j`` is unmatched; lefts are decided in increasing ``i`` (so pairs come out in order) and rights in
    increasing ``j``, each exactly once by the time :meth:`finish` returns.

    A stamp is decided once the other stream has reached it (a stamp at or after it arrived, or the stream
    ended): its nearest partner can no longer change then. When that partner is within the tolerance, its own
    stream must also have reached the partner's stamp for the mutual check. So the stamps waiting for a
    decision are those after the slower stream's latest stamp, plus about one frame.

    Attributes:
        stamps: ``(left, right)`` stamps received so far (``array('q')``); positions index these.
        pairs: pairs decided so far.
        unmatched: ``[left, right]`` images decided unmatched so far.
        max_offset_ns: the largest ``|left - right|`` stamp difference among the pairs so far.
    """

    def __init__(self, tolerance_ns: int) -> None:
        self.tolerance_ns = int(tolerance_ns)
        self.stamps = (array("q"), array("q"))
        self.pairs = 0
        self.unmatched = [0, 0]
        self.max_offset_ns = 0
        self._next = [0, 0]  # first undecided position of each stream
        self._ended = [False, False]

    def add(self, stream: int, stamp_ns: int) -> list[tuple[int, int]]:
        """Append ``stamp_ns`` to ``stream`` (:data:`LEFT` or :data:`RIGHT`); returns the decisions it allows.

        Raises:
            ValueError: the stamp does not come after the stream's previous one, or the stream has ended.
        """
        stamps = self.stamps[stream]
        if self._ended[stream]:
            raise ValueError(f"stream {stream} has ended")
        if stamps and stamp_ns <= stamps[-1]:
            raise ValueError(f"stamp {stamp_ns} does not follow {stamps[-1]}")
        stamps.append(stamp_ns)
        return self._decide()

    def end(self, stream: int) -> list[tuple[int, int]]:
        """``stream`` has sent its last stamp (the other may go on): the decisions that allows."""
        self._ended[stream] = True
        return self._decide()

    def finish(self) -> list[tuple[int, int]]:
        """Both streams have ended: the decisions of every stamp still undecided."""
        self._ended = [True, True]
        return self._decide()

    def undecided(self, stream: int) -> int:
        """Stamps of ``stream`` still waiting for a decision."""
        return len(self.stamps[stream]) - self._next[stream]

    def _reached(self, stream: int, stamp_ns: int) -> bool:
        stamps = self.stamps[stream]
        return self._ended[stream] or (len(stamps) > 0 and stamps[-1] >= stamp_ns)

    def _nearest(self, stream: int, stamp_ns: int) -> int:
        """Position of the stamp of ``stream`` nearest to ``stamp_ns`` (ties go to the earlier one)."""
        stamps = self.stamps[stream]
        hi = bisect_left(stamps, stamp_ns)
        if hi == 0:
            return 0
        if hi == len(stamps):
            return hi - 1
        return hi if stamps[hi] - stamp_ns < stamp_ns - stamps[hi - 1] else hi - 1

    def _partner(self, stream: int, k: int) -> int | None:
        """The partner of image ``k`` of ``stream`` (-1: none), or None while that is not decided yet."""
        other = 1 - stream
        stamp = self.stamps[stream][k]
        if not self._reached(other, stamp):
            return None
        if not self.stamps[other]:
            return -1
        j = self._nearest(other, stamp)
        partner_stamp = self.stamps[other][j]
        if abs(stamp - partner_stamp) > self.tolerance_ns:
            return -1
        if not self._reached(stream, partner_stamp):
            return None
        return j if self._nearest(stream, partner_stamp) == k else -1

    def _decide(self) -> list[tuple[int, int]]:
        decided: list[tuple[int, int]] = []
        left, right = self.stamps
        while self._next[LEFT] < len(left):
            i = self._next[LEFT]
            j = self._partner(LEFT, i)
            if j is None:
                break
            self._next[LEFT] += 1
            if j < 0:
                self.unmatched[LEFT] += 1
                decided.append((i, -1))
            else:
                self.pairs += 1
                self.max_offset_ns = max(self.max_offset_ns, abs(left[i] - right[j]))
                decided.append((i, j))
        # A right found paired here was reported with its left above: the left's decision needs no more
        # stamps than the right's, and lefts are decided first.
        while self._next[RIGHT] < len(right):
            j = self._next[RIGHT]
            i = self._partner(RIGHT, j)
            if i is None:
                break
            self._next[RIGHT] += 1
            if i < 0:
                self.unmatched[RIGHT] += 1
                decided.append((-1, j))
        return decided


def _nearest(sorted_ns: np.ndarray, query_ns: np.ndarray) -> np.ndarray:
    """Position in ``sorted_ns`` of the element nearest to each query (ties go to the earlier one)."""
    hi = np.clip(np.searchsorted(sorted_ns, query_ns), 1, len(sorted_ns) - 1) if len(sorted_ns) > 1 else None
    if hi is None:
        return np.zeros(len(query_ns), dtype=np.int64)
    lo = hi - 1
    pick_hi = np.abs(sorted_ns[hi] - query_ns) < np.abs(query_ns - sorted_ns[lo])
    return np.where(pick_hi, hi, lo).astype(np.int64)


def pair_by_stamp(left_ns: np.ndarray, right_ns: np.ndarray, tolerance_ns: int) -> Pairing:
    """Pair two whole stamp arrays: ``i`` and ``j`` pair when each is the other's nearest stamp and
    ``|left_ns[i] - right_ns[j]| <= tolerance_ns`` (the pairing of :class:`StreamingPairer`).

    Args:
        left_ns, right_ns: strictly increasing integer nanosecond stamps.
        tolerance_ns: the largest accepted stamp difference.
    """
    pairer = StreamingPairer(tolerance_ns)
    decided: list[tuple[int, int]] = []
    for stream, stamps in ((LEFT, left_ns), (RIGHT, right_ns)):
        for stamp in np.asarray(stamps, dtype=np.int64).tolist():
            decided += pairer.add(stream, stamp)
    decided += pairer.finish()
    pairs = [(i, j) for i, j in decided if i >= 0 and j >= 0]
    left = np.array([i for i, _ in pairs], dtype=np.int64)
    right = np.array([j for _, j in pairs], dtype=np.int64)
    return Pairing(left, right, pairer.unmatched[LEFT], pairer.unmatched[RIGHT], pairer.max_offset_ns)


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
