"""open_sequence dispatch (KITTI, folder, archives), overrides, and the shared stride/max_frames helper."""

from __future__ import annotations

import tarfile
import zipfile

import numpy as np
import pytest

from model.camera import StereoCalibration
from model.data import is_mcap, open_sequence
from model.data.folder import write_folder_sequence
from model.errors import InputError
from model.sequence import StereoSequence, subsample_positions, subsample_sequence, subsampled_length
from tests.data_samples import HEIGHT, WIDTH, memory_sequence, tree, write_kitti_layout


def test_kitti_root_and_sequence_folder(tmp_path):
    write_kitti_layout(tmp_path / "kitti", sequence="04", n=3)
    write_kitti_layout(tmp_path / "kitti", sequence="05", n=2)
    seq = open_sequence(tmp_path / "kitti", sequence_id="04")
    assert seq.info["format"] == "kitti" and len(seq) == 3 and seq.ground_truth is not None
    seq = open_sequence(tmp_path / "kitti" / "sequences" / "05")
    assert seq.info["format"] == "kitti" and len(seq) == 2 and seq.ground_truth is not None
    with pytest.raises(InputError, match="sequence_id"):
        open_sequence(tmp_path / "kitti")


def test_folder_layout(tmp_path):
    sequence, frames = memory_sequence(n=4)
    root = write_folder_sequence(sequence, tmp_path / "seq")
    seq = open_sequence(root)
    assert seq.info["format"] == "folder"
    np.testing.assert_array_equal(list(seq)[3].right, frames[3].right)


def test_zip_of_folder_layout_extracts_into_work_dir(tmp_path):
    sequence, frames = memory_sequence(n=3)
    root = write_folder_sequence(sequence, tmp_path / "src" / "drive")
    archive = tmp_path / "upload.zip"
    with zipfile.ZipFile(archive, "w") as zf:
        for p in sorted(root.rglob("*")):
            zf.write(p, p.relative_to(root.parent))
    work = tmp_path / "job"
    seq = open_sequence(archive, work_dir=work)
    read = list(seq)
    np.testing.assert_array_equal(read[1].left, frames[1].left)
    assert seq.ground_truth is not None and seq.calibration == sequence.calibration
    extracted = [p for p in work.iterdir()]
    assert len(extracted) == 1 and extracted[0].name.startswith("extract-")
    assert (extracted[0] / "drive" / "left" / "000002.png").is_file()


def test_tar_gz_of_kitti_root(tmp_path):
    write_kitti_layout(tmp_path / "kitti", sequence="09", n=3)
    archive = tmp_path / "kitti.tar.gz"
    with tarfile.open(archive, "w:gz") as tf:
        tf.add(tmp_path / "kitti", arcname="dataset")
    seq = open_sequence(archive, work_dir=tmp_path / "job", stride=2)
    assert seq.info["format"] == "kitti" and seq.info["sequence"] == "09"
    assert [f.index for f in seq] == [0, 2]
    assert len(seq.ground_truth) == 3


def test_unsafe_archive_leaves_no_extraction_folder(tmp_path):
    archive = tmp_path / "bad.zip"
    with zipfile.ZipFile(archive, "w") as zf:
        zf.writestr("seq/left/0.png", b"x")
        zf.writestr("../evil.png", b"x")
    work = tmp_path / "job"
    with pytest.raises(InputError, match=r"'\.\./evil\.png'"):
        open_sequence(archive, work_dir=work)
    assert tree(work) == set()
    assert not (tmp_path / "evil.png").exists()


def test_archive_needs_work_dir(tmp_path):
    archive = tmp_path / "a.tar"
    with tarfile.open(archive, "w") as tf:
        tf.add(__file__, arcname="x.py")
    with pytest.raises(ValueError, match="work_dir"):
        open_sequence(archive)


def test_calibration_override(tmp_path):
    sequence, _ = memory_sequence(n=2)
    root = write_folder_sequence(sequence, tmp_path / "seq")
    given = StereoCalibration(fx=99, fy=99, cx=20, cy=12, baseline_m=0.5, width=WIDTH, height=HEIGHT)
    assert open_sequence(root, calibration=given).calibration == given
    write_kitti_layout(tmp_path / "kitti", n=2)
    assert open_sequence(tmp_path / "kitti", calibration=given).calibration == given
    with pytest.raises(InputError, match="calibration is for 20x24 images"):
        open_sequence(root, calibration=StereoCalibration(fx=99, fy=99, cx=20, cy=12, baseline_m=0.5, width=20,
                                                          height=HEIGHT))


def test_stride_and_max_frames_keep_source_indices(tmp_path):
    sequence, frames = memory_sequence(n=10)
    root = write_folder_sequence(sequence, tmp_path / "seq")
    seq = open_sequence(root, stride=3, max_frames=3)
    read = list(seq)
    assert len(seq) == 3 and [f.index for f in read] == [0, 3, 6]
    np.testing.assert_array_equal(read[2].left, frames[6].left)
    assert [f.timestamp_s for f in read] == [frames[i].timestamp_s for i in (0, 3, 6)]
    for bad in ({"stride": 0}, {"stride": 1.5}, {"max_frames": 0}, {"max_frames": -2}):
        with pytest.raises(InputError, match="stride|max_frames"):
            open_sequence(root, **bad)


def test_subsample_helper_on_a_stream():
    sequence, frames = memory_sequence(n=10)
    pulled = []

    def counting_frames():
        for frame in frames:
            pulled.append(frame.index)
            yield frame

    stream = StereoSequence(sequence.calibration, counting_frames, length=None, ground_truth=sequence.ground_truth)
    sub = subsample_sequence(stream, stride=4, max_frames=2)
    assert [f.index for f in sub] == [0, 4]
    assert pulled == [0, 1, 2, 3, 4]  # nothing read past the last kept frame
    assert sub.length is None and sub.ground_truth is sequence.ground_truth
    assert sub.info["stride"] == 4 and sub.info["max_frames"] == 2
    assert subsample_sequence(sequence) is sequence
    known = subsample_sequence(sequence, stride=3)
    assert len(known) == 4 == len(list(known)) == subsampled_length(10, 3)
    assert list(subsample_positions(10, 3, 2)) == [0, 3] and list(subsample_positions(0, 2)) == []


def test_unknown_inputs(tmp_path):
    with pytest.raises(InputError, match="input not found") as info:
        open_sequence(tmp_path / "missing")
    assert info.value.code == "not_found"
    (tmp_path / "stuff").mkdir()
    (tmp_path / "stuff" / "images").mkdir()
    (tmp_path / "stuff" / "notes.txt").write_text("x")
    with pytest.raises(InputError, match=r"no known sequence layout \(looked for sequences/, image_2/ or image_0/ "
                                         r"\(KITTI\), left/ \+ right/ .*found images/, notes.txt"):
        open_sequence(tmp_path / "stuff")
    with pytest.raises(InputError, match="not a recognised input"):
        open_sequence(tmp_path / "stuff" / "notes.txt")


def test_mcap_detection_by_name_and_magic(tmp_path):
    named = tmp_path / "log.mcap"
    named.write_bytes(b"")
    magic = tmp_path / "log.bin"
    magic.write_bytes(b"\x89MCAP0\r\n" + bytes(20))
    other = tmp_path / "log.txt"
    other.write_bytes(b"hello")
    assert is_mcap(named) and is_mcap(magic) and not is_mcap(other)


def _write_ros2_stereo_log(path, frames, calibration):
    """A real ROS 2 MCAP (official writer): rgb8 Image + CameraInfo for /cam/left and /cam/right."""
    from mcap_ros2.writer import Writer

    from model.data.ros2_msgdefs import MSGDEFS

    P_left, P_right = calibration.projection_matrices()
    with open(path, "wb") as fh:
        writer = Writer(fh)
        image_schema = writer.register_msgdef("sensor_msgs/msg/Image", MSGDEFS["sensor_msgs/msg/Image"])
        info_schema = writer.register_msgdef("sensor_msgs/msg/CameraInfo", MSGDEFS["sensor_msgs/msg/CameraInfo"])
        for frame in frames:
            stamp_ns = int(round(frame.timestamp_s * 1e9))
            header = {"stamp": {"sec": stamp_ns // 10**9, "nanosec": stamp_ns % 10**9}, "frame_id": ""}
            for side, image, P in (("left", frame.left, P_left), ("right", frame.right, P_right)):
                header["frame_id"] = f"cam_{side}"
                info = {"header": header, "height": calibration.height, "width": calibration.width,
                        "distortion_model": "plumb_bob", "d": [0.0] * 5, "k": calibration.K.reshape(-1).tolist(),
                        "r": np.eye(3).reshape(-1).tolist(), "p": P.reshape(-1).tolist(), "binning_x": 0,
                        "binning_y": 0, "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0,
                                                "do_rectify": False}}
                writer.write_message(f"/cam/{side}/camera_info", info_schema, info, log_time=stamp_ns,
                                     publish_time=stamp_ns)
                msg = {"header": header, "height": image.shape[0], "width": image.shape[1], "encoding": "rgb8",
                       "is_bigendian": 0, "step": image.shape[1] * 3, "data": image.tobytes()}
                writer.write_message(f"/cam/{side}/image_raw", image_schema, msg, log_time=stamp_ns,
                                     publish_time=stamp_ns)
        writer.finish()


def test_mcap_log_and_folder_with_one_log(tmp_path):
    sequence, frames = memory_sequence(n=6)
    log = tmp_path / "drive" / "log.mcap"
    log.parent.mkdir()
    _write_ros2_stereo_log(log, frames, sequence.calibration)
    options = {"left_topic": "/cam/left/image_raw", "right_topic": "/cam/right/image_raw"}
    seq = open_sequence(log, stride=2, max_frames=2, mcap_options=options)
    read = list(seq)
    assert [f.index for f in read] == [0, 2]
    np.testing.assert_array_equal(read[1].left, frames[2].left)
    np.testing.assert_array_equal(read[1].right, frames[2].right)
    assert seq.calibration.baseline_m == pytest.approx(sequence.calibration.baseline_m)
    assert len(list(open_sequence(log.parent, mcap_options=options))) == 6  # a folder holding one log
