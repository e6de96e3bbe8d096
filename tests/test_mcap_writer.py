"""The MCAP writers and ROS 2 message definitions, checked with the official readers and decoders."""

from __future__ import annotations

import numpy as np
import pytest

from model.data import ros2_msgdefs
from model.data.mcap_writer import T_ROS_OPTICAL, write_stereo_mcap, write_trajectory_mcap
from model.geometry import make_transform, pose_vector_to_matrix, quaternion_to_matrix
from model.trajectory import Trajectory
from tests.mcap_samples import STAMP0_NS, random_sequence


def _read_all(path):
    """``{topic: [(schema name, schema encoding, message encoding, log_time, decoded), ...]}``."""
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory as ProtobufFactory
    from mcap_ros2.decoder import DecoderFactory as Ros2Factory

    out: dict[str, list] = {}
    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[Ros2Factory(), ProtobufFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            out.setdefault(channel.topic, []).append(
                (schema.name, schema.encoding, channel.message_encoding, message.log_time, decoded))
    return out


def _stamp(header) -> int:
    return header.stamp.sec * 1_000_000_000 + header.stamp.nanosec


def _matrix(pose) -> np.ndarray:
    q = [pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w]
    return make_transform(quaternion_to_matrix(np.array(q)), [pose.position.x, pose.position.y, pose.position.z])


def _trajectory(n: int = 6, offset: float = 0.0) -> Trajectory:
    poses = np.stack([pose_vector_to_matrix([0.02 * i, 0.05 * i + offset, 0.0, 0.3 * i, 0.0, 1.0 * i])
                      for i in range(n)])
    stamps_ns = STAMP0_NS + np.arange(n) * 100_000_000
    return Trajectory(poses, stamps_ns / 1e9, np.arange(n) * 2)


# ------------------------------------------------------------------------------------- message definitions


@pytest.mark.parametrize("name", sorted(ros2_msgdefs.MSGDEFS))
def test_every_msgdef_parses_and_round_trips(name):
    from mcap_ros2._dynamic import generate_dynamic, serialize_dynamic

    text = ros2_msgdefs.MSGDEFS[name]
    encoders = serialize_dynamic(name, text)
    decoders = generate_dynamic(name, text)
    assert name in encoders and name in decoders
    empty = decoders[name](encoders[name]({}))  # every field takes its default
    assert empty is not None


def test_msgdefs_have_the_rosbag2_layout():
    image = ros2_msgdefs.MSGDEFS[ros2_msgdefs.IMAGE]
    assert image.startswith("std_msgs/Header header\n")
    assert f"{'=' * 80}\nMSG: std_msgs/Header\n" in image and "MSG: builtin_interfaces/Time\nint32 sec" in image
    odom = ros2_msgdefs.MSGDEFS[ros2_msgdefs.ODOMETRY]
    for dep in ("geometry_msgs/PoseWithCovariance", "geometry_msgs/TwistWithCovariance", "geometry_msgs/Pose",
                "geometry_msgs/Point", "geometry_msgs/Quaternion", "geometry_msgs/Twist", "geometry_msgs/Vector3"):
        assert odom.count(f"MSG: {dep}\n") == 1, dep
    assert "float64 w 1" in ros2_msgdefs.MSGDEFS[ros2_msgdefs.POSE_STAMPED]
    assert "float64[12] p" in ros2_msgdefs.MSGDEFS[ros2_msgdefs.CAMERA_INFO]


# ------------------------------------------------------------------------------------ trajectory output


def test_trajectory_mcap_for_foxglove(tmp_path):
    trajectory = _trajectory()
    path = tmp_path / "out" / "trajectory.mcap"
    result = write_trajectory_mcap(path, trajectory)
    assert result["poses"] == 6 and path.is_file()
    assert [p.name for p in path.parent.iterdir()] == ["trajectory.mcap"]  # no temporary file left
    topics = _read_all(path)
    assert set(topics) == {"/tgvo/path", "/tgvo/pose", "/tf"}
    stamps = STAMP0_NS + np.arange(6) * 100_000_000
    expected = T_ROS_OPTICAL @ trajectory.T_world_cam  # no ground truth: shown on a z-up ground
    poses = topics["/tgvo/pose"]
    assert [p[0] for p in poses] == [ros2_msgdefs.POSE_STAMPED] * 6 and poses[0][1:3] == ("ros2msg", "cdr")
    for (_, _, _, log_time, msg), stamp, T in zip(poses, stamps, expected):
        assert abs(_stamp(msg.header) - stamp) <= 200 and abs(log_time - stamp) <= 200  # float-second stamps
        assert msg.header.frame_id == "map" and np.allclose(_matrix(msg.pose), T, atol=1e-9)
    tf = topics["/tf"]
    assert len(tf) == 6 and tf[2][4].transforms[0].child_frame_id == "tgvo_camera"
    assert tf[2][4].transforms[0].header.frame_id == "map"
    (path_msg,) = topics["/tgvo/path"]
    assert len(path_msg[4].poses) == 6 and abs(path_msg[3] - stamps[0]) <= 200
    assert np.allclose(_matrix(path_msg[4].poses[-1].pose), expected[-1], atol=1e-9)


def test_trajectory_mcap_with_ground_truth_and_exact_stamps(tmp_path):
    estimate = _trajectory(offset=0.2)
    truth = _trajectory()
    truth.T_world_cam = pose_vector_to_matrix([0.0, 0.3, 0.0, 5.0, 0.0, -2.0]) @ truth.T_world_cam
    stamps = STAMP0_NS + np.arange(6) * 100_000_000 + 7  # exact nanoseconds
    path = tmp_path / "t.mcap"
    write_trajectory_mcap(path, estimate, ground_truth=truth, stamps_ns=stamps)
    topics = _read_all(path)
    assert {"/tgvo/ground_truth/path", "/tgvo/ground_truth/pose"} <= set(topics)
    assert [_stamp(m[4].header) for m in topics["/tgvo/pose"]] == stamps.tolist()
    assert [m[3] for m in topics["/tgvo/pose"]] == stamps.tolist()
    children = {m[4].transforms[0].child_frame_id for m in topics["/tf"]}
    assert children == {"tgvo_camera", "tgvo_ground_truth"}
    est = np.stack([_matrix(m[4].pose) for m in topics["/tgvo/pose"]])
    gt = np.stack([_matrix(m[4].pose) for m in topics["/tgvo/ground_truth/pose"]])
    assert np.allclose(gt, truth.T_world_cam, atol=1e-9)  # ground truth in its own (the log's) frame
    assert np.allclose(est[0], gt[0], atol=1e-9)  # the estimate starts on the ground truth
    assert np.allclose(np.linalg.inv(est[0]) @ est, np.linalg.inv(estimate.T_world_cam[0]) @ estimate.T_world_cam,
                       atol=1e-9)


# ------------------------------------------------------------------------------------------ stereo logs


@pytest.mark.parametrize("flavour,image_type,info_type,encodings", [
    ("ros2", ros2_msgdefs.IMAGE, ros2_msgdefs.CAMERA_INFO, ("ros2msg", "cdr")),
    ("foxglove", "foxglove.RawImage", "foxglove.CameraCalibration", ("protobuf", "protobuf")),
])
def test_stereo_log_layout(tmp_path, flavour, image_type, info_type, encodings):
    sequence, images = random_sequence(frames=5)
    path = tmp_path / "s.mcap"
    result = write_stereo_mcap(path, sequence, flavour=flavour, ground_truth_as="odometry", left_tx_px=-12.0,
                               T_body_cam=np.eye(4), drop_right=[1], log_latency_s=0.02,
                               stamp_origin_ns=STAMP0_NS)
    assert (result["left_images"], result["right_images"], result["ground_truth_messages"]) == (5, 4, 5)
    topics = _read_all(path)
    assert set(topics) == {"/stereo/left/image_raw", "/stereo/right/image_raw", "/stereo/left/camera_info",
                           "/stereo/right/camera_info", "/ground_truth/odom", "/tf_static"}
    left = topics["/stereo/left/image_raw"]
    assert left[0][0] == image_type and left[0][1:3] == encodings
    assert topics["/stereo/left/camera_info"][0][0] == info_type
    first = left[0][4]
    if flavour == "ros2":
        assert _stamp(first.header) == STAMP0_NS and first.encoding == "rgb8" and first.step == 64 * 3
        assert bytes(first.data) == images[0][0].tobytes()
        P_left = np.array(topics["/stereo/left/camera_info"][0][4].p).reshape(3, 4)
        P_right = np.array(topics["/stereo/right/camera_info"][0][4].p).reshape(3, 4)
    else:
        assert first.timestamp.seconds * 10**9 + first.timestamp.nanos == STAMP0_NS
        assert first.data == images[0][0].tobytes() and first.frame_id == "stereo_left_optical_frame"
        P_left = np.array(topics["/stereo/left/camera_info"][0][4].P).reshape(3, 4)
        P_right = np.array(topics["/stereo/right/camera_info"][0][4].P).reshape(3, 4)
    assert P_left[0, 3] == -12.0 and P_right[0, 3] == pytest.approx(-12.0 - 60.0 * 0.25)
    assert left[0][3] == STAMP0_NS + 20_000_000  # log time = stamp + latency


def test_stereo_log_jpeg_and_chunking_options(tmp_path):
    sequence, _ = random_sequence(frames=4)
    path = tmp_path / "j.mcap"
    write_stereo_mcap(path, sequence, encoding="jpeg", compression="lz4", chunk_size=10_000, ground_truth_as="tf")
    topics = _read_all(path)
    jpeg = topics["/stereo/left/image_raw/compressed"]
    assert jpeg[0][0] == ros2_msgdefs.COMPRESSED_IMAGE and "jpeg" in jpeg[0][4].format
    assert bytes(jpeg[0][4].data[:2]) == b"\xff\xd8"  # a JPEG file
    tf = topics["/tf"]
    assert tf[0][4].transforms[0].header.frame_id == "map"
    assert tf[0][4].transforms[0].child_frame_id == "stereo_left_optical_frame"
    from mcap.reader import make_reader

    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
    assert len(summary.chunk_indexes) > 2 and {c.compression for c in summary.chunk_indexes} == {"lz4"}


def test_stereo_writer_refuses_unknown_options(tmp_path):
    sequence, _ = random_sequence(frames=1)
    for kwargs in ({"flavour": "ros1"}, {"encoding": "webp"}, {"ground_truth_as": "path"}, {"raw_encoding": "nv12"}):
        with pytest.raises(ValueError):
            write_stereo_mcap(tmp_path / "x.mcap", sequence, **kwargs)
    assert not (tmp_path / "x.mcap").exists()


def test_quaternions_written_are_unit_and_match(tmp_path):
    trajectory = _trajectory(n=3)
    write_trajectory_mcap(tmp_path / "q.mcap", trajectory, T_map_world=np.eye(4))
    for _, _, _, _, msg in _read_all(tmp_path / "q.mcap")["/tgvo/pose"]:
        q = np.array([msg.pose.orientation.x, msg.pose.orientation.y, msg.pose.orientation.z, msg.pose.orientation.w])
        assert np.linalg.norm(q) == pytest.approx(1.0)
        assert q[3] >= 0
