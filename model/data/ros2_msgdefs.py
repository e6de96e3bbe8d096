"""ROS 2 message definitions as MCAP ``ros2msg`` schema text.

An MCAP channel with the ``ros2msg`` schema encoding carries the definition of its message type followed by
the definitions of every nested type it uses, each introduced by a separator line of ``=`` characters and a
``MSG: package/Type`` line (the layout rosbag2 writes). The decoder of ``mcap-ros2-support`` needs exactly
this text to read or write CDR payloads.

Field layouts follow the ROS 2 interface packages (builtin_interfaces, std_msgs, geometry_msgs,
sensor_msgs, nav_msgs, tf2_msgs); constant and comment lines are left out because they do not affect the
wire format. :data:`MSGDEFS` maps the schema name (``"sensor_msgs/msg/Image"``) to its full text.
"""

from __future__ import annotations

# Bodies of single message types, keyed by their short name (``package/Type``).
_BODIES: dict[str, str] = {
    "builtin_interfaces/Time": "int32 sec\nuint32 nanosec",
    "std_msgs/Header": "builtin_interfaces/Time stamp\nstring frame_id",
    "geometry_msgs/Point": "float64 x\nfloat64 y\nfloat64 z",
    "geometry_msgs/Vector3": "float64 x\nfloat64 y\nfloat64 z",
    "geometry_msgs/Quaternion": "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1",
    "geometry_msgs/Pose": "Point position\nQuaternion orientation",
    "geometry_msgs/PoseStamped": "std_msgs/Header header\nPose pose",
    "geometry_msgs/PoseWithCovariance": "Pose pose\nfloat64[36] covariance",
    "geometry_msgs/Twist": "Vector3 linear\nVector3 angular",
    "geometry_msgs/TwistWithCovariance": "Twist twist\nfloat64[36] covariance",
    "geometry_msgs/Transform": "Vector3 translation\nQuaternion rotation",
    "geometry_msgs/TransformStamped": "std_msgs/Header header\nstring child_frame_id\nTransform transform",
    "sensor_msgs/RegionOfInterest": "uint32 x_offset\nuint32 y_offset\nuint32 height\nuint32 width\nbool do_rectify",
    "sensor_msgs/Image": (
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\n"
        "uint32 step\nuint8[] data"
    ),
    "sensor_msgs/CompressedImage": "std_msgs/Header header\nstring format\nuint8[] data",
    "sensor_msgs/CameraInfo": (
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring distortion_model\nfloat64[] d\n"
        "float64[9] k\nfloat64[9] r\nfloat64[12] p\nuint32 binning_x\nuint32 binning_y\n"
        "sensor_msgs/RegionOfInterest roi"
    ),
    "nav_msgs/Odometry": (
        "std_msgs/Header header\nstring child_frame_id\ngeometry_msgs/PoseWithCovariance pose\n"
        "geometry_msgs/TwistWithCovariance twist"
    ),
    "nav_msgs/Path": "std_msgs/Header header\ngeometry_msgs/PoseStamped[] poses",
    "tf2_msgs/TFMessage": "geometry_msgs/TransformStamped[] transforms",
}

_PRIMITIVES = {
    "bool", "byte", "char", "int8", "uint8", "int16", "uint16", "int32", "uint32", "int64", "uint64",
    "float32", "float64", "string", "wstring",
}

SEPARATOR = "=" * 80


def _nested_types(short_name: str) -> list[str]:
    """Short names of the message types used directly by the fields of ``short_name``, in field order."""
    package = short_name.split("/")[0]
    used: list[str] = []
    for line in _BODIES[short_name].splitlines():
        type_name = line.split()[0].split("[")[0]
        if type_name in _PRIMITIVES:
            continue
        full = type_name if "/" in type_name else f"{package}/{type_name}"
        if full not in used:
            used.append(full)
    return used


def _dependencies(short_name: str) -> list[str]:
    """All nested types of ``short_name``, depth first, each once (the order rosbag2 uses)."""
    order: list[str] = []

    def visit(name: str) -> None:
        for dep in _nested_types(name):
            if dep not in order:
                order.append(dep)
                visit(dep)

    visit(short_name)
    return order


def concatenated_msgdef(short_name: str) -> str:
    """The full schema text for ``package/Type``: its body, then each dependency after a separator."""
    parts = [_BODIES[short_name]]
    for dep in _dependencies(short_name):
        parts.append(f"{SEPARATOR}\nMSG: {dep}\n{_BODIES[dep]}")
    return "\n".join(parts) + "\n"


def schema_name(short_name: str) -> str:
    """``"sensor_msgs/Image"`` -> ``"sensor_msgs/msg/Image"`` (the schema name ROS 2 logs use)."""
    package, type_name = short_name.split("/")
    return f"{package}/msg/{type_name}"


IMAGE = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
ODOMETRY = "nav_msgs/msg/Odometry"
PATH = "nav_msgs/msg/Path"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"

MSGDEFS: dict[str, str] = {
    schema_name(short): concatenated_msgdef(short)
    for short in (
        "sensor_msgs/Image",
        "sensor_msgs/CompressedImage",
        "sensor_msgs/CameraInfo",
        "geometry_msgs/PoseStamped",
        "nav_msgs/Odometry",
        "nav_msgs/Path",
        "tf2_msgs/TFMessage",
    )
}
"""Schema name -> concatenated ``ros2msg`` text for the message types tgvo reads and writes."""
