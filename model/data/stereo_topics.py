"""Guessing which topics of a robot log hold the stereo pair, its calibration and its ground truth.

Used only when the caller names no topics; the reader reports what it chose and why. The conventions:

* left/right image topics differ by one token: ``left``/``right`` (``/stereo/left/image_raw``, ZED, ...),
  ``infra1``/``infra2`` (RealSense) or ``cam0``/``cam1`` (EuRoC, Kalibr). Among several such pairs the
  already rectified one (``rect`` in the name) wins, then uncompressed over compressed, then the one with
  more messages;
* a calibration topic belongs to the image topic with which it shares the longest leading path
  (``/stereo/left/image_raw/compressed`` -> ``/stereo/left/camera_info``) and the same side token;
* ground truth is a pose or odometry topic whose name says so (``ground_truth``, ``gt``, ``vicon``,
  ``mocap``...), else the only pose/odometry topic, else ``/tf`` (decided later, when it links the camera).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

SIDE_TOKENS: tuple[tuple[str, str], ...] = (
    ("left", "right"), ("Left", "Right"), ("LEFT", "RIGHT"), ("infra1", "infra2"), ("cam0", "cam1"),
)

GROUND_TRUTH_NAME = re.compile(r"ground_?truth|groundtruth|(^|[/_])gt($|[/_])|vicon|mocap|optitrack|leica",
                               re.IGNORECASE)


@dataclass(frozen=True)
class TopicSummary:
    """One topic of a log: name, schema name, kind (see :func:`model.data.mcap_messages.message_kind`), count."""

    topic: str
    schema_name: str
    kind: str | None
    count: int


def _swaps(topic: str) -> list[tuple[str, str, int]]:
    """``(token, partner token, position)`` for every side token in ``topic``, last occurrence first."""
    found = []
    for a, b in SIDE_TOKENS:
        for token, partner in ((a, b), (b, a)):
            pos = topic.rfind(token)
            if pos >= 0:
                found.append((token, partner, pos))
    return sorted(found, key=lambda item: -item[2])


def side_of(topic: str) -> str | None:
    """``"left"`` or ``"right"`` from the last side token in ``topic`` (None without one)."""
    swaps = _swaps(topic)
    if not swaps:
        return None
    token = swaps[0][0]
    return "left" if any(token == a for a, _ in SIDE_TOKENS) else "right"


def partner_topic(topic: str, candidates: set[str]) -> str | None:
    """The topic among ``candidates`` that differs from ``topic`` by swapping one side token."""
    for token, partner, pos in _swaps(topic):
        other = topic[:pos] + partner + topic[pos + len(token):]
        if other in candidates and other != topic:
            return other
    return None


def stereo_candidates(images: list[TopicSummary]) -> list[tuple[str, str]]:
    """All ``(left, right)`` image topic pairs, best first (see the module docstring for the order)."""
    by_name = {t.topic: t for t in images}
    names = set(by_name)
    pairs: list[tuple[str, str]] = []
    for summary in images:
        if side_of(summary.topic) != "left":
            continue
        other = partner_topic(summary.topic, names)
        if other is not None and by_name[other].kind == summary.kind and (summary.topic, other) not in pairs:
            pairs.append((summary.topic, other))

    def rank(pair: tuple[str, str]) -> tuple:
        left, right = by_name[pair[0]], by_name[pair[1]]
        return ("rect" not in left.topic.lower(), left.kind != "image", -min(left.count, right.count), left.topic)

    return sorted(pairs, key=rank)


def _segments(topic: str) -> list[str]:
    return [s for s in topic.split("/") if s]


def guess_info_topic(image_topic: str, info_topics: list[str]) -> str | None:
    """The calibration topic that belongs to ``image_topic`` (longest shared leading path, same side)."""
    side = side_of(image_topic)
    best: tuple[int, int, str] | None = None
    image_segments = _segments(image_topic)
    for topic in info_topics:
        if side is not None and side_of(topic) != side:
            continue
        segments = _segments(topic)
        shared = 0
        for a, b in zip(image_segments, segments):
            if a != b:
                break
            shared += 1
        key = (shared, -len(topic), topic)
        if shared > 0 and (best is None or key > best):
            best = key
    return None if best is None else best[2]


def guess_ground_truth_topic(pose_topics: list[TopicSummary]) -> tuple[str | None, str]:
    """A pose/odometry topic to use as ground truth and the reason, or ``(None, reason)``."""
    named = [t for t in pose_topics if GROUND_TRUTH_NAME.search(t.topic)]
    if len(named) >= 1:
        named.sort(key=lambda t: (-t.count, t.topic))
        return named[0].topic, f"guessed from its name ({named[0].topic})"
    if len(pose_topics) == 1:
        return pose_topics[0].topic, f"guessed: the only pose/odometry topic ({pose_topics[0].topic})"
    if pose_topics:
        listed = ", ".join(t.topic for t in pose_topics)
        return None, f"several pose/odometry topics ({listed}) and none named as ground truth"
    return None, "no pose or odometry topic"
