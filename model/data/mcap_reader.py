"""Opening a stereo MCAP log (ROS 2 or Foxglove) as a streaming :class:`~model.sequence.StereoSequence`.

:func:`open_mcap` works in two stages and never holds more than a few images:

1. At open: choose the topics (given, or guessed by :mod:`model.data.stereo_topics`); read every
   ``/tf_static`` message, the first calibration message of each camera and the first image of each side
   (usually all in the first chunk); then one *index pass* over the image topics of the time window that
   parses only the fields before the pixels of each image (stamp, size, encoding), and a read of the
   ground-truth messages around the window. Left and right images are paired by header stamp
   (:func:`model.data.stereo_pairing.pair_by_stamp`), the stride and frame limit are applied, and the
   ground truth is interpolated to the left stamps of the kept pairs.
2. On every iteration: the image topics are read again and only the images of kept pairs are decoded
   (then rectified when the calibration says they are raw); frames come out in pair order.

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
from model.data.stereo_pairing import count_dropped, median_rate_hz, nearest_offset_ns, pair_by_stamp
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

EARLY_STOP_LAG_NS = 2_000_000_000
"""With ``max_frames``, the index pass stops this long (log time) after it has enough left images."""

SIDES = ("left", "right")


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


# ------------------------------------------------------------------------------------------ index pass


@dataclass
class _Index:
    """What the index pass learnt about the images of the window."""

    stamps: dict[str, array]
    duplicates: dict[str, int]
    first: dict[str, ImageHead]
    sizes: dict[str, tuple[int, int]]
    gt_samples: list[StampedTransform]
    tf_samples: list[StampedTransform]
    stopped_early: bool = False


def _in_window(log_time: int, window: tuple[int | None, int | None]) -> bool:
    start, end = window
    return (start is None or log_time >= start) and (end is None or log_time < end)


def _read_window(plan: _Plan, window: tuple[int | None, int | None]) -> tuple[int | None, int | None]:
    start, end = window
    if plan.ground_truth is None:
        return start, end
    return (None if start is None else start - GROUND_TRUTH_MARGIN_NS,
            None if end is None else end + GROUND_TRUTH_MARGIN_NS)


def _index_pass(log: McapLog, plan: _Plan, window: tuple[int | None, int | None], start: _Start,
                left_needed: int | None) -> _Index:
    """Stamps of every image in the window (from image heads only) and the ground-truth messages around it."""
    sides = plan.image_topics
    index = _Index({s: array("q") for s in SIDES}, {s: 0 for s in SIDES}, start.first, start.sizes, [], [])
    if len(index.first) < 2:
        return index
    enough_at: int | None = None
    last_log_time: int | None = None
    iterator = log.payloads(list(sides), *window, head_bytes=IMAGE_HEAD_BYTES)
    for channel, log_time, payload in iterator:
        side = sides[channel.topic]
        head = read_image_head(payload, channel.schema_name, channel.topic, partial=True)
        if not head.compressed or head.encoding:
            check_image_head(head, channel.topic)
        if not head.compressed and (head.width, head.height) != index.sizes[side]:
            w, h = index.sizes[side]
            raise InputError(f"{channel.topic}: image size changes from {w}x{h} to {head.width}x{head.height} at "
                             f"stamp {head.stamp_ns} ns", code="size_mismatch")
        stamps = index.stamps[side]
        if stamps and head.stamp_ns <= stamps[-1]:
            if head.stamp_ns == stamps[-1]:
                index.duplicates[side] += 1
                continue
            raise InputError(
                f"{channel.topic}: header stamps go backwards at image {len(stamps) + index.duplicates[side]} "
                f"({head.stamp_ns} ns after {stamps[-1]} ns); the log's stamps are not monotonic",
                code="non_monotonic_stamps")
        stamps.append(head.stamp_ns)
        last_log_time = log_time
        if left_needed is not None:
            if enough_at is None and len(index.stamps["left"]) >= left_needed:
                enough_at = log_time
            if enough_at is not None and log_time > enough_at + EARLY_STOP_LAG_NS:
                index.stopped_early = True
                iterator.close()
                break
    if plan.ground_truth is not None:
        start, end = _read_window(plan, window)
        if index.stopped_early and last_log_time is not None:
            end = last_log_time + GROUND_TRUTH_MARGIN_NS
        samples = index.tf_samples if plan.gt_kind == "tf" else index.gt_samples
        for channel, _, payload in log.payloads([plan.ground_truth.topic], start, end):
            samples.extend(transforms_from_message(log.decode(channel, payload), channel.schema_name, channel.topic))
    return index


# ---------------------------------------------------------------------------------------- ground truth


def _ground_truth(plan: _Plan, index: _Index, static: list[StampedTransform], camera_frame: str,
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
        for sample in index.tf_samples:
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
        samples = index.gt_samples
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


@dataclass
class _FramePlan:
    """What an iteration needs: the kept pairs' stamps and indices, the topics, window and rectifiers."""

    log: McapLog
    plan: _Plan
    window: tuple[int | None, int | None]
    left_stamps: np.ndarray
    right_stamps: np.ndarray
    frame_indices: np.ndarray
    size: tuple[int, int]
    rectifiers: tuple[Rectifier | None, Rectifier | None]

    def __call__(self):
        return self.frames()

    def frames(self):
        """Yield the kept pairs as :class:`StereoFrame` in index order."""
        n = len(self.frame_indices)
        if n == 0:
            return
        sides = self.plan.image_topics
        needed = {"left": self.left_stamps, "right": self.right_stamps}
        used = {side: np.zeros(n, dtype=bool) for side in SIDES}
        pending: dict[int, list[Any]] = {}
        next_pos = 0
        read_start, read_end = self.window
        for channel, _, payload in self.log.payloads(list(sides), read_start, read_end):
            side = sides[channel.topic]
            head = read_image_head(payload, channel.schema_name, channel.topic)
            stamps = needed[side]
            k = int(np.searchsorted(stamps, head.stamp_ns))
            if k >= n or stamps[k] != head.stamp_ns or used[side][k]:
                continue
            used[side][k] = True
            slot = pending.setdefault(k, [None, None])
            slot[0 if side == "left" else 1] = (payload, head, channel.topic)
            while next_pos in pending and None not in pending[next_pos]:
                left, right = pending.pop(next_pos)
                yield StereoFrame(int(self.frame_indices[next_pos]), int(self.left_stamps[next_pos]) / 1e9,
                                  self._image(left, 0), self._image(right, 1))
                next_pos += 1
                if next_pos == n:
                    return
        raise InputError(f"{self.log.path}: {n - next_pos} of the {n} stereo pairs found when the log was opened are "
                         "missing now (did the file change?)", code="mcap_changed")

    def _image(self, item: tuple[bytes, ImageHead, str], which: int) -> np.ndarray:
        data, head, topic = item
        image = decode_image(data, head, topic)
        if image.shape[1::-1] != self.size:
            raise InputError(f"{topic}: image at stamp {head.stamp_ns} ns is {image.shape[1]}x{image.shape[0]}, "
                             f"expected {self.size[0]}x{self.size[1]}", code="size_mismatch")
        rectifier = self.rectifiers[which]
        return image if rectifier is None else rectifier(image)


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
              rectify: bool | None = None) -> StereoSequence:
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
        max_frames: keep at most this many pairs (the index pass then stops early).
        rectify: True always remaps with the log's calibration, False never, None when the images are raw
            and the calibration has distortion, a rotation or ``K != P`` (topics named ``*rect*`` are taken as
            rectified).

    Returns:
        A :class:`StereoSequence` with ``length`` known, ``ground_truth`` when found, and ``info`` holding the
        topics chosen, ``pairs``, ``unmatched``, ``dropped``, ``duplicates``, calibration facts, salvage notes.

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

    left_needed = None if max_frames is None else int(1.2 * stride * max_frames) + 10
    index = _index_pass(log, plan, window, start, left_needed)
    tolerance_ns = int(round(pair_tolerance_s * 1e9))
    left_ns = np.frombuffer(index.stamps["left"], dtype=np.int64)
    right_ns = np.frombuffer(index.stamps["right"], dtype=np.int64)
    pairing = pair_by_stamp(left_ns, right_ns, tolerance_ns)
    kept = np.arange(0, len(pairing.left), stride)
    if max_frames is not None and index.stopped_early and len(kept) < max_frames:
        index = _index_pass(log, plan, window, start, None)  # too many unmatched images: read the whole window
        left_ns = np.frombuffer(index.stamps["left"], dtype=np.int64)
        right_ns = np.frombuffer(index.stamps["right"], dtype=np.int64)
        pairing = pair_by_stamp(left_ns, right_ns, tolerance_ns)
        kept = np.arange(0, len(pairing.left), stride)
    if max_frames is not None:
        kept = kept[:max_frames]

    for side, topic in (("left", plan.left.topic), ("right", plan.right.topic)):
        if side not in index.first:
            where = "in the time window" if start_s is not None or end_s is not None else "in the log"
            raise InputError(f"{log.path}: no {side} images on {topic} {where}" + _salvage_suffix(log),
                             code="no_images")
    if len(pairing.left) == 0:
        closest = nearest_offset_ns(left_ns, right_ns)
        raise InputError(
            f"{log.path}: no stereo pairs: none of the {len(left_ns)} left images ({plan.left.topic}) and "
            f"{len(right_ns)} right images ({plan.right.topic}) have header stamps within "
            f"{pair_tolerance_s * 1e3:.3g} ms (closest: {closest / 1e6:.3g} ms); check the topics or pair_tolerance_s",
            code="no_pairs")
    if index.sizes["left"] != index.sizes["right"]:
        (lw, lh), (rw, rh) = index.sizes["left"], index.sizes["right"]
        raise InputError(f"{log.path}: left images ({plan.left.topic}) are {lw}x{lh} but right images "
                         f"({plan.right.topic}) are {rw}x{rh}", code="size_mismatch")
    width, height = index.sizes["left"]
    camera_frame = index.first["left"].frame_id or (cameras[0].frame_id if cameras else "")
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
        right_frame = normalise_frame(index.first["right"].frame_id or cameras[1].frame_id)
        left_frame = normalise_frame(index.first["left"].frame_id or cameras[0].frame_id)
        rectified: RectifiedStereo = rectified_stereo(
            cameras[0], cameras[1], topics=(plan.left_info.topic, plan.right_info.topic), rectify=rectify,
            already_rectified="rect" in plan.left.topic.lower(),
            tf_baseline_m=_tf_baseline(static, left_frame, right_frame), tf_frames=(left_frame, right_frame))
        calibration = rectified.calibration
        calibration_info = rectified.info
        rectifiers = (rectified.left, rectified.right)

    kept_left = pairing.left[kept]
    stamps_ns = left_ns[kept_left]
    frame_indices = kept_left.astype(np.int64)
    ground_truth, gt_info = _ground_truth(plan, index, static, camera_frame, gt_frames, stamps_ns, frame_indices)

    unmatched = {"left": pairing.unmatched_left, "right": pairing.unmatched_right}
    dropped = {"left": count_dropped(left_ns), "right": count_dropped(right_ns)}
    info: dict[str, Any] = {
        "source": "mcap",
        "path": str(log.path),
        "read_mode": log.mode,
        "topics": {
            "left": plan.left.topic, "right": plan.right.topic,
            "left_info": plan.left_info.topic if plan.left_info else None,
            "right_info": plan.right_info.topic if plan.right_info else None,
            "ground_truth": plan.ground_truth.topic if ground_truth is not None and plan.ground_truth else None,
            "tf_static": [c.topic for c in plan.tf_static],
        },
        "topic_choice": plan.choice,
        "images": {"left": int(len(left_ns)), "right": int(len(right_ns))},
        "pairs": int(len(pairing.left)),
        "frames": int(len(kept)),
        "unmatched": int(sum(unmatched.values())),
        "unmatched_by_side": unmatched,
        "dropped": int(sum(dropped.values())),
        "dropped_by_side": dropped,
        "duplicates": dict(index.duplicates),
        "pair_tolerance_s": float(pair_tolerance_s),
        "max_pair_offset_s": pairing.max_offset_ns / 1e9,
        "rate_hz": median_rate_hz(left_ns),
        "stride": int(stride),
        "max_frames": None if max_frames is None else int(max_frames),
        "window_s": None if start_s is None and end_s is None else [start_s, end_s],
        "index_stopped_early": index.stopped_early,
        "image_size": [int(width), int(height)],
        "encodings": {"left": index.first["left"].encoding, "right": index.first["right"].encoding},
        "camera_frame": camera_frame,
        "calibration": calibration_info,
        "baseline_m": float(calibration.baseline_m),
        "ground_truth": gt_info,
        "salvage": log.salvage,
        "notes": notes,
    }
    frame_plan = _FramePlan(log, plan, window, left_ns[kept_left].copy(), right_ns[pairing.right[kept]].copy(),
                            frame_indices, (int(width), int(height)), rectifiers)
    return StereoSequence(calibration=calibration, open_frames=frame_plan, length=int(len(kept)),
                          ground_truth=ground_truth, name=Path(path).stem, info=info)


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
