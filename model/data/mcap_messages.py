"""Reading the messages of robot logs: images, camera calibrations and stamped poses.

Two families of message types are understood, each by schema name:

* ROS 2 (``cdr`` payloads, ``ros2msg`` schemas): ``sensor_msgs/msg/Image``, ``sensor_msgs/msg/CompressedImage``,
  ``sensor_msgs/msg/CameraInfo``, ``geometry_msgs/msg/PoseStamped``, ``nav_msgs/msg/Odometry``,
  ``tf2_msgs/msg/TFMessage``;
* Foxglove (``protobuf``): ``foxglove.RawImage``, ``foxglove.CompressedImage``, ``foxglove.CameraCalibration``,
  ``foxglove.PoseInFrame``, ``foxglove.Odometry``, ``foxglove.FrameTransform(s)``.

Images are read straight from the serialised bytes: :func:`read_image_head` parses only the fields before the
pixel data (stamp, frame, size, encoding), so the index pass of the MCAP reader never copies pixels, and
:func:`decode_image` turns the pixel bytes into an RGB array without an intermediate message object. The
other types are small and go through the official decoders (``mcap-ros2-support``, ``mcap-protobuf-support``).

Poses come out as :class:`StampedTransform` ``T_parent_child`` (maps points in the child frame into the
parent frame), the convention of ROS ``/tf``.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from model.errors import InputError
from model.geometry import make_transform, quaternion_to_matrix

# Schema name -> kind. ROS 1 names are listed so that a ROS 1 log is recognised and refused by name.
MESSAGE_KINDS: dict[str, str] = {
    "sensor_msgs/msg/Image": "image",
    "sensor_msgs/Image": "image",
    "foxglove.RawImage": "image",
    "sensor_msgs/msg/CompressedImage": "compressed_image",
    "sensor_msgs/CompressedImage": "compressed_image",
    "foxglove.CompressedImage": "compressed_image",
    "sensor_msgs/msg/CameraInfo": "camera_info",
    "sensor_msgs/CameraInfo": "camera_info",
    "foxglove.CameraCalibration": "camera_info",
    "geometry_msgs/msg/PoseStamped": "pose",
    "geometry_msgs/PoseStamped": "pose",
    "foxglove.PoseInFrame": "pose",
    "nav_msgs/msg/Odometry": "odometry",
    "nav_msgs/Odometry": "odometry",
    "foxglove.Odometry": "odometry",
    "tf2_msgs/msg/TFMessage": "tf",
    "tf2_msgs/TFMessage": "tf",
    "foxglove.FrameTransforms": "tf",
    "foxglove.FrameTransform": "tf",
}

IMAGE_KINDS = ("image", "compressed_image")
POSE_KINDS = ("pose", "odometry")

# (message encoding, schema encoding) pairs we can decode.
SUPPORTED_ENCODINGS = {("cdr", "ros2msg"), ("protobuf", "protobuf")}

# Raw pixel encodings -> (channels, OpenCV conversion to RGB or None for a plain copy).
RAW_ENCODINGS: dict[str, tuple[int, str | None]] = {
    "rgb8": (3, None),
    "bgr8": (3, "COLOR_BGR2RGB"),
    "8uc3": (3, "COLOR_BGR2RGB"),
    "mono8": (1, "COLOR_GRAY2RGB"),
    "8uc1": (1, "COLOR_GRAY2RGB"),
    "rgba8": (4, "COLOR_RGBA2RGB"),
    "bgra8": (4, "COLOR_BGRA2RGB"),
}


def message_kind(schema_name: str) -> str | None:
    """``"image"``, ``"compressed_image"``, ``"camera_info"``, ``"pose"``, ``"odometry"``, ``"tf"`` or None."""
    return MESSAGE_KINDS.get(schema_name)


def is_foxglove(schema_name: str) -> bool:
    """True for Foxglove protobuf schemas (``foxglove.*``)."""
    return schema_name.startswith("foxglove.")


def normalise_frame(frame_id: str) -> str:
    """tf frame names without the leading ``/`` of ROS 1 (``"/base_link"`` -> ``"base_link"``)."""
    return frame_id.lstrip("/")


# ---------------------------------------------------------------------------------------- image heads


@dataclass
class ImageHead:
    """The fields of an image message before its pixels.

    Attributes:
        stamp_ns: header stamp, integer nanoseconds (the capture time the camera driver assigned).
        frame_id: the camera's optical frame name.
        encoding: raw pixel encoding (``"rgb8"``...) or, for compressed images, the format string.
        compressed: whether the pixels are a compressed file (JPEG/PNG).
        width, height, step: raw image size in pixels and row length in bytes (0 for compressed images).
        data_offset, data_length: where the pixel bytes lie inside the serialised message.
    """

    stamp_ns: int
    frame_id: str
    encoding: str
    compressed: bool
    width: int = 0
    height: int = 0
    step: int = 0
    data_offset: int = 0
    data_length: int = 0


class _CdrCursor:
    """Minimal CDR (XCDR1) reader for the fixed layouts of image messages.

    With ``partial``, the payload may be cut short after the fields before the pixels: byte arrays are then
    not required to lie inside it.
    """

    def __init__(self, data: bytes, partial: bool = False) -> None:
        self.partial = partial
        if len(data) < 4:
            raise ValueError("payload shorter than the CDR header")
        representation = data[1] if data[0] == 0 else -1
        if representation not in (0, 1):
            raise ValueError(f"unsupported CDR representation 0x{data[0]:02x}{data[1]:02x}")
        self.order = "<" if representation == 1 else ">"
        self.data = data
        self.pos = 4

    def _align(self, size: int) -> None:
        misalign = (self.pos - 4) % size
        if misalign:
            self.pos += size - misalign

    def uint32(self) -> int:
        self._align(4)
        (value,) = struct.unpack_from(self.order + "I", self.data, self.pos)
        self.pos += 4
        return value

    def int32(self) -> int:
        self._align(4)
        (value,) = struct.unpack_from(self.order + "i", self.data, self.pos)
        self.pos += 4
        return value

    def uint8(self) -> int:
        value = self.data[self.pos]
        self.pos += 1
        return value

    def string(self) -> str:
        length = self.uint32()  # includes the terminating NUL
        end = self.pos + length
        if end > len(self.data):
            raise ValueError("string runs past the end of the payload")
        text = bytes(self.data[self.pos:max(self.pos, end - 1)]).decode("utf-8", "replace")
        self.pos = end
        return text

    def byte_sequence(self) -> tuple[int, int]:
        length = self.uint32()
        if self.pos + length > len(self.data) and not self.partial:
            raise ValueError(f"byte array of {length} bytes runs past the end of the payload")
        return self.pos, length


def _ros2_image_head(data: bytes, compressed: bool, partial: bool) -> ImageHead:
    cur = _CdrCursor(data, partial)
    sec = cur.int32()
    nanosec = cur.uint32()
    frame_id = cur.string()
    if compressed:
        fmt = cur.string()
        offset, length = cur.byte_sequence()
        return ImageHead(sec * 1_000_000_000 + nanosec, frame_id, fmt, True, data_offset=offset, data_length=length)
    height = cur.uint32()
    width = cur.uint32()
    encoding = cur.string()
    cur.uint8()  # is_bigendian: irrelevant for the 8-bit encodings we accept
    step = cur.uint32()
    offset, length = cur.byte_sequence()
    return ImageHead(sec * 1_000_000_000 + nanosec, frame_id, encoding, False, width, height, step, offset, length)


def _varint(data: bytes, pos: int) -> tuple[int, int]:
    value = 0
    shift = 0
    while True:
        byte = data[pos]
        pos += 1
        value |= (byte & 0x7F) << shift
        if byte < 0x80:
            return value, pos
        shift += 7
        if shift > 63:
            raise ValueError("varint too long")


def _protobuf_fields(data: bytes, partial: bool = False) -> dict[int, Any]:
    """Top-level fields of a protobuf message: number -> int (varint/fixed) or ``(offset, length)``.

    With ``partial`` the message may be cut short: parsing stops at the field that runs past the end.
    """
    fields: dict[int, Any] = {}
    pos = 0
    end = len(data)
    while pos < end:
        key, pos = _varint(data, pos)
        number, wire = key >> 3, key & 7
        if wire == 0:
            fields[number], pos = _varint(data, pos)
        elif wire == 1:
            (fields[number],) = struct.unpack_from("<Q", data, pos)
            pos += 8
        elif wire == 2:
            length, pos = _varint(data, pos)
            if pos + length > end:
                if partial:
                    fields[number] = (pos, length)
                    break
                raise ValueError("field runs past the end of the message")
            fields[number] = (pos, length)
            pos += length
        elif wire == 5:
            (fields[number],) = struct.unpack_from("<I", data, pos)
            pos += 4
        else:
            raise ValueError(f"unsupported protobuf wire type {wire}")
    return fields


def _protobuf_stamp_ns(data: bytes, span: tuple[int, int] | None) -> int:
    if span is None:
        return 0
    offset, length = span
    inner = _protobuf_fields(data[offset:offset + length])
    seconds = inner.get(1, 0)
    if seconds >= 1 << 63:
        seconds -= 1 << 64
    return seconds * 1_000_000_000 + inner.get(2, 0)


def _protobuf_text(data: bytes, span: tuple[int, int] | None) -> str:
    if span is None:
        return ""
    offset, length = span
    return bytes(data[offset:offset + length]).decode("utf-8", "replace")


def _foxglove_image_head(data: bytes, compressed: bool, partial: bool) -> ImageHead:
    f = _protobuf_fields(data, partial)
    stamp = _protobuf_stamp_ns(data, f.get(1))
    if compressed:  # timestamp 1, data 2, format 3, frame_id 4
        offset, length = f.get(2, (0, 0))
        return ImageHead(stamp, _protobuf_text(data, f.get(4)), _protobuf_text(data, f.get(3)), True,
                         data_offset=offset, data_length=length)
    # timestamp 1, width 2, height 3, encoding 4, step 5, data 6, frame_id 7
    offset, length = f.get(6, (0, 0))
    return ImageHead(stamp, _protobuf_text(data, f.get(7)), _protobuf_text(data, f.get(4)), False,
                     int(f.get(2, 0)), int(f.get(3, 0)), int(f.get(5, 0)), offset, length)


def read_image_head(data: bytes, schema_name: str, topic: str, partial: bool = False) -> ImageHead:
    """Parse the fields before the pixels of a serialised image message (no pixel copy).

    Args:
        data: the serialised message, or with ``partial`` its first bytes (at least up to the pixel data;
            Foxglove messages put ``frame_id`` and the compressed ``format`` after the data, so those come
            back empty from a partial payload).

    Raises:
        InputError: the payload does not parse as the message type its schema names.
    """
    kind = message_kind(schema_name)
    compressed = kind == "compressed_image"
    try:
        if is_foxglove(schema_name):
            return _foxglove_image_head(data, compressed, partial)
        return _ros2_image_head(data, compressed, partial)
    except (ValueError, IndexError, struct.error) as exc:
        raise InputError(f"{topic}: malformed {schema_name} message ({exc})", code="mcap_bad_message") from None


# ------------------------------------------------------------------------------------------ pixels


def _compressed_format(fmt: str) -> str | None:
    """``"jpeg"`` or ``"png"`` from a format string like ``"bgr8; jpeg compressed bgr8"``; None if other."""
    text = fmt.lower()
    if "compresseddepth" in text:
        return None
    if "jpeg" in text or "jpg" in text:
        return "jpeg"
    if "png" in text:
        return "png"
    return None


def check_image_head(head: ImageHead, topic: str) -> None:
    """Raise :class:`InputError` unless the image's encoding is supported and its size is consistent."""
    if head.compressed:
        if _compressed_format(head.encoding) is None:
            raise InputError(f"{topic}: unsupported compressed image format {head.encoding!r} (supported: jpeg, png)",
                             code="mcap_unsupported_encoding")
        if head.data_length == 0:
            raise InputError(f"{topic}: empty compressed image at stamp {head.stamp_ns} ns", code="mcap_bad_message")
        return
    spec = RAW_ENCODINGS.get(head.encoding.lower())
    if spec is None:
        raise InputError(
            f"{topic}: unsupported image encoding {head.encoding!r} (supported: {', '.join(sorted(RAW_ENCODINGS))})",
            code="mcap_unsupported_encoding")
    channels = spec[0]
    if head.width <= 0 or head.height <= 0:
        raise InputError(f"{topic}: image of size {head.width}x{head.height}", code="mcap_bad_message")
    if head.step < head.width * channels or head.data_length < head.step * head.height:
        raise InputError(
            f"{topic}: {head.width}x{head.height} {head.encoding} image with step {head.step} needs "
            f"{head.step * head.height} bytes, message has {head.data_length}", code="mcap_bad_message")


def decode_image(data: bytes, head: ImageHead, topic: str) -> np.ndarray:
    """Pixels of a serialised image message as ``(H,W,3)`` uint8 RGB (rows padded by ``step`` are cropped).

    Raises:
        InputError: unsupported encoding or format, inconsistent size, or an undecodable JPEG/PNG.
    """
    import cv2

    check_image_head(head, topic)
    if head.compressed:
        buf = np.frombuffer(data, np.uint8, count=head.data_length, offset=head.data_offset)
        bgr = cv2.imdecode(buf, cv2.IMREAD_COLOR)
        if bgr is None:
            raise InputError(f"{topic}: could not decode the {_compressed_format(head.encoding)} image at stamp "
                             f"{head.stamp_ns} ns", code="mcap_bad_image")
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    channels, conversion = RAW_ENCODINGS[head.encoding.lower()]
    rows = np.frombuffer(data, np.uint8, count=head.step * head.height, offset=head.data_offset)
    pixels = rows.reshape(head.height, head.step)[:, :head.width * channels].reshape(head.height, head.width, channels)
    if conversion is None:
        return np.array(pixels)  # an owned, writable copy
    return cv2.cvtColor(pixels, getattr(cv2, conversion))


# ------------------------------------------------------------------------------------- calibration


@dataclass
class CameraModel:
    """One camera's calibration as ROS CameraInfo describes it (for the raw, possibly distorted image).

    Attributes:
        width, height: image size in pixels.
        K: ``(3,3)`` intrinsics of the raw image (pixels).
        D: distortion coefficients (model ``distortion_model``; empty or all zero when undistorted).
        R: ``(3,3)`` rectifying rotation (camera frame -> rectified frame).
        P: ``(3,4)`` projection of the rectified image; ``P[0,3] = -fx * x`` where ``x`` is the camera's
            position along the rectified x axis of the reference camera (metres).
        distortion_model: ``"plumb_bob"``, ``"rational_polynomial"``, ``"equidistant"``...
        frame_id: the optical frame of the camera.
        stamp_ns: header stamp of the message it came from.
    """

    width: int
    height: int
    K: np.ndarray
    D: np.ndarray
    R: np.ndarray
    P: np.ndarray
    distortion_model: str = ""
    frame_id: str = ""
    stamp_ns: int = 0

    @property
    def is_calibrated(self) -> bool:
        """False when the message marks the camera as uncalibrated (``K[0,0] == 0``) or ``P`` is empty."""
        return bool(self.K[0, 0] > 0 and self.P[0, 0] > 0)

    @property
    def is_distorted(self) -> bool:
        """True when ``D`` has a nonzero coefficient."""
        return bool(self.D.size and np.any(self.D != 0))

    @property
    def is_rotated(self) -> bool:
        """True when ``R`` is not the identity (the raw image must be rotated into the rectified frame)."""
        return bool(np.abs(self.R - np.eye(3)).max() > 1e-9)

    def to_dict(self) -> dict:
        """Plain-JSON view."""
        return {"width": self.width, "height": self.height, "distortion_model": self.distortion_model,
                "frame_id": self.frame_id, "K": self.K.reshape(-1).tolist(), "D": self.D.tolist(),
                "R": self.R.reshape(-1).tolist(), "P": self.P.reshape(-1).tolist()}


def _matrix(values: Any, shape: tuple[int, int], default: np.ndarray) -> np.ndarray:
    arr = np.asarray(list(values) if values is not None else [], dtype=np.float64)
    if arr.size != shape[0] * shape[1]:
        return default
    return arr.reshape(shape)


def camera_model_from_message(msg: Any, schema_name: str) -> CameraModel:
    """A :class:`CameraModel` from a decoded ``sensor_msgs/msg/CameraInfo`` or ``foxglove.CameraCalibration``."""
    if is_foxglove(schema_name):
        K, D, R, P = msg.K, msg.D, msg.R, msg.P
        frame_id, stamp = msg.frame_id, msg.timestamp.seconds * 1_000_000_000 + msg.timestamp.nanos
    else:
        K, D, R, P = msg.k, msg.d, msg.r, msg.p
        frame_id, stamp = msg.header.frame_id, msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
    return CameraModel(
        width=int(msg.width),
        height=int(msg.height),
        K=_matrix(K, (3, 3), np.zeros((3, 3))),
        D=np.asarray(list(D) if D is not None else [], dtype=np.float64),
        R=_matrix(R, (3, 3), np.eye(3)),
        P=_matrix(P, (3, 4), np.zeros((3, 4))),
        distortion_model=str(msg.distortion_model),
        frame_id=normalise_frame(str(frame_id)),
        stamp_ns=int(stamp),
    )


# ------------------------------------------------------------------------------------------- poses


@dataclass
class StampedTransform:
    """``T_parent_child`` (4x4, maps points in ``child`` into ``parent``) valid at ``stamp_ns``.

    ``child`` is None for pose messages that do not name the frame they locate (PoseStamped, PoseInFrame).
    """

    stamp_ns: int
    parent: str
    child: str | None
    T_parent_child: np.ndarray = field(repr=False)


def _transform(position: Any, orientation: Any) -> np.ndarray:
    q = np.array([orientation.x, orientation.y, orientation.z, orientation.w], dtype=np.float64)
    if not np.all(np.isfinite(q)) or np.linalg.norm(q) < 1e-9:
        raise ValueError("invalid quaternion")
    return make_transform(quaternion_to_matrix(q), np.array([position.x, position.y, position.z], dtype=np.float64))


def _ros_stamp(header: Any) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def _fox_stamp(timestamp: Any) -> int:
    return int(timestamp.seconds) * 1_000_000_000 + int(timestamp.nanos)


def transforms_from_message(msg: Any, schema_name: str, topic: str) -> list[StampedTransform]:
    """The stamped transforms a decoded pose, odometry or tf message carries (frames without leading ``/``).

    Raises:
        InputError: a transform with an invalid (zero or non-finite) quaternion.
    """
    kind = message_kind(schema_name)
    fox = is_foxglove(schema_name)
    out: list[StampedTransform] = []
    try:
        if kind == "pose":
            if fox:
                out.append(StampedTransform(_fox_stamp(msg.timestamp), normalise_frame(msg.frame_id), None,
                                            _transform(msg.pose.position, msg.pose.orientation)))
            else:
                out.append(StampedTransform(_ros_stamp(msg.header), normalise_frame(msg.header.frame_id), None,
                                            _transform(msg.pose.position, msg.pose.orientation)))
        elif kind == "odometry":
            if fox:
                out.append(StampedTransform(_fox_stamp(msg.timestamp), normalise_frame(msg.frame_id),
                                            normalise_frame(msg.body_frame_id) or None,
                                            _transform(msg.pose.position, msg.pose.orientation)))
            else:
                pose = msg.pose.pose
                out.append(StampedTransform(_ros_stamp(msg.header), normalise_frame(msg.header.frame_id),
                                            normalise_frame(msg.child_frame_id) or None,
                                            _transform(pose.position, pose.orientation)))
        elif kind == "tf":
            items = [msg] if schema_name == "foxglove.FrameTransform" else list(msg.transforms)
            for tf in items:
                if fox:
                    out.append(StampedTransform(_fox_stamp(tf.timestamp), normalise_frame(tf.parent_frame_id),
                                                normalise_frame(tf.child_frame_id),
                                                _transform(tf.translation, tf.rotation)))
                else:
                    out.append(StampedTransform(_ros_stamp(tf.header), normalise_frame(tf.header.frame_id),
                                                normalise_frame(tf.child_frame_id),
                                                _transform(tf.transform.translation, tf.transform.rotation)))
    except ValueError as exc:
        raise InputError(f"{topic}: {schema_name} message with {exc}", code="mcap_bad_message") from None
    return out
