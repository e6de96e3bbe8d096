"""Opening a stereo MCAP log (ROS 2 or Foxglove) as a streaming :class:`~model.sequence.StereoSequence`.

:func:`open_mcap` never holds more than a few images:

1. At open: choose the topics (given, or guessed by :mod:`model.data.stereo_topics`); read every
   ``/tf_static`` message, the first calibration message of each camera and the first image of each side
   (usually all in the first chunk), which settles the image size, calibration and rectification.
2. The *scan*: one pass over the image topics of the time window, and the ground-truth messages around it,
   that checks each image's header (stamp, size, encoding), pairs left and right by header stamp as the
   stamps arrive (:class:`model.data.stereo_pairing.StreamingPairer`) and applies the stride and frame
   limit; the ground truth is interpolated to the left stamps of the kept pairs when it completes.
   With ``index_pass=True`` (the default; ``tgvo inspect``) the scan runs at open over the fields before the
   pixels, so the counts are known up front. With ``index_pass=False`` (a job) it is the first iteration:
   the kept pairs are decoded as they are decided, and each chunk of the log is decompressed once.
3. Every later iteration reads the image topics again and decodes only the images of kept pairs (then
   rectified when the calibration says they are raw); frames come out in pair order.

Conventions:
  * ``StereoFrame.index`` is the position of the left image among the left images of the window (0-based):
    gaps mean a left image without a right partner, or one skipped by ``stride``.
  * ``timestamp_s`` is the left image's header stamp in seconds (the capture clock, not the log time).
  * The time window ``start_s`` / ``end_s`` is in seconds after the log's first message, on the log-time
    axis the chunk index is sorted by, so a window seeks instead of scanning.
  * The ground truth is ``T_world_cam`` of the left camera's optical frame (x right, y down, z forward) in
    the ground truth's parent frame, by frame index.
"""

from __future__ import annotations

import os
from array import array
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from model.camera import StereoCalibration
from model.data.mcap_log import ChannelInfo, McapLog, check_decodable
from model.data.mcap_messages import (
    IMAGE_KINDS,
    POSE_KINDS,
    CameraModel,
    ImageHead,
    StampedTransform,
    camera_model_from_message,
    check_image_head,
    decode_image,
    normalise_frame,
    read_image_head,
    transforms_from_message,
)
from model.data.stereo_pairing import LEFT, RIGHT, StreamingPairer, count_dropped, median_rate_hz, nearest_offset_ns
from model.data.stereo_rectification import RectifiedStereo, Rectifier, rectified_stereo
from model.data.stereo_topics import (
    TopicSummary,
    guess_ground_truth_topic,
    guess_info_topic,
    partner_topic,
    stereo_candidates,
)
from model.data.transform_tree import TransformTree
from model.errors import InputError
from model.sequence import StereoFrame, StereoSequence
from model.trajectory import Trajectory

GROUND_TRUTH_MARGIN_NS = 1_000_000_000
"""Ground truth is read this far beyond the time window, so the poses at its edges can be interpolated."""

IMAGE_HEAD_BYTES = 1024
"""Bytes of each image message the index pass reads: enough for every field before the pixels."""

LOOKAHEAD_IMAGES = 16
"""Images per side a one-pass iteration holds while their pairing is undecided. When one camera's messages
lag the other's by more (in log time), the oldest payload is dropped and read again if it pairs."""

SIDES = ("left", "right")  # by stream number: SIDES[LEFT], SIDES[RIGHT]


# --------------------------------------------------------------------------------------------- topics


@dataclass
class _Plan:
    """The topics a job reads and how they were chosen."""

    left: ChannelInfo
    right: ChannelInfo
    left_info: ChannelInfo | None
    right_info: ChannelInfo | None
    ground_truth: ChannelInfo | None  # a pose/odometry topic, or the /tf topic when gt_kind == "tf"
    gt_kind: str | None  # "pose", "odometry", "tf" or None
    gt_explicit: bool
    tf_static: list[ChannelInfo]
    choice: dict[str, Any] = field(default_factory=dict)

    @property
    def image_topics(self) -> dict[str, str]:
        return {self.left.topic: "left", self.right.topic: "right"}


def _topics_table(log: McapLog) -> dict[str, ChannelInfo]:
    by_topic: dict[str, ChannelInfo] = {}
    for channel in sorted(log.channels.values(), key=lambda c: c.id):
        by_topic.setdefault(channel.topic, channel)
    return by_topic


def _listing(by_topic: dict[str, ChannelInfo], limit: int = 12) -> str:
    items = [f"{t} [{c.schema_name or 'no schema'}]" for t, c in sorted(by_topic.items())]
    if not items:
        return "no topics"
    return ", ".join(items[:limit]) + (f", ... ({len(items)} topics)" if len(items) > limit else "")


def _salvage_suffix(log: McapLog) -> str:
    if log.salvage is None:
        return ""
    return f" (the file is truncated; {log.salvage['messages_before_cut']} messages were readable before the cut)"


def _require(by_topic: dict[str, ChannelInfo], topic: str, kinds: tuple[str, ...], what: str,
             log: McapLog) -> ChannelInfo:
    channel = by_topic.get(topic)
    if channel is None:
        raise InputError(f"{log.path}: {what} topic {topic!r} is not in the log (topics: {_listing(by_topic)})",
                         code="topic_not_found")
    if channel.kind not in kinds:
        raise InputError(f"{log.path}: {what} topic {topic!r} has type {channel.schema_name or 'none'!r}, which is "
                         f"not a {what} type", code="wrong_topic_type")
    return channel


def _choose_topics(log: McapLog, left_topic: str | None, right_topic: str | None, left_info_topic: str | None,
                   right_info_topic: str | None, ground_truth_topic: str | None, need_calibration: bool) -> _Plan:
    by_topic = _topics_table(log)
    summaries = [TopicSummary(t, c.schema_name, c.kind, c.count) for t, c in by_topic.items()]
    images = [s for s in summaries if s.kind in IMAGE_KINDS]
    image_names = {s.topic for s in images}
    choice: dict[str, Any] = {}
    if left_topic or right_topic:
        given = left_topic or right_topic
        partner = partner_topic(given, image_names)
        if left_topic is None or right_topic is None:
            if partner is None:
                raise InputError(f"{log.path}: only one camera topic ({given}) was given and no partner topic with "
                                 f"left/right, infra1/infra2 or cam0/cam1 swapped exists (image topics: "
                                 f"{', '.join(sorted(image_names)) or 'none'})", code="single_camera")
            left_topic, right_topic = (given, partner) if left_topic else (partner, given)
            choice["images"] = "given one, partner guessed by swapping the side token"
        else:
            choice["images"] = "given"
    else:
        if not images:
            raise InputError(f"{log.path}: no image topics (sensor_msgs/msg/Image, sensor_msgs/msg/CompressedImage, "
                             f"foxglove.RawImage or foxglove.CompressedImage); topics: {_listing(by_topic)}"
                             + _salvage_suffix(log), code="no_image_topics")
        candidates = stereo_candidates(images)
        if not candidates:
            if len(images) == 1:
                raise InputError(f"{log.path}: a single camera ({images[0].topic}); stereo needs a left and a right "
                                 "image topic" + _salvage_suffix(log), code="single_camera")
            raise InputError(f"{log.path}: no left/right pair among the image topics "
                             f"{', '.join(sorted(image_names))}; pass left_topic and right_topic",
                             code="no_stereo_pair")
        left_topic, right_topic = candidates[0]
        choice["images"] = "guessed"
        choice["candidates"] = [list(c) for c in candidates]
    left = _require(by_topic, left_topic, IMAGE_KINDS, "left image", log)
    right = _require(by_topic, right_topic, IMAGE_KINDS, "right image", log)
    if left.topic == right.topic:
        raise InputError(f"{log.path}: left and right image topics are the same ({left.topic})", code="single_camera")
    check_decodable(left)
    check_decodable(right)

    left_info = right_info = None
    info_topics = [s.topic for s in summaries if s.kind == "camera_info"]
    if need_calibration:
        found = []
        for side, image, given in (("left", left, left_info_topic), ("right", right, right_info_topic)):
            topic = given or guess_info_topic(image.topic, info_topics)
            if topic is None:
                raise InputError(
                    f"{log.path}: no calibration for the {side} camera: no sensor_msgs/msg/CameraInfo or "
                    f"foxglove.CameraCalibration topic belongs to {image.topic} (calibration topics: "
                    f"{', '.join(info_topics) or 'none'}); pass a calibration or {side}_info_topic",
                    code="no_calibration")
            channel = _require(by_topic, topic, ("camera_info",), f"{side} calibration", log)
            check_decodable(channel)
            found.append(channel)
            choice[f"{side}_info"] = "given" if given else "guessed"
        left_info, right_info = found

    tf_topics = [c for c in by_topic.values() if c.kind == "tf"]
    tf_static = [c for c in tf_topics if "static" in c.topic and c.decodable]
    tf_dynamic = [c for c in tf_topics if "static" not in c.topic]
    gt: ChannelInfo | None = None
    gt_kind: str | None = None
    disabled = ground_truth_topic is not None and ground_truth_topic.strip().lower() == "none"
    explicit = bool(ground_truth_topic) and not disabled
    if disabled:
        choice["ground_truth"] = "disabled by the caller"
    elif ground_truth_topic:
        gt = _require(by_topic, ground_truth_topic, POSE_KINDS + ("tf",), "ground truth", log)
        check_decodable(gt)
        gt_kind = gt.kind
        choice["ground_truth"] = "given"
    else:
        poses = [s for s in summaries if s.kind in POSE_KINDS and by_topic[s.topic].decodable]
        topic, reason = guess_ground_truth_topic(poses)
        if topic is not None:
            gt, gt_kind = by_topic[topic], by_topic[topic].kind
            choice["ground_truth"] = reason
        elif [c for c in tf_dynamic if c.decodable]:
            gt = next(c for c in tf_dynamic if c.decodable)
            gt_kind = "tf"
            choice["ground_truth"] = f"guessed: {gt.topic} (used if it moves the camera frame); {reason}"
        else:
            choice["ground_truth"] = f"none found ({reason}, no /tf)"
    return _Plan(left, right, left_info, right_info, gt, gt_kind, explicit, tf_static, choice)


# ------------------------------------------------------------------------------------ calibration, tf


@dataclass
class _Start:
    """What is read once from the start of the log: /tf_static, the first calibrations and first images."""

    static: list[StampedTransform]
    cameras: dict[str, CameraModel]
    first: dict[str, ImageHead]
    sizes: dict[str, tuple[int, int]]


def _read_start(log: McapLog, plan: _Plan, window: tuple[int | None, int | None], need_cameras: bool) -> _Start:
    """Every ``/tf_static`` transform (no time window), the first calibration message of each camera
    (calibrations are taken as constant) and the first image of each side in the window, in as few chunks
    as possible: one pass that stops as soon as it has them all when the ``/tf_static`` counts are known."""
    start = _Start([], {}, {}, {})
    info_sides = ({plan.left_info.topic: "left", plan.right_info.topic: "right"}
                  if need_cameras and plan.left_info and plan.right_info else {})
    if need_cameras and len(info_sides) < 2:
        raise InputError(f"{log.path}: left and right calibration topics are the same", code="no_calibration")
    image_sides = plan.image_topics
    static_left = {c.topic: c.count for c in plan.tf_static}
    windowed = window != (None, None)
    separate_static = any(n < 0 for n in static_left.values())

    def add_static(channel: ChannelInfo, payload: Any) -> None:
        start.static.extend(transforms_from_message(log.decode(channel, payload), channel.schema_name, channel.topic))

    def add_image(channel: ChannelInfo, payload: Any) -> None:
        side = image_sides[channel.topic]
        if side in start.first:
            return
        head = read_image_head(payload, channel.schema_name, channel.topic)
        check_image_head(head, channel.topic)
        start.first[side] = head
        start.sizes[side] = (decode_image(payload, head, channel.topic).shape[1::-1] if head.compressed
                             else (head.width, head.height))

    if separate_static:
        for channel, _, payload in log.payloads(list(static_left)):
            add_static(channel, payload)
        static_left = {}
    topics = list(static_left) + list(info_sides) + ([] if windowed else list(image_sides))
    iterator = log.payloads(topics)
    for channel, _, payload in iterator:
        if channel.topic in static_left:
            add_static(channel, payload)
            static_left[channel.topic] -= 1
        elif channel.topic in info_sides:
            side = info_sides[channel.topic]
            if side not in start.cameras:
                start.cameras[side] = camera_model_from_message(log.decode(channel, payload), channel.schema_name)
        else:
            add_image(channel, payload)
        if (all(n <= 0 for n in static_left.values()) and len(start.cameras) == len(info_sides)
                and (windowed or len(start.first) == 2)):
            iterator.close()
            break
    if windowed:
        for channel in (plan.left, plan.right):
            for _, _, payload in log.payloads([channel.topic], *window):
                add_image(channel, payload)
                break
    for topic, side in info_sides.items():
        if side not in start.cameras:
            raise InputError(f"{log.path}: the {side} calibration topic {topic} has no messages" + _salvage_suffix(log),
                             code="no_calibration")
    return start


def _static_tree(static: list[StampedTransform]) -> TransformTree:
    tree = TransformTree()
    for transform in static:
        tree.add(transform, static=True)
    return tree


def _tf_baseline(static: list[StampedTransform], left_frame: str, right_frame: str) -> float | None:
    """The right optical frame's x position in the left optical frame from ``/tf_static``, metres."""
    if not left_frame or not right_frame:
        return None
    tree = _static_tree(static)
    if left_frame not in tree.frames or right_frame not in tree.frames or not tree.connected(left_frame, right_frame):
        return None
    T_left_right, ok = tree.lookup(left_frame, right_frame, np.zeros(1, dtype=np.int64))
    return float(T_left_right[0, 0, 3]) if ok[0] else None


# ------------------------------------------------------------------------------------------------ scan


def _in_window(log_time: int, window: tuple[int | None, int | None]) -> bool:
    start, end = window
    return (start is None or log_time >= start) and (end is None or log_time < end)


def _read_window(plan: _Plan, window: tuple[int | None, int | None]) -> tuple[int | None, int | None]:
    start, end = window
    if plan.ground_truth is None:
        return start, end
    return (None if start is None else start - GROUND_TRUTH_MARGIN_NS,
            None if end is None else end + GROUND_TRUTH_MARGIN_NS)


@dataclass
class _Held:
    """An image message in hand: its payload, the fields before its pixels, its channel and log time."""

    payload: Any
    head: ImageHead
    channel: ChannelInfo
    log_time: int


class _Scan:
    """One pass over the images of the window and the ground-truth messages around it.

    Each image's header is checked (encoding, size, stamps increasing; a repeated stamp is counted in
    ``duplicates`` and skipped), left and right are paired as their stamps arrive
    (:class:`~model.data.stereo_pairing.StreamingPairer`), and every ``stride``-th pair is kept up to
    ``max_frames``; the pass stops reading images at the last pair ``max_frames`` allows (``stopped_early``),
    reading ground truth on for :data:`GROUND_TRUTH_MARGIN_NS` of log time.

    With ``with_payloads`` the kept pairs come out of :meth:`kept_pairs` with their payloads, for decoding
    in the same pass; an image waiting for its partner's decision is held in a look-ahead of
    :data:`LOOKAHEAD_IMAGES` per side, and the oldest beyond that is read again if it pairs (``rereads``).
    Without it only the fields before the pixels are read.

    Attributes (complete once :meth:`kept_pairs` is exhausted):
        pairer: the pairing, with the stamps of every image read (by side, in stream order).
        kept: ``(left positions, right positions)`` of the kept pairs.
        duplicates: images skipped per side for repeating the previous stamp.
        gt_samples, tf_samples: transforms of the ground-truth topic (pose/odometry, or ``/tf``).
    """

    def __init__(self, log: McapLog, plan: _Plan, window: tuple[int | None, int | None],
                 sizes: dict[str, tuple[int, int]], tolerance_ns: int, stride: int, max_frames: int | None,
                 with_payloads: bool) -> None:
        self.log, self.plan, self.window, self.sizes = log, plan, window, sizes
        self.stride, self.max_frames, self.with_payloads = int(stride), max_frames, with_payloads
        self.pairer = StreamingPairer(tolerance_ns)
        self.kept = (array("q"), array("q"))
        self.duplicates = {side: 0 for side in SIDES}
        self.gt_samples: list[StampedTransform] = []
        self.tf_samples: list[StampedTransform] = []
        self.stopped_early = False
        self.rereads = 0
        self._pairs_seen = 0
        self._held: tuple[dict[int, _Held], dict[int, _Held]] = ({}, {})  # position -> image with its payload
        self._dropped: tuple[dict[int, int], dict[int, int]] = ({}, {})  # position -> log time, payload dropped
        self._last_image_log_time: int | None = None
        # Images each side will send, when the summary says and no window cuts them: a side that has sent
        # them all has ended, and the other side's images need not wait for it (a camera that stopped).
        self._expected = [sum(c.count for c in log.topic_channels(topic)) if window == (None, None)
                          and all(c.count >= 0 for c in log.topic_channels(topic)) else None
                          for topic in (plan.left.topic, plan.right.topic)]
        self._received = [0, 0]

    def kept_pairs(self) -> Iterator[tuple[int, int, _Held | None, _Held | None]]:
        """``(left position, right position, left image, right image)`` of each kept pair as it is decided
        (the images None without ``with_payloads``)."""
        plan = self.plan
        sides = {plan.left.topic: LEFT, plan.right.topic: RIGHT}
        gt_topic = plan.ground_truth.topic if plan.ground_truth is not None else None
        topics = list(sides) + ([gt_topic] if gt_topic is not None else [])
        head_bytes = IMAGE_HEAD_BYTES if not self.with_payloads and gt_topic is None else None
        samples = self.tf_samples if plan.gt_kind == "tf" else self.gt_samples
        gt_end: int | None = None  # set when the frame limit is reached: ground truth is read up to here
        iterator = self.log.payloads(topics, *_read_window(plan, self.window), head_bytes=head_bytes)
        try:
            for channel, log_time, payload in iterator:
                if channel.topic == gt_topic:
                    if gt_end is not None and log_time >= gt_end:
                        break
                    samples.extend(transforms_from_message(self.log.decode(channel, payload), channel.schema_name,
                                                           channel.topic))
                    continue
                if gt_end is not None or not _in_window(log_time, self.window):
                    continue
                decided = self._add_image(sides[channel.topic], channel, log_time, payload, head_bytes is not None)
                yield from self._take(decided)
                if self._frame_limit_reached():
                    self.stopped_early = True
                    if gt_topic is None:
                        break
                    gt_end = (self._last_image_log_time or log_time) + GROUND_TRUTH_MARGIN_NS
            else:
                yield from self._take(self.pairer.finish())
        finally:
            iterator.close()
            self._held, self._dropped = ({}, {}), ({}, {})

    def _frame_limit_reached(self) -> bool:
        return self.max_frames is not None and len(self.kept[LEFT]) >= self.max_frames

    def _add_image(self, stream: int, channel: ChannelInfo, log_time: int, payload: Any,
                   partial: bool) -> list[tuple[int, int]]:
        side = SIDES[stream]
        head = read_image_head(payload, channel.schema_name, channel.topic, partial=partial)
        if not head.compressed or head.encoding:  # a cut Foxglove CompressedImage has its format after the data
            check_image_head(head, channel.topic)
        if not head.compressed and (head.width, head.height) != self.sizes[side]:
            w, h = self.sizes[side]
            raise InputError(f"{channel.topic}: image size changes from {w}x{h} to {head.width}x{head.height} at "
                             f"stamp {head.stamp_ns} ns", code="size_mismatch")
        self._received[stream] += 1
        expected = self._expected[stream]
        if expected is not None and self._received[stream] > expected:
            raise InputError(f"{self.log.path}: {channel.topic} has more messages than the log's summary counts "
                             f"({expected}); the file is corrupt or changed", code="mcap_corrupt")
        ended = self._received[stream] == expected
        stamps = self.pairer.stamps[stream]
        if stamps and head.stamp_ns <= stamps[-1]:
            if head.stamp_ns != stamps[-1]:
                raise InputError(
                    f"{channel.topic}: header stamps go backwards at image {len(stamps) + self.duplicates[side]} "
                    f"({head.stamp_ns} ns after {stamps[-1]} ns); the log's stamps are not monotonic",
                    code="non_monotonic_stamps")
            self.duplicates[side] += 1
            return self.pairer.end(stream) if ended else []
        self._last_image_log_time = log_time
        if self.with_payloads:
            held = self._held[stream]
            held[len(stamps)] = _Held(payload, head, channel, log_time)
            if len(held) > LOOKAHEAD_IMAGES:  # drop the oldest payload; it is read again if it pairs
                position = next(iter(held))
                self._dropped[stream][position] = held.pop(position).log_time
        decided = self.pairer.add(stream, head.stamp_ns)
        return decided + self.pairer.end(stream) if ended else decided

    def _take(self, decided: list[tuple[int, int]]) -> Iterator[tuple[int, int, _Held | None, _Held | None]]:
        """Apply stride and frame limit to the decisions; release the images of the others."""
        for i, j in decided:
            keep = False
            if i >= 0 and j >= 0:
                keep = not self._frame_limit_reached() and self._pairs_seen % self.stride == 0
                self._pairs_seen += 1
            left, right = self._release(LEFT, i, keep), self._release(RIGHT, j, keep)
            if keep:
                self.kept[LEFT].append(i)
                self.kept[RIGHT].append(j)
                yield i, j, left, right

    def _release(self, stream: int, position: int, keep: bool) -> _Held | None:
        """Stop holding an image; with ``keep`` return it with its payload (read again if it was dropped)."""
        if position < 0 or not self.with_payloads:
            return None
        image = self._held[stream].pop(position, None)
        log_time = self._dropped[stream].pop(position, None)
        if keep and image is None and log_time is not None:
            image = self._read_again(stream, position, log_time)
        return image if keep else None

    def _read_again(self, stream: int, position: int, log_time: int) -> _Held:
        """An image dropped from the look-ahead, found again by its log time and header stamp."""
        self.rereads += 1
        topic = (self.plan.left, self.plan.right)[stream].topic
        stamp = self.pairer.stamps[stream][position]
        for channel, _, payload in self.log.payloads([topic], log_time, log_time + 1):
            head = read_image_head(payload, channel.schema_name, topic)
            if head.stamp_ns == stamp:
                return _Held(payload, head, channel, log_time)
        raise InputError(f"{self.log.path}: the {topic} image at stamp {stamp} ns is missing now (did the file "
                         "change?)", code="mcap_changed")


@dataclass
class _Pairs:
    """What a complete scan found: the kept pairs, the diagnostics and the ground truth at the kept frames.

    Attributes:
        left_stamps, right_stamps: ``(N,)`` int64 header stamps of the kept pairs, nanoseconds.
        frame_indices: ``(N,)`` int64 position of each kept left image among the window's left images.
        info: the counts of :data:`PAIRING_INFO_KEYS` for ``StereoSequence.info``.
        ground_truth, gt_info: the left camera's trajectory at the kept frames (or None) and how it was found.
    """

    left_stamps: np.ndarray
    right_stamps: np.ndarray
    frame_indices: np.ndarray
    info: dict[str, Any]
    ground_truth: Trajectory | None
    gt_info: dict[str, Any] | None


PAIRING_INFO_KEYS = ("images", "pairs", "frames", "unmatched", "unmatched_by_side", "dropped", "dropped_by_side",
                     "duplicates", "max_pair_offset_s", "rate_hz", "index_stopped_early", "reread_images")
"""``info`` entries that need a pass over the images (None until it has run: ``index_pass=False``)."""


def _settle(scan: _Scan, pair_tolerance_s: float, static: list[StampedTransform], camera_frame: str,
            gt_frames: tuple[str, str] | None) -> _Pairs:
    """The outcome of a complete scan.

    Raises:
        InputError: no pairs, or explicitly requested ground truth that cannot be composed.
    """
    plan, log = scan.plan, scan.log
    left_ns = np.frombuffer(scan.pairer.stamps[LEFT], dtype=np.int64)
    right_ns = np.frombuffer(scan.pairer.stamps[RIGHT], dtype=np.int64)
    if scan.pairer.pairs == 0:
        closest = nearest_offset_ns(left_ns, right_ns)
        raise InputError(
            f"{log.path}: no stereo pairs: none of the {len(left_ns)} left images ({plan.left.topic}) and "
            f"{len(right_ns)} right images ({plan.right.topic}) have header stamps within "
            f"{pair_tolerance_s * 1e3:.3g} ms (closest: {closest / 1e6:.3g} ms); check the topics or pair_tolerance_s",
            code="no_pairs")
    kept_left = np.frombuffer(scan.kept[LEFT], dtype=np.int64).copy()
    kept_right = np.frombuffer(scan.kept[RIGHT], dtype=np.int64)
    left_stamps, right_stamps = left_ns[kept_left], right_ns[kept_right]
    ground_truth, gt_info = _ground_truth(plan, scan, static, camera_frame, gt_frames, left_stamps, kept_left)
    unmatched = {"left": scan.pairer.unmatched[LEFT], "right": scan.pairer.unmatched[RIGHT]}
    dropped = {"left": count_dropped(left_ns), "right": count_dropped(right_ns)}
    info = {
        "images": {"left": int(len(left_ns)), "right": int(len(right_ns))},
        "pairs": int(scan.pairer.pairs),
        "frames": int(len(kept_left)),
        "unmatched": int(sum(unmatched.values())),
        "unmatched_by_side": unmatched,
        "dropped": int(sum(dropped.values())),
        "dropped_by_side": dropped,
        "duplicates": dict(scan.duplicates),
        "max_pair_offset_s": scan.pairer.max_offset_ns / 1e9,
        "rate_hz": median_rate_hz(left_ns),
        "index_stopped_early": scan.stopped_early,
        "reread_images": scan.rereads,
    }
    return _Pairs(left_stamps, right_stamps, kept_left, info, ground_truth, gt_info)


# ---------------------------------------------------------------------------------------- ground truth


def _ground_truth(plan: _Plan, scan: _Scan, static: list[StampedTransform], camera_frame: str,
                  gt_frames: tuple[str, str] | None, stamps_ns: np.ndarray,
                  frame_indices: np.ndarray) -> tuple[Trajectory | None, dict[str, Any] | None]:
    """The left camera's ``T_world_cam`` at ``stamps_ns`` from the chosen ground-truth source."""
    if plan.ground_truth is None or plan.gt_kind is None:
        return None, None
    info: dict[str, Any] = {"topic": plan.ground_truth.topic, "type": plan.ground_truth.schema_name,
                            "how": plan.choice.get("ground_truth"), "notes": []}
    notes: list[str] = info["notes"]

    def refuse(message: str) -> tuple[None, dict[str, Any]]:
        if plan.gt_explicit or gt_frames is not None:
            raise InputError(f"ground truth from {plan.ground_truth.topic}: {message}", code="bad_ground_truth")
        notes.append(message + "; no ground truth used")
        info["frames"] = None
        return None, info

    tree = _static_tree(static)
    if plan.gt_kind == "tf":
        for sample in scan.tf_samples:
            tree.add(sample)
        if gt_frames is not None:
            world, child = (normalise_frame(f) for f in gt_frames)
            if world not in tree.frames:
                return refuse(f"frame {world!r} is not in /tf")
            source = camera_frame if camera_frame and tree.connected(world, camera_frame) else child
            if source != camera_frame:
                notes.append(f"camera frame {camera_frame!r} is not linked to {world!r}; used {child!r} as the camera")
            if not tree.connected(world, source):
                return refuse(f"frames {world!r} and {source!r} are not connected in /tf")
        else:
            if not camera_frame or camera_frame not in tree.frames:
                return refuse(f"the camera frame {camera_frame!r} does not appear in /tf or /tf_static")
            world = tree.root_of(camera_frame)
            source = camera_frame
            if not tree.has_dynamic_between(world, camera_frame):
                return refuse(f"no moving transform links {camera_frame!r} to its root {world!r}")
    else:
        samples = scan.gt_samples
        if not samples:
            return refuse("no messages in the time window")
        world = normalise_frame(gt_frames[0]) if gt_frames else (samples[0].parent or "world")
        child = normalise_frame(gt_frames[1]) if gt_frames else samples[0].child
        if child is None:
            child = camera_frame or "camera"
            notes.append(f"{plan.ground_truth.schema_name} names no child frame; taken as the pose of the camera "
                         f"({child!r}); pass gt_frames=(parent, child) if it locates another frame")
        moving = TransformTree()
        for sample in samples:
            moving.add(StampedTransform(sample.stamp_ns, world, child, sample.T_parent_child))
        T_world_child, valid = moving.lookup(world, child, stamps_ns)
        T_child_cam = np.eye(4)
        source = child
        if camera_frame and camera_frame != child:
            if child in tree.frames and camera_frame in tree.frames and tree.connected(child, camera_frame):
                T_child_cam = tree.lookup(child, camera_frame, np.zeros(1, dtype=np.int64))[0][0]
                source = camera_frame
            else:
                notes.append(f"no /tf_static link between {child!r} and the camera frame {camera_frame!r}; "
                             f"used the pose of {child!r} as the camera's")
        info["frames"] = [world, source]
        info["chain"] = [source] + ([child] if source != child else []) + [world]
        return _trajectory_or_none(T_world_child @ T_child_cam, valid, stamps_ns, frame_indices, info)
    T_world_cam, valid = tree.lookup(world, source, stamps_ns)
    info["frames"] = [world, source]
    info["chain"] = tree.ancestors(source)
    if tree.conflicts:
        notes.extend(tree.conflicts[:3])
    return _trajectory_or_none(T_world_cam, valid, stamps_ns, frame_indices, info)


def _trajectory_or_none(T_world_cam: np.ndarray, valid: np.ndarray, stamps_ns: np.ndarray, frame_indices: np.ndarray,
                        info: dict[str, Any]) -> tuple[Trajectory | None, dict[str, Any]]:
    info["poses"] = int(valid.sum())
    info["of_frames"] = int(len(valid))
    if not valid.any():
        info["notes"].append("the ground truth does not cover the time span of the images")
        return None, info
    if not valid.all():
        info["notes"].append(f"{int((~valid).sum())} frames lie outside the ground truth's time span or gaps")
    return Trajectory(T_world_cam[valid], stamps_ns[valid] / 1e9, frame_indices[valid]), info


# --------------------------------------------------------------------------------------------- frames


class _Frames:
    """The sequence's ``open_frames``: the kept pairs decoded (and rectified) in order.

    Once the kept pairs are known (``pairs``: from the index pass at open, or from a first complete
    iteration), an iteration reads the image topics of the window and decodes the images whose stamps are
    kept. Before that, an iteration is the one pass of ``new_scan``: it pairs while it decodes, and when it
    completes it fills in ``sequence`` (``length``, ``ground_truth`` and the :data:`PAIRING_INFO_KEYS` of
    ``info``) through ``settle``.
    """

    def __init__(self, log: McapLog, plan: _Plan, window: tuple[int | None, int | None], size: tuple[int, int],
                 rectifiers: tuple[Rectifier | None, Rectifier | None], new_scan: Callable[[], _Scan],
                 settle: Callable[[_Scan], _Pairs], pairs: _Pairs | None) -> None:
        self.log, self.plan, self.window, self.size, self.rectifiers = log, plan, window, size, rectifiers
        self.new_scan, self.settle, self.pairs = new_scan, settle, pairs
        self.sequence: StereoSequence | None = None

    def __call__(self) -> Iterator[StereoFrame]:
        return self._kept_frames(self.pairs) if self.pairs is not None else self._one_pass()

    def _one_pass(self) -> Iterator[StereoFrame]:
        scan = self.new_scan()
        for i, _, left, right in scan.kept_pairs():
            assert left is not None and right is not None
            yield StereoFrame(i, left.head.stamp_ns / 1e9, self._image(left, 0), self._image(right, 1))
        pairs = self.settle(scan)
        if self.pairs is None:
            self.pairs = pairs
            if self.sequence is not None:
                self.sequence.length = len(pairs.frame_indices)
                self.sequence.ground_truth = pairs.ground_truth
                _record_pairs(self.sequence.info, pairs, self.plan)

    def _kept_frames(self, pairs: _Pairs) -> Iterator[StereoFrame]:
        n = len(pairs.frame_indices)
        if n == 0:
            return
        sides = self.plan.image_topics
        needed = {"left": pairs.left_stamps, "right": pairs.right_stamps}
        used = {side: np.zeros(n, dtype=bool) for side in SIDES}
        pending: dict[int, list[Any]] = {}
        next_pos = 0
        for channel, log_time, payload in self.log.payloads(list(sides), *self.window):
            side = sides[channel.topic]
            head = read_image_head(payload, channel.schema_name, channel.topic)
            stamps = needed[side]
            k = int(np.searchsorted(stamps, head.stamp_ns))
            if k >= n or stamps[k] != head.stamp_ns or used[side][k]:
                continue
            used[side][k] = True
            slot = pending.setdefault(k, [None, None])
            slot[0 if side == "left" else 1] = _Held(payload, head, channel, log_time)
            while next_pos in pending and None not in pending[next_pos]:
                left, right = pending.pop(next_pos)
                yield StereoFrame(int(pairs.frame_indices[next_pos]), int(pairs.left_stamps[next_pos]) / 1e9,
                                  self._image(left, 0), self._image(right, 1))
                next_pos += 1
                if next_pos == n:
                    return
        raise InputError(f"{self.log.path}: {n - next_pos} of the {n} stereo pairs found when the log was opened are "
                         "missing now (did the file change?)", code="mcap_changed")

    def _image(self, image: _Held, which: int) -> np.ndarray:
        pixels = decode_image(image.payload, image.head, image.channel.topic)
        if pixels.shape[1::-1] != self.size:
            raise InputError(f"{image.channel.topic}: image at stamp {image.head.stamp_ns} ns is {pixels.shape[1]}x"
                             f"{pixels.shape[0]}, expected {self.size[0]}x{self.size[1]}", code="size_mismatch")
        rectifier = self.rectifiers[which]
        return pixels if rectifier is None else rectifier(pixels)


def _record_pairs(info: dict[str, Any], pairs: _Pairs, plan: _Plan) -> None:
    """Write what a complete scan found into a sequence's ``info``."""
    info.update(pairs.info)
    info["ground_truth"] = pairs.gt_info
    used = pairs.ground_truth is not None and plan.ground_truth is not None
    info["topics"]["ground_truth"] = plan.ground_truth.topic if used else None


# ----------------------------------------------------------------------------------------------- open


def _check_options(pair_tolerance_s: float, stride: int, start_s: float | None, end_s: float | None,
                   max_frames: int | None, gt_frames: Any) -> None:
    if not (isinstance(pair_tolerance_s, (int, float)) and np.isfinite(pair_tolerance_s) and pair_tolerance_s >= 0):
        raise InputError(f"pair_tolerance_s must be a number >= 0, got {pair_tolerance_s!r}", code="bad_parameter")
    if isinstance(stride, bool) or not isinstance(stride, (int, np.integer)) or stride < 1:
        raise InputError(f"stride must be an integer >= 1, got {stride!r}", code="bad_parameter")
    if max_frames is not None and (isinstance(max_frames, bool) or not isinstance(max_frames, (int, np.integer))
                                   or max_frames < 1):
        raise InputError(f"max_frames must be an integer >= 1 or None, got {max_frames!r}", code="bad_parameter")
    for name, value in (("start_s", start_s), ("end_s", end_s)):
        if value is not None and not (isinstance(value, (int, float)) and np.isfinite(value)):
            raise InputError(f"{name} must be a number of seconds, got {value!r}", code="bad_parameter")
    if start_s is not None and end_s is not None and end_s <= start_s:
        raise InputError(f"the time window is empty: end_s={end_s} <= start_s={start_s}", code="bad_parameter")
    if gt_frames is not None and (len(gt_frames) != 2 or not all(isinstance(f, str) and f for f in gt_frames)):
        raise InputError(f"gt_frames must be (parent frame, child frame), got {gt_frames!r}", code="bad_parameter")


def open_mcap(path: str | os.PathLike, *, left_topic: str | None = None, right_topic: str | None = None,
              left_info_topic: str | None = None, right_info_topic: str | None = None,
              ground_truth_topic: str | None = None, gt_frames: tuple[str, str] | None = None,
              calibration: StereoCalibration | None = None, pair_tolerance_s: float = 0.005, stride: int = 1,
              start_s: float | None = None, end_s: float | None = None, max_frames: int | None = None,
              rectify: bool | None = None, index_pass: bool = True) -> StereoSequence:
    """Open a stereo MCAP log as a streaming sequence (see the module docstring for the conventions).

    Args:
        path: the ``.mcap`` file.
        left_topic, right_topic: image topics; guessed when both are None, the partner guessed when one is given.
        left_info_topic, right_info_topic: calibration topics (CameraInfo / CameraCalibration); guessed if None.
        ground_truth_topic: a PoseStamped / Odometry / PoseInFrame topic, or ``/tf``; None or ``""`` guesses,
            ``"none"`` disables ground truth.
        gt_frames: ``(parent, child)``: the world frame and the frame the ground truth moves (vehicle, IMU or
            camera). The camera's trajectory goes through ``/tf_static`` from that frame to the camera's optical
            frame when they are linked. Guessed when None.
        calibration: a rectified calibration that overrides the log's (no calibration topics are then needed).
        pair_tolerance_s: the largest left/right header stamp difference of a pair, seconds.
        stride: keep every ``stride``-th pair, starting with the first.
        start_s, end_s: time window in seconds after the first message of the log (log time).
        max_frames: keep at most this many pairs (the pass over the images then stops at the last one).
        rectify: True always remaps with the log's calibration, False never, None when the images are raw
            and the calibration has distortion, a rotation or ``K != P`` (topics named ``*rect*`` are taken as
            rectified).
        index_pass: True pairs the images at open (a pass that reads every image's header), so ``length``,
            ``ground_truth`` and the counts in ``info`` are known before the first frame (``tgvo inspect``).
            False skips it: the first iteration pairs while it decodes, one pass over the log (what a job
            does); until it completes, ``length`` and ``ground_truth`` are None and the counts in ``info``
            (:data:`PAIRING_INFO_KEYS`) are None, and it fills them in when it does. Pairs and frames are the
            same either way; without the index pass, stamps going backwards and a log without pairs are
            reported by that first iteration instead of at open.

    Returns:
        A :class:`StereoSequence` with ``length`` (see ``index_pass``), ``ground_truth`` when found, and
        ``info`` holding the topics chosen, ``pairs``, ``unmatched``, ``dropped``, ``duplicates``, calibration
        facts, salvage notes.

    Raises:
        InputError: not an MCAP file, no usable stereo topics, no calibration, bad baseline, size mismatch,
            unsupported encodings or schemas, non-monotonic stamps, or no pairs after matching.
    """
    _check_options(pair_tolerance_s, stride, start_s, end_s, max_frames, gt_frames)
    log = McapLog(path)
    notes: list[str] = []
    if log.salvage is not None:
        notes.append(f"the file is truncated or its summary is unreadable ({log.salvage['error']}); read the "
                     f"{log.salvage['messages_before_cut']} messages before the cut in file order")
    plan = _choose_topics(log, left_topic, right_topic, left_info_topic, right_info_topic, ground_truth_topic,
                          need_calibration=calibration is None)
    window = (None if start_s is None else log.start_ns + int(round(start_s * 1e9)),
              None if end_s is None else log.start_ns + int(round(end_s * 1e9)))
    start = _read_start(log, plan, window, need_cameras=calibration is None)
    static = start.static
    cameras = (start.cameras["left"], start.cameras["right"]) if calibration is None else None

    for side, topic in (("left", plan.left.topic), ("right", plan.right.topic)):
        if side not in start.first:
            where = "in the time window" if start_s is not None or end_s is not None else "in the log"
            raise InputError(f"{log.path}: no {side} images on {topic} {where}" + _salvage_suffix(log),
                             code="no_images")
    if start.sizes["left"] != start.sizes["right"]:
        (lw, lh), (rw, rh) = start.sizes["left"], start.sizes["right"]
        raise InputError(f"{log.path}: left images ({plan.left.topic}) are {lw}x{lh} but right images "
                         f"({plan.right.topic}) are {rw}x{rh}", code="size_mismatch")
    width, height = start.sizes["left"]
    camera_frame = start.first["left"].frame_id or (cameras[0].frame_id if cameras else "")
    camera_frame = normalise_frame(camera_frame)

    rectifiers: tuple[Rectifier | None, Rectifier | None] = (None, None)
    if calibration is not None:
        if (calibration.width, calibration.height) != (width, height):
            raise InputError(f"the given calibration is for {calibration.width}x{calibration.height} images but the "
                             f"log's images are {width}x{height}", code="size_mismatch")
        calibration_info: dict[str, Any] = {"source": "caller"}
    else:
        assert cameras is not None and plan.left_info is not None and plan.right_info is not None
        for camera, topic in zip(cameras, (plan.left_info.topic, plan.right_info.topic)):
            if (camera.width, camera.height) != (width, height):
                raise InputError(f"{topic}: calibration is for {camera.width}x{camera.height} images but the images "
                                 f"are {width}x{height} (binning and ROI are not supported)", code="size_mismatch")
        right_frame = normalise_frame(start.first["right"].frame_id or cameras[1].frame_id)
        left_frame = normalise_frame(start.first["left"].frame_id or cameras[0].frame_id)
        rectified: RectifiedStereo = rectified_stereo(
            cameras[0], cameras[1], topics=(plan.left_info.topic, plan.right_info.topic), rectify=rectify,
            already_rectified="rect" in plan.left.topic.lower(),
            tf_baseline_m=_tf_baseline(static, left_frame, right_frame), tf_frames=(left_frame, right_frame))
        calibration = rectified.calibration
        calibration_info = rectified.info
        rectifiers = (rectified.left, rectified.right)

    tolerance_ns = int(round(pair_tolerance_s * 1e9))

    def new_scan(with_payloads: bool) -> _Scan:
        return _Scan(log, plan, window, start.sizes, tolerance_ns, stride, max_frames, with_payloads)

    def settle(scan: _Scan) -> _Pairs:
        return _settle(scan, pair_tolerance_s, static, camera_frame, gt_frames)

    pairs: _Pairs | None = None
    if index_pass:
        scan = new_scan(with_payloads=False)
        for _ in scan.kept_pairs():
            pass
        pairs = settle(scan)

    info: dict[str, Any] = {
        "source": "mcap",
        "path": str(log.path),
        "read_mode": log.mode,
        "topics": {
            "left": plan.left.topic, "right": plan.right.topic,
            "left_info": plan.left_info.topic if plan.left_info else None,
            "right_info": plan.right_info.topic if plan.right_info else None,
            "ground_truth": None,
            "tf_static": [c.topic for c in plan.tf_static],
        },
        "topic_choice": plan.choice,
        "index_pass": bool(index_pass),
        **{key: None for key in PAIRING_INFO_KEYS},
        "pair_tolerance_s": float(pair_tolerance_s),
        "stride": int(stride),
        "max_frames": None if max_frames is None else int(max_frames),
        "window_s": None if start_s is None and end_s is None else [start_s, end_s],
        "image_size": [int(width), int(height)],
        "encodings": {"left": start.first["left"].encoding, "right": start.first["right"].encoding},
        "camera_frame": camera_frame,
        "calibration": calibration_info,
        "baseline_m": float(calibration.baseline_m),
        "ground_truth": None,
        "salvage": log.salvage,
        "notes": notes,
    }
    if pairs is not None:
        _record_pairs(info, pairs, plan)
    frames = _Frames(log, plan, window, (int(width), int(height)), rectifiers, lambda: new_scan(with_payloads=True),
                     settle, pairs)
    sequence = StereoSequence(calibration=calibration, open_frames=frames,
                              length=None if pairs is None else len(pairs.frame_indices),
                              ground_truth=None if pairs is None else pairs.ground_truth, name=Path(path).stem,
                              info=info)
    frames.sequence = sequence
    return sequence


# -------------------------------------------------------------------------------------------- inspect


def inspect_mcap(path: str | os.PathLike, **options: Any) -> dict[str, Any]:
    """What ``tgvo inspect`` reports: every topic (type, count, rate) and what a job would read.

    ``options`` are :func:`open_mcap`'s keywords. When the log cannot be used as a stereo sequence, the topic
    table is still filled in and ``error`` / ``error_code`` say why.

    Raises:
        InputError: the file is missing or not an MCAP file (there is nothing to report then).
    """
    log = McapLog(path)
    duration_s = max(log.end_ns - log.start_ns, 0) / 1e9
    topics = []
    for topic, channel in sorted(_topics_table(log).items()):
        count = sum(c.count for c in log.topic_channels(topic)) if channel.count >= 0 else None
        topics.append({
            "topic": topic, "type": channel.schema_name or None, "schema_encoding": channel.schema_encoding or None,
            "message_encoding": channel.message_encoding, "kind": channel.kind, "count": count,
            "rate_hz": (count - 1) / duration_s if count and count > 1 and duration_s > 0 else None,
            "decodable": channel.decodable,
        })
    report: dict[str, Any] = {
        "path": str(log.path), "file_bytes": log.file_bytes, "read_mode": log.mode, "start_time_ns": log.start_ns,
        "duration_s": duration_s, "topics": topics, "salvage": log.salvage,
        "left_topic": None, "right_topic": None, "left_info_topic": None, "right_info_topic": None,
        "pairs": 0, "frames": 0, "unmatched": None, "unmatched_by_side": None, "dropped": None,
        "image_size": None, "baseline_m": None, "calibration": None, "stereo_rate_hz": None,
        "ground_truth_topic": None, "ground_truth": None, "notes": [], "error": None, "error_code": None,
    }
    try:
        sequence = open_mcap(path, **options)
    except InputError as exc:
        report["error"], report["error_code"] = str(exc), exc.code
        return report
    info = sequence.info
    report.update(
        left_topic=info["topics"]["left"], right_topic=info["topics"]["right"],
        left_info_topic=info["topics"]["left_info"], right_info_topic=info["topics"]["right_info"],
        pairs=info["pairs"], frames=info["frames"], unmatched=info["unmatched"],
        unmatched_by_side=info["unmatched_by_side"], dropped=info["dropped"], image_size=info["image_size"],
        baseline_m=info["baseline_m"], stereo_rate_hz=info["rate_hz"],
        calibration={**sequence.calibration.to_dict(), **info["calibration"]},
        ground_truth_topic=info["topics"]["ground_truth"], ground_truth=info["ground_truth"],
        topic_choice=info["topic_choice"], max_pair_offset_s=info["max_pair_offset_s"],
        duplicates=info["duplicates"], notes=info["notes"],
    )
    return report
