"""open_mcap: round trips through real MCAP files, pairing, ground truth, calibration, and every bad input."""

from __future__ import annotations

import numpy as np
import pytest

from model.camera import StereoCalibration
from model.data.mcap_reader import open_mcap
from model.data.mcap_writer import write_stereo_mcap
from model.data.ros2_msgdefs import IMAGE, MSGDEFS, POSE_STAMPED
from model.errors import InputError
from model.geometry import pose_vector_to_matrix
from tests.mcap_samples import (
    STAMP0_NS,
    camera_info_msg,
    header,
    image_msg,
    random_sequence,
    rewrite_unchunked,
    smooth_sequence,
    stereo_messages,
    write_ros2_log,
)

T_BODY_CAM = pose_vector_to_matrix([-1.5, 0.05, -1.5, 1.2, 0.1, 1.6])  # a camera looking forward from a vehicle


def _frames(sequence):
    return list(sequence)


def _same_pixels(frames, images, indices=None):
    indices = range(len(frames)) if indices is None else indices
    return all(np.array_equal(f.left, images[i][0]) and np.array_equal(f.right, images[i][1])
               for f, i in zip(frames, indices))


# ------------------------------------------------------------------------------------------- round trips


@pytest.mark.parametrize("flavour", ["ros2", "foxglove"])
@pytest.mark.parametrize("encoding", ["raw", "png"])
def test_lossless_round_trip_keeps_pixels_calibration_and_stamps(tmp_path, flavour, encoding):
    sequence, images = random_sequence(frames=6)
    path = tmp_path / "log.mcap"
    write_stereo_mcap(path, sequence, flavour=flavour, encoding=encoding, stamp_origin_ns=STAMP0_NS)
    read = open_mcap(path)
    frames = _frames(read)
    assert len(read) == len(frames) == 6
    assert _same_pixels(frames, images)
    assert [f.index for f in frames] == list(range(6))
    assert frames[3].timestamp_s == pytest.approx((STAMP0_NS + 300_000_000) / 1e9, abs=1e-6)
    for name in ("fx", "fy", "cx", "cy", "baseline_m", "width", "height"):
        assert getattr(read.calibration, name) == pytest.approx(getattr(sequence.calibration, name)), name
    assert read.info["pairs"] == 6 and read.info["unmatched"] == 0 and read.info["read_mode"] == "indexed"
    assert read.info["topics"]["left"].startswith("/stereo/left/image_raw")
    assert read.info["topic_choice"]["images"] == "guessed"


@pytest.mark.parametrize("flavour", ["ros2", "foxglove"])
def test_jpeg_round_trip_is_close(tmp_path, flavour):
    sequence = smooth_sequence()
    originals = [(f.left.astype(int), f.right.astype(int)) for f in sequence]
    path = tmp_path / "jpeg.mcap"
    write_stereo_mcap(path, sequence, flavour=flavour, encoding="jpeg", jpeg_quality=95)
    frames = _frames(open_mcap(path))
    assert len(frames) == len(originals)
    for frame, (left, right) in zip(frames, originals):
        assert np.abs(frame.left.astype(int) - left).mean() < 3.0
        assert np.abs(frame.right.astype(int) - right).mean() < 3.0


@pytest.mark.parametrize("raw_encoding", ["bgr8", "mono8"])
def test_raw_encodings_and_row_padding(tmp_path, raw_encoding):
    import cv2

    sequence, images = random_sequence(frames=3)
    path = tmp_path / "enc.mcap"
    write_stereo_mcap(path, sequence, raw_encoding=raw_encoding, row_padding=5)
    frames = _frames(open_mcap(path))
    for frame, (left, right) in zip(frames, images):
        if raw_encoding == "mono8":
            gray = cv2.cvtColor(left, cv2.COLOR_RGB2GRAY)
            assert np.array_equal(frame.left, np.repeat(gray[:, :, None], 3, axis=2))
        else:
            assert np.array_equal(frame.left, left) and np.array_equal(frame.right, right)
        assert frame.left.flags.writeable and frame.left.shape == (48, 64, 3)


def test_unchunked_log_reads_in_file_order(tmp_path):
    sequence, images = random_sequence(frames=5)
    chunked = tmp_path / "chunked.mcap"
    write_stereo_mcap(chunked, sequence, stamp_origin_ns=STAMP0_NS)
    read = open_mcap(rewrite_unchunked(chunked, tmp_path / "flat.mcap"))
    assert read.info["read_mode"] == "linear"
    assert _same_pixels(_frames(read), images)
    assert read.ground_truth is not None and len(read.ground_truth) == 5
    one_pass = open_mcap(tmp_path / "flat.mcap", index_pass=False)
    assert _same_pixels(_frames(one_pass), images) and len(one_pass.ground_truth) == 5


def test_sequence_iterates_twice_and_stops_early_cleanly(tmp_path):
    sequence, images = random_sequence(frames=6)
    write_stereo_mcap(tmp_path / "a.mcap", sequence)
    read = open_mcap(tmp_path / "a.mcap")
    first = next(iter(read))
    assert np.array_equal(first.left, images[0][0])
    assert _same_pixels(_frames(read), images) and _same_pixels(_frames(read), images)


# ----------------------------------------------------------------------------------- pairing and options


def test_drops_and_jitter_pair_by_header_stamp(tmp_path):
    sequence, images = random_sequence(frames=12)
    rng = np.random.default_rng(3)
    jitter = rng.uniform(-0.002, 0.002, 12)
    latency = 0.01 + rng.uniform(0, 0.02, 12)  # log time lags the stamps; pairing must not use it
    path = tmp_path / "drops.mcap"
    write_stereo_mcap(path, sequence, drop_left=[3], drop_right=[5, 6], right_stamp_offset_s=jitter,
                      log_latency_s=latency, stamp_origin_ns=STAMP0_NS)
    read = open_mcap(path)
    frames = _frames(read)
    kept = [i for i in range(12) if i not in (3, 5, 6)]
    assert read.info["pairs"] == len(frames) == len(read) == 9
    assert read.info["unmatched_by_side"] == {"left": 2, "right": 1}
    assert read.info["unmatched"] == 3
    assert read.info["dropped_by_side"]["left"] == 1  # one gap of two periods in the left stream
    # index = position among the left images of the log (left frame 3 is missing from it)
    assert [f.index for f in frames] == [0, 1, 2, 3, 6, 7, 8, 9, 10]
    assert _same_pixels(frames, images, kept)
    assert read.info["max_pair_offset_s"] <= 0.0021
    assert read.ground_truth is not None
    assert np.array_equal(read.ground_truth.frame_indices, [f.index for f in frames])
    assert np.allclose(read.ground_truth.T_world_cam, sequence.ground_truth.T_world_cam[kept], atol=1e-9)


def test_tolerance_rejects_pairs_beyond_it(tmp_path):
    sequence, _ = random_sequence(frames=6)
    offsets = np.array([0.0, 0.004, 0.008, 0.0, -0.006, 0.001])
    write_stereo_mcap(tmp_path / "j.mcap", sequence, right_stamp_offset_s=offsets)
    assert open_mcap(tmp_path / "j.mcap").info["pairs"] == 4
    assert open_mcap(tmp_path / "j.mcap", pair_tolerance_s=0.01).info["pairs"] == 6


def test_stride_max_frames_and_time_window(tmp_path):
    from model.data.mcap_log import McapLog

    sequence, images = random_sequence(frames=20)
    path = tmp_path / "long.mcap"
    write_stereo_mcap(path, sequence, stamp_origin_ns=STAMP0_NS, chunk_size=20_000)
    strided = open_mcap(path, stride=3, max_frames=4)
    frames = _frames(strided)
    assert [f.index for f in frames] == [0, 3, 6, 9] and len(strided) == 4
    assert _same_pixels(frames, images, [0, 3, 6, 9])
    assert np.array_equal(strided.ground_truth.frame_indices, [0, 3, 6, 9])
    windowed = open_mcap(path, start_s=0.5, end_s=1.2)  # log times 0.5 .. 1.1 s after the first message
    frames = _frames(windowed)
    assert len(frames) == windowed.info["pairs"] == 7
    assert _same_pixels(frames, images, range(5, 12))
    assert [f.index for f in frames] == list(range(7))  # positions within the window
    assert np.allclose(windowed.ground_truth.T_world_cam, sequence.ground_truth.T_world_cam[5:12], atol=1e-9)
    log = McapLog(path)  # the window is found through the chunk index: later and earlier chunks are not read
    images_topics = ["/stereo/left/image_raw", "/stereo/right/image_raw"]
    in_window = log._chunks_for(images_topics, STAMP0_NS + 500_000_000, STAMP0_NS + 1_200_000_000)
    assert 0 < len(in_window) < len(log._chunks_for(images_topics, None, None)) / 2


def test_max_frames_stops_the_index_pass_early(tmp_path):
    sequence, _ = random_sequence(frames=80, width=16, height=12)
    write_stereo_mcap(tmp_path / "m.mcap", sequence)
    read = open_mcap(tmp_path / "m.mcap", max_frames=2)
    assert read.info["index_stopped_early"] and len(_frames(read)) == 2 and read.info["pairs"] < 80


def test_explicit_topics_and_partner_guess(tmp_path):
    sequence, images = random_sequence(frames=3)
    path = tmp_path / "t.mcap"
    write_stereo_mcap(path, sequence, topic_prefix="/a")
    read = open_mcap(path, left_topic="/a/left/image_raw")
    assert read.info["topics"]["right"] == "/a/right/image_raw"
    assert read.info["topics"]["left_info"] == "/a/left/camera_info"
    assert _same_pixels(_frames(read), images)
    swapped = open_mcap(path, left_topic="/a/right/image_raw", right_topic="/a/left/image_raw",
                        left_info_topic="/a/right/camera_info", right_info_topic="/a/left/camera_info",
                        calibration=sequence.calibration)
    assert np.array_equal(next(iter(swapped)).left, images[0][1])


# --------------------------------------------------------------------------------------- ground truth


@pytest.mark.parametrize("flavour", ["ros2", "foxglove"])
@pytest.mark.parametrize("form", ["pose", "odometry", "tf"])
def test_ground_truth_from_each_representation(tmp_path, flavour, form):
    sequence, _ = random_sequence(frames=7)
    path = tmp_path / f"{form}.mcap"
    body = None if form == "pose" else T_BODY_CAM
    write_stereo_mcap(path, sequence, flavour=flavour, ground_truth_as=form, T_body_cam=body,
                      stamp_origin_ns=STAMP0_NS)
    read = open_mcap(path)
    gt = read.ground_truth
    assert gt is not None and np.array_equal(gt.frame_indices, np.arange(7))
    assert np.allclose(gt.T_world_cam, sequence.ground_truth.T_world_cam, atol=1e-9)
    assert np.allclose(gt.timestamps_s, [f.timestamp_s for f in read], atol=1e-6)
    expected_topic = {"pose": "/ground_truth/pose", "odometry": "/ground_truth/odom", "tf": "/tf"}[form]
    assert read.info["topics"]["ground_truth"] == expected_topic
    assert read.info["ground_truth"]["frames"] == ["map", "stereo_left_optical_frame"]
    if body is not None:
        assert read.info["ground_truth"]["chain"] == ["stereo_left_optical_frame", "base_link", "map"]


def test_pose_of_a_body_frame_with_caller_frames(tmp_path):
    sequence, _ = random_sequence(frames=5)
    path = tmp_path / "body.mcap"
    write_stereo_mcap(path, sequence, ground_truth_as="pose", T_body_cam=T_BODY_CAM)
    guessed = open_mcap(path)  # PoseStamped names no child: taken as the camera's pose (wrong here, and said so)
    assert "names no child frame" in guessed.info["ground_truth"]["notes"][0]
    assert not np.allclose(guessed.ground_truth.T_world_cam, sequence.ground_truth.T_world_cam, atol=1e-6)
    read = open_mcap(path, gt_frames=("map", "base_link"))
    assert np.allclose(read.ground_truth.T_world_cam, sequence.ground_truth.T_world_cam, atol=1e-9)


def test_ground_truth_is_interpolated_to_the_image_stamps(tmp_path):
    messages = stereo_messages(frames=6)  # image stamps every 100 ms from STAMP0_NS
    for k in range(7):  # poses 50 ms before and after each image, moving 1 m per 100 ms along x
        stamp = STAMP0_NS + k * 100_000_000 - 50_000_000
        translation = np.array([1.0 * k - 0.5, 0.0, 0.0])
        messages.append(("/ground_truth/pose", POSE_STAMPED, {
            "header": header(stamp, "map"), "pose": {"position": dict(zip("xyz", translation)),
                                                     "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}},
            stamp))
    messages.sort(key=lambda m: m[3])
    read = open_mcap(write_ros2_log(tmp_path / "interp.mcap", messages))
    assert read.ground_truth is not None and len(read.ground_truth) == 6
    assert np.allclose(read.ground_truth.positions[:, 0], np.arange(6), atol=1e-9)


def test_ground_truth_can_be_disabled_and_a_missing_topic_is_an_error(tmp_path):
    sequence, _ = random_sequence(frames=3)
    write_stereo_mcap(tmp_path / "g.mcap", sequence)
    assert open_mcap(tmp_path / "g.mcap", ground_truth_topic="none").ground_truth is None
    with pytest.raises(InputError, match="/nope") as err:
        open_mcap(tmp_path / "g.mcap", ground_truth_topic="/nope")
    assert err.value.code == "topic_not_found"


# ---------------------------------------------------------------------------------------- calibration


def test_nonzero_left_tx_gives_the_true_baseline(tmp_path):
    sequence, _ = random_sequence(frames=3, fx=60.0, baseline_m=0.25)
    write_stereo_mcap(tmp_path / "tx.mcap", sequence, left_tx_px=-36.0)  # P relative to a reference camera
    read = open_mcap(tmp_path / "tx.mcap")
    assert read.calibration.baseline_m == pytest.approx(0.25)
    assert read.info["calibration"]["P_left_tx"] == pytest.approx(-36.0)
    # the naive -P_right[0,3] / fx would have said 0.85 m


def test_distorted_images_are_rectified_with_the_log_calibration(tmp_path):
    import cv2

    sequence, images = random_sequence(frames=2)
    d = [0.1, -0.05, 0.001, 0.002, 0.0]
    write_stereo_mcap(tmp_path / "dist.mcap", sequence, distortion=d)
    read = open_mcap(tmp_path / "dist.mcap")
    frame = next(iter(read))
    assert read.info["calibration"]["rectified"] == {"left": True, "right": True}
    K = sequence.calibration.K
    m1, m2 = cv2.initUndistortRectifyMap(K, np.array(d), np.eye(3), K, (64, 48), cv2.CV_16SC2)
    assert np.array_equal(frame.left, cv2.remap(images[0][0], m1, m2, cv2.INTER_LINEAR))
    assert not np.array_equal(frame.left, images[0][0])
    plain = next(iter(open_mcap(tmp_path / "dist.mcap", rectify=False)))
    assert np.array_equal(plain.left, images[0][0])


def test_caller_calibration_overrides_the_log(tmp_path):
    sequence, images = random_sequence(frames=3)
    write_stereo_mcap(tmp_path / "c.mcap", sequence, write_calibration=False)
    mine = StereoCalibration(fx=70, fy=70, cx=31, cy=23, baseline_m=0.5, width=64, height=48)
    read = open_mcap(tmp_path / "c.mcap", calibration=mine)
    assert read.calibration == mine and read.info["calibration"]["source"] == "caller"
    assert _same_pixels(_frames(read), images)
    with pytest.raises(InputError, match="32x24") as err:
        open_mcap(tmp_path / "c.mcap", calibration=mine.scaled_to(32, 24))
    assert err.value.code == "size_mismatch"


def test_baseline_from_tf_static_when_the_projections_give_none(tmp_path):
    from model.data.ros2_msgdefs import TF_MESSAGE

    messages = stereo_messages(right_tx=0.0)
    transform = {"header": header(STAMP0_NS, "left_optical"), "child_frame_id": "right_optical",
                 "transform": {"translation": {"x": 0.12, "y": 0.0, "z": 0.0},
                               "rotation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}}
    messages.insert(0, ("/tf_static", TF_MESSAGE, {"transforms": [transform]}, STAMP0_NS))
    read = open_mcap(write_ros2_log(tmp_path / "tf.mcap", messages))
    assert read.calibration.baseline_m == pytest.approx(0.12)
    assert "tf_static" in read.info["calibration"]["baseline_source"]


# --------------------------------------------------------------------------------------- bad input


def _code(excinfo) -> str:
    return excinfo.value.code


def test_not_an_mcap(tmp_path):
    (tmp_path / "notes.mcap").write_text("hello, this is text\n" * 10)
    with pytest.raises(InputError, match="not an MCAP") as err:
        open_mcap(tmp_path / "notes.mcap")
    assert _code(err) == "not_mcap"
    (tmp_path / "empty.mcap").write_bytes(b"")
    with pytest.raises(InputError, match="not an MCAP"):
        open_mcap(tmp_path / "empty.mcap")
    with pytest.raises(InputError, match="not found"):
        open_mcap(tmp_path / "missing.mcap")


def test_truncated_log_is_salvaged_up_to_the_cut(tmp_path):
    sequence, images = random_sequence(frames=10)
    full = tmp_path / "full.mcap"
    write_stereo_mcap(full, sequence, chunk_size=20_000)
    data = full.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    read = open_mcap(cut)
    frames = _frames(read)
    assert read.info["read_mode"] == "salvage" and read.info["salvage"]["messages_before_cut"] > 0
    assert "truncated" in read.info["notes"][0]
    assert 2 <= len(frames) < 10 and _same_pixels(frames, images)
    one_pass = open_mcap(cut, index_pass=False)
    assert len(_frames(one_pass)) == len(frames) and one_pass.info["pairs"] == read.info["pairs"]
    tiny = tmp_path / "tiny.mcap"
    tiny.write_bytes(data[:40])
    with pytest.raises(InputError, match="truncated") as err:
        open_mcap(tiny)
    assert _code(err) == "no_image_topics"


def test_no_image_topics(tmp_path):
    messages = [m for m in stereo_messages() if "camera_info" in m[0]]
    with pytest.raises(InputError, match="no image topics") as err:
        open_mcap(write_ros2_log(tmp_path / "noimg.mcap", messages))
    assert _code(err) == "no_image_topics" and "/cam/left/camera_info" in str(err.value)


def test_single_camera(tmp_path):
    sequence, _ = random_sequence(frames=3)
    write_stereo_mcap(tmp_path / "mono.mcap", sequence, write_right=False)
    with pytest.raises(InputError, match="single camera") as err:
        open_mcap(tmp_path / "mono.mcap")
    assert _code(err) == "single_camera"
    with pytest.raises(InputError, match="only one camera topic") as err:
        open_mcap(tmp_path / "mono.mcap", left_topic="/stereo/left/image_raw")
    assert _code(err) == "single_camera"


def test_no_calibration_and_none_given(tmp_path):
    sequence, _ = random_sequence(frames=3)
    write_stereo_mcap(tmp_path / "nocal.mcap", sequence, write_calibration=False)
    with pytest.raises(InputError, match="no calibration for the left camera") as err:
        open_mcap(tmp_path / "nocal.mcap")
    assert _code(err) == "no_calibration"


def test_baseline_not_positive(tmp_path):
    path = write_ros2_log(tmp_path / "swapped.mcap", stereo_messages(right_tx=15.0))  # cameras swapped
    with pytest.raises(InputError, match="baseline") as err:
        open_mcap(path)
    assert _code(err) == "bad_baseline" and "swapped" in str(err.value)


def test_left_and_right_sizes_differ(tmp_path):
    path = write_ros2_log(tmp_path / "sizes.mcap", stereo_messages(right_size=(32, 24)))
    with pytest.raises(InputError, match="64x48.*32x24") as err:
        open_mcap(path)
    assert _code(err) == "size_mismatch"


@pytest.mark.parametrize("encoding", ["16UC1", "yuv422"])
def test_unsupported_raw_encoding(tmp_path, encoding):
    path = write_ros2_log(tmp_path / "enc.mcap", stereo_messages(encoding=encoding))
    with pytest.raises(InputError, match=encoding) as err:
        open_mcap(path)
    assert _code(err) == "mcap_unsupported_encoding"


def test_unsupported_compressed_format(tmp_path):
    path = write_ros2_log(tmp_path / "webp.mcap", stereo_messages(compressed_format="webp"))
    with pytest.raises(InputError, match="webp") as err:
        open_mcap(path)
    assert _code(err) == "mcap_unsupported_encoding"


def test_corrupt_jpeg_payload_fails_with_the_topic(tmp_path):
    path = write_ros2_log(tmp_path / "bad.mcap", stereo_messages(compressed_format="jpeg"))
    with pytest.raises(InputError, match="could not decode the jpeg") as err:
        open_mcap(path)
    assert _code(err) == "mcap_bad_image" and "/cam/left/image_raw/compressed" in str(err.value)


@pytest.mark.parametrize("schema_encoding,message_encoding", [("ros2idl", "cdr"), ("jsonschema", "json")])
def test_schema_encoding_without_a_decoder(tmp_path, schema_encoding, message_encoding):
    from mcap.writer import Writer

    path = tmp_path / "idl.mcap"
    with open(path, "wb") as fh:
        writer = Writer(fh)
        writer.start(profile="", library="tests")
        schema = writer.register_schema(IMAGE, schema_encoding, MSGDEFS[IMAGE].encode())
        for side in ("left", "right"):
            channel = writer.register_channel(f"/cam/{side}/image_raw", message_encoding, schema)
            writer.add_message(channel, STAMP0_NS, b"\x00\x01\x00\x00" + b"\x00" * 40, STAMP0_NS)
        writer.finish()
    with pytest.raises(InputError, match=schema_encoding) as err:
        open_mcap(path, calibration=StereoCalibration(60, 60, 32, 24, 0.2, 64, 48))
    assert _code(err) == "mcap_unsupported_schema"


def test_non_monotonic_stamps(tmp_path):
    stamps = [STAMP0_NS + k * 100_000_000 for k in (0, 1, 2, 1, 4, 5)]
    path = write_ros2_log(tmp_path / "back.mcap", stereo_messages(left_stamps_ns=stamps))
    with pytest.raises(InputError, match="backwards") as err:
        open_mcap(path)
    assert _code(err) == "non_monotonic_stamps" and "/cam/left/image_raw" in str(err.value)


def test_zero_pairs_after_matching(tmp_path):
    sequence, _ = random_sequence(frames=4)
    write_stereo_mcap(tmp_path / "off.mcap", sequence, right_stamp_offset_s=0.03)
    with pytest.raises(InputError, match="no stereo pairs") as err:
        open_mcap(tmp_path / "off.mcap")
    assert _code(err) == "no_pairs" and "30 ms" in str(err.value)


def test_bad_options(tmp_path):
    sequence, _ = random_sequence(frames=2)
    write_stereo_mcap(tmp_path / "o.mcap", sequence)
    for kwargs in ({"stride": 0}, {"pair_tolerance_s": -1.0}, {"start_s": 2.0, "end_s": 1.0},
                   {"max_frames": 0}, {"gt_frames": ("map",)}):
        with pytest.raises(InputError) as err:
            open_mcap(tmp_path / "o.mcap", **kwargs)
        assert _code(err) == "bad_parameter", kwargs
    with pytest.raises(InputError, match="no left images"):
        open_mcap(tmp_path / "o.mcap", start_s=50.0)


def test_image_header_parser_matches_the_official_decoder(tmp_path):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    from model.data.mcap_messages import decode_image, read_image_head

    image = np.arange(5 * 7 * 3, dtype=np.uint8).reshape(5, 7, 3)
    msg = image_msg(STAMP0_NS, "a_long_frame_name_", image, "bgr8")
    path = write_ros2_log(tmp_path / "one.mcap", [("/img", IMAGE, msg, 1), ("/info", "sensor_msgs/msg/CameraInfo",
                                                                          camera_info_msg(1, "x", 7, 5), 1)])
    with open(path, "rb") as fh:
        for schema, channel, message, decoded in make_reader(fh, decoder_factories=[DecoderFactory()]) \
                .iter_decoded_messages(topics=["/img"]):
            head = read_image_head(message.data, schema.name, channel.topic)
            assert head.stamp_ns == decoded.header.stamp.sec * 10**9 + decoded.header.stamp.nanosec == STAMP0_NS
            assert (head.frame_id, head.width, head.height, head.step) == ("a_long_frame_name_", 7, 5, 21)
            assert bytes(message.data[head.data_offset:head.data_offset + head.data_length]) == decoded.data
            assert np.array_equal(decode_image(message.data, head, "/img"), image[:, :, ::-1])


def test_parallel_chunk_reading_gives_the_same_messages(tmp_path):
    from model.data.mcap_log import McapLog

    sequence, _ = random_sequence(frames=12)
    path = tmp_path / "p.mcap"
    write_stereo_mcap(path, sequence, chunk_size=8_000, log_latency_s=np.linspace(0.0, 0.03, 12))
    topics = ["/stereo/left/image_raw", "/stereo/right/image_raw", "/ground_truth/pose"]
    serial = [(c.topic, t, bytes(p)) for c, t, p in McapLog(path, threads=1).payloads(topics)]
    parallel_log = McapLog(path, threads=3)
    parallel = [(c.topic, t, bytes(p)) for c, t, p in parallel_log.payloads(topics)]
    assert serial == parallel and len(serial) == 36
    assert [t for _, t, _ in serial] == sorted(t for _, t, _ in serial)  # log-time order
    library = [(c.topic, m.log_time, bytes(m.data)) for c, m in parallel_log.messages(topics)]
    assert library == serial
    heads = list(parallel_log.payloads(topics[:2], head_bytes=64))
    assert len(heads) == 24 and all(len(p) <= 64 for _, _, p in heads)
    early = parallel_log.payloads(topics)
    next(early)
    early.close()  # stopping mid-way shuts the pool down without error


def test_chunks_overlapping_in_time_fall_back_to_the_library_merge(tmp_path):
    from model.data.mcap_log import McapLog

    messages = stereo_messages(frames=8)
    delayed = [(t, s, m, log + (250_000_000 if "/right/" in t else 0)) for t, s, m, log in messages]
    path = write_ros2_log(tmp_path / "late.mcap", delayed, chunk_size=12_000)
    log = McapLog(path)
    assert log._chunks_for(["/cam/left/image_raw", "/cam/right/image_raw"], None, None) is None
    read = open_mcap(path)
    frames = _frames(read)
    assert read.info["pairs"] == len(frames) == 8
    rights = [m["data"] for t, _, m, _ in messages if t == "/cam/right/image_raw"]
    lefts = [m["data"] for t, _, m, _ in messages if t == "/cam/left/image_raw"]
    assert [f.right.tobytes() for f in frames] == rights and [f.left.tobytes() for f in frames] == lefts
    one_pass = _frames(open_mcap(path, index_pass=False))
    assert [f.right.tobytes() for f in one_pass] == rights and [f.left.tobytes() for f in one_pass] == lefts


# ------------------------------------------------------------------------- one pass (index_pass=False)


def _reference_pairs(left_ns, right_ns, tolerance_ns):
    """Mutual nearest stamps within the tolerance, ties to the earlier stamp, by brute force."""
    def nearest(stamp, others):
        return min(range(len(others)), key=lambda k: (abs(others[k] - stamp), k))

    return [(i, j) for i, t in enumerate(left_ns) for j in [nearest(t, right_ns)]
            if abs(t - right_ns[j]) <= tolerance_ns and nearest(right_ns[j], left_ns) == i]


def test_streaming_pairer_decides_the_mutual_nearest_pairing_as_stamps_arrive():
    from model.data.stereo_pairing import LEFT, RIGHT, StreamingPairer, pair_by_stamp

    rng = np.random.default_rng(7)
    for trial in range(150):
        n = int(rng.integers(1, 30))
        grid = np.arange(n) * 100
        left = sorted({int(t + rng.integers(-5, 6)) for t in grid if rng.random() > 0.2})
        right = sorted({int(t + rng.integers(-60, 61)) for t in grid if rng.random() > 0.2})
        tolerance = int(rng.integers(0, 70))
        expected = _reference_pairs(left, right, tolerance) if left and right else []
        # arrival order: each stream in order, interleaved by a random latency (as log time would)
        arrivals = sorted([(t + int(rng.integers(0, 300)), LEFT, t) for t in left]
                          + [(t + int(rng.integers(0, 300)), RIGHT, t) for t in right])
        order = {LEFT: iter(left), RIGHT: iter(right)}
        pairer = StreamingPairer(tolerance)
        decided = []
        for _, stream, _ in arrivals:
            decided += pairer.add(stream, next(order[stream]))
        decided += pairer.finish()
        pairs = [(i, j) for i, j in decided if i >= 0 and j >= 0]
        assert pairs == expected, trial
        assert sorted(i for i, _ in decided if i >= 0) == list(range(len(left)))  # each left decided once
        assert sorted(j for _, j in decided if j >= 0) == list(range(len(right)))
        assert pairer.unmatched == [len(left) - len(pairs), len(right) - len(pairs)]
        batch = pair_by_stamp(np.array(left, np.int64), np.array(right, np.int64), tolerance)
        assert list(zip(batch.left.tolist(), batch.right.tolist())) == expected
    # stamps wait only for the other stream to reach them, or to end
    pairer = StreamingPairer(5)
    assert pairer.add(RIGHT, 100) == [] and pairer.add(LEFT, 98) == []  # a later left may lie nearer to 100
    assert pairer.undecided(LEFT) == 1 and pairer.add(LEFT, 150) == [(0, 0)]
    assert pairer.end(RIGHT) == [(1, -1)]  # no right will come nearer to 150
    assert pairer.add(LEFT, 400) == [(2, -1)] and pairer.undecided(LEFT) == 0
    with pytest.raises(ValueError):
        pairer.add(RIGHT, 300)


@pytest.mark.parametrize("options", [{}, {"stride": 2}, {"max_frames": 3}, {"start_s": 0.35, "end_s": 0.95},
                                     {"stride": 3, "max_frames": 2, "ground_truth_topic": "none"}])
def test_one_pass_gives_the_frames_counts_and_ground_truth_of_the_index_pass(tmp_path, options):
    sequence, images = random_sequence(frames=12)
    rng = np.random.default_rng(3)
    path = tmp_path / "drops.mcap"
    write_stereo_mcap(path, sequence, drop_left=[3], drop_right=[5, 6],
                      right_stamp_offset_s=rng.uniform(-0.002, 0.002, 12),
                      log_latency_s=0.01 + rng.uniform(0, 0.02, 12), stamp_origin_ns=STAMP0_NS, chunk_size=20_000)
    counted = open_mcap(path, **options)
    one_pass = open_mcap(path, index_pass=False, **options)
    assert one_pass.length is None and one_pass.ground_truth is None and one_pass.info["pairs"] is None
    expected, frames = _frames(counted), _frames(one_pass)
    assert [(f.index, f.timestamp_s) for f in frames] == [(f.index, f.timestamp_s) for f in expected]
    assert all(np.array_equal(f.left, e.left) and np.array_equal(f.right, e.right) for f, e in zip(frames, expected))
    assert one_pass.length == counted.length == len(frames) > 0
    assert one_pass.info == {**counted.info, "index_pass": False}
    if counted.ground_truth is None:
        assert one_pass.ground_truth is None and options.get("ground_truth_topic") == "none"
    else:
        assert np.array_equal(one_pass.ground_truth.frame_indices, counted.ground_truth.frame_indices)
        assert np.allclose(one_pass.ground_truth.T_world_cam, counted.ground_truth.T_world_cam, atol=1e-12)
    assert [f.index for f in _frames(one_pass)] == [f.index for f in expected]  # iterating again: same frames


def test_run_path_decompresses_each_chunk_once(tmp_path, monkeypatch):
    from collections import Counter

    from api_schemas.jobs import JobParams
    from model.data.mcap_log import McapLog
    from services.worker.pipeline import open_job_sequence

    sequence, images = random_sequence(frames=12)
    path = tmp_path / "run.mcap"
    write_stereo_mcap(path, sequence, chunk_size=8_000, stamp_origin_ns=STAMP0_NS)  # with ground truth poses
    chunks = len(McapLog(path)._chunk_indexes)
    reads: Counter = Counter()  # chunk offset -> times it was mapped and decompressed
    map_chunk = McapLog._map_chunk

    def counted_map_chunk(self, fh, chunk_index):
        reads[chunk_index.chunk_start_offset] += 1
        return map_chunk(self, fh, chunk_index)

    monkeypatch.setattr(McapLog, "_map_chunk", counted_map_chunk)
    opened = open_job_sequence(path, JobParams(), tmp_path / "work")
    at_open = Counter(reads)
    frames = _frames(opened)
    assert _same_pixels(frames, images) and opened.length == 12 and opened.info["pairs"] == 12
    assert opened.ground_truth is not None and len(opened.ground_truth) == 12
    assert 0 < sum(at_open.values()) < chunks / 4  # the start of the log: /tf_static, calibrations, first images
    assert reads - at_open == Counter({offset: 1 for offset in reads}) and len(reads) == chunks
    reads.clear()
    _frames(open_mcap(path))  # the default open counts the pairs first, then decodes: (nearly) every chunk twice
    assert sum(reads.values()) >= sum(at_open.values()) + 2 * (chunks - 1)


def test_one_pass_reads_again_what_its_look_ahead_dropped(tmp_path):
    from model.data.mcap_reader import LOOKAHEAD_IMAGES

    frames = LOOKAHEAD_IMAGES + 12
    messages = stereo_messages(frames=frames, width=16, height=12)
    lag_ns = (frames + 2) * 100_000_000  # the right camera's messages are logged after every left one
    lagged = sorted(((t, s, m, log + (lag_ns if "/right/" in t else 0)) for t, s, m, log in messages),
                    key=lambda m: m[3])
    path = write_ros2_log(tmp_path / "lag.mcap", lagged, chunk_size=4_000)
    counted = open_mcap(path)
    one_pass = open_mcap(path, index_pass=False)
    expected, got = _frames(counted), _frames(one_pass)
    assert len(got) == len(expected) == frames
    assert all(np.array_equal(f.left, e.left) and np.array_equal(f.right, e.right) for f, e in zip(got, expected))
    assert counted.info["reread_images"] == 0 and one_pass.info["reread_images"] == frames - LOOKAHEAD_IMAGES


def test_one_pass_reports_bad_stamps_and_no_pairs_when_it_iterates(tmp_path):
    stamps = [STAMP0_NS + k * 100_000_000 for k in (0, 1, 2, 1, 4, 5)]
    backwards = open_mcap(write_ros2_log(tmp_path / "back.mcap", stereo_messages(left_stamps_ns=stamps)),
                          index_pass=False)
    with pytest.raises(InputError, match="backwards") as err:
        _frames(backwards)
    assert _code(err) == "non_monotonic_stamps"
    sequence, _ = random_sequence(frames=4)
    write_stereo_mcap(tmp_path / "off.mcap", sequence, right_stamp_offset_s=0.03)
    apart = open_mcap(tmp_path / "off.mcap", index_pass=False)
    with pytest.raises(InputError, match="no stereo pairs") as err:
        _frames(apart)
    assert _code(err) == "no_pairs" and "30 ms" in str(err.value) and apart.length is None
