"""KITTI odometry layout reader: real PNG/JPEG files, calib.txt, times.txt and poses written to tmp_path."""

from __future__ import annotations

import numpy as np
import pytest

from model.camera import StereoCalibration
from model.data.kitti import read_kitti_calib, read_kitti_sequence
from model.errors import InputError
from tests.data_samples import (HEIGHT, KITTI_BASELINE_COLOUR, KITTI_CX, KITTI_CY, KITTI_FX, KITTI_P2_TX, WIDTH,
                                textured_image, write_image, write_kitti_layout)


def test_colour_sequence_from_root(tmp_path):
    written = write_kitti_layout(tmp_path, n=4)
    seq = read_kitti_sequence(tmp_path)
    c = seq.calibration
    assert (c.fx, c.fy, c.cx, c.cy) == (KITTI_FX, KITTI_FX, KITTI_CX, KITTI_CY)
    assert c.baseline_m == pytest.approx(KITTI_BASELINE_COLOUR, abs=1e-12)  # not -P3[0,3]/fx (= 0.48)
    assert (c.width, c.height) == (WIDTH, HEIGHT)
    assert len(seq) == 4 and seq.info["folders"] == ["image_2", "image_3"]
    assert seq.info["left_camera_centre_in_cam0_m"][0] == pytest.approx(-KITTI_P2_TX / KITTI_FX)
    frames = list(seq)
    assert [f.index for f in frames] == [0, 1, 2, 3]
    np.testing.assert_allclose([f.timestamp_s for f in frames], written["times"], rtol=1e-6)
    for f, left, right in zip(frames, written["left"], written["right"]):
        np.testing.assert_array_equal(f.left, left)  # PNG is lossless and BGR->RGB is undone
        np.testing.assert_array_equal(f.right, right)
    gt = seq.ground_truth
    assert gt is not None and len(gt) == 4
    np.testing.assert_allclose(gt.T_world_cam, written["poses"], atol=1e-8)
    np.testing.assert_allclose(gt.timestamps_s, written["times"], rtol=1e-6)
    # Streaming: a second iteration decodes afresh and gives the same frames.
    np.testing.assert_array_equal(next(iter(seq)).left, frames[0].left)


def test_sequence_folder_finds_poses_two_levels_up(tmp_path):
    write_kitti_layout(tmp_path, sequence="07", n=3)
    seq = read_kitti_sequence(tmp_path / "sequences" / "07")
    assert seq.ground_truth is not None and len(seq.ground_truth) == 3
    assert seq.name == "kitti-07"


def test_sequence_id_selects_and_matches_numerically(tmp_path):
    write_kitti_layout(tmp_path, sequence="03", n=2, seed=1)
    write_kitti_layout(tmp_path, sequence="05", n=3, seed=2)
    assert len(read_kitti_sequence(tmp_path, "5")) == 3
    assert len(read_kitti_sequence(tmp_path, "03")) == 2
    with pytest.raises(InputError, match=r"holds 2 sequences \(03, 05\)"):
        read_kitti_sequence(tmp_path)
    with pytest.raises(InputError, match=r"no sequence '09' \(found 03, 05\)"):
        read_kitti_sequence(tmp_path, "09")


def test_gray_pair_and_colour_flag(tmp_path):
    written = write_kitti_layout(tmp_path, n=2, colour=True, gray=True)
    colour = read_kitti_sequence(tmp_path)
    gray = read_kitti_sequence(tmp_path, color=False)
    assert colour.info["folders"] == ["image_2", "image_3"]
    assert gray.info["folders"] == ["image_0", "image_1"]
    assert gray.calibration.baseline_m == pytest.approx(0.5)  # from P0/P1
    frame = next(iter(gray))
    assert frame.left.shape == (HEIGHT, WIDTH, 3)
    for ch in range(3):
        np.testing.assert_array_equal(frame.left[:, :, ch], written["gray_left"][0])


def test_gray_only_is_used_when_colour_absent(tmp_path):
    write_kitti_layout(tmp_path, n=2, colour=False, gray=True)
    seq = read_kitti_sequence(tmp_path, color=True)
    assert seq.info["folders"] == ["image_0", "image_1"] and "no colour pair" in seq.info["pair"]


def test_colour_decoded_as_gray_when_asked(tmp_path):
    write_kitti_layout(tmp_path, n=1)
    frame = next(iter(read_kitti_sequence(tmp_path, color=False)))
    assert np.array_equal(frame.left[:, :, 0], frame.left[:, :, 2])


def test_no_times_file_means_10_hz(tmp_path):
    write_kitti_layout(tmp_path, n=3, times=False, poses=False)
    seq = read_kitti_sequence(tmp_path)
    assert [f.timestamp_s for f in seq] == pytest.approx([0.0, 0.1, 0.2])
    assert seq.ground_truth is None


def test_stride_and_max_frames_skip_decoding(tmp_path):
    written = write_kitti_layout(tmp_path, n=7)
    (written["seq_dir"] / "image_2" / "000001.png").write_bytes(b"not a png")  # never decoded with stride 2
    seq = read_kitti_sequence(tmp_path, stride=2, max_frames=3)
    assert len(seq) == 3
    frames = list(seq)
    assert [f.index for f in frames] == [0, 2, 4]
    np.testing.assert_array_equal(frames[1].left, written["left"][2])
    assert len(seq.ground_truth) == 7  # ground truth stays keyed by source index
    with pytest.raises(InputError, match="stride"):
        read_kitti_sequence(tmp_path, stride=0)


def test_jpeg_images(tmp_path):
    written = write_kitti_layout(tmp_path, n=2, ext=".jpg")
    frame = next(iter(read_kitti_sequence(tmp_path)))
    assert np.abs(frame.left.astype(int) - written["left"][0]).mean() < 12  # lossy, but the same picture


def test_calibration_override(tmp_path):
    written = write_kitti_layout(tmp_path, n=2)
    (written["seq_dir"] / "calib.txt").unlink()
    with pytest.raises(InputError, match="calib.txt: not found"):
        read_kitti_sequence(tmp_path)
    given = StereoCalibration(fx=10, fy=10, cx=5, cy=5, baseline_m=0.2, width=WIDTH, height=HEIGHT)
    assert read_kitti_sequence(tmp_path, calibration=given).calibration == given
    wrong = StereoCalibration(fx=10, fy=10, cx=5, cy=5, baseline_m=0.2, width=WIDTH * 2, height=HEIGHT)
    with pytest.raises(InputError, match="calibration is for 80x24 images but .* is 40x24"):
        read_kitti_sequence(tmp_path, calibration=wrong)


# ------------------------------------------------------------------------------------------------- errors


def test_missing_folder(tmp_path):
    with pytest.raises(InputError, match="not found"):
        read_kitti_sequence(tmp_path / "nope")
    with pytest.raises(InputError, match="not a KITTI odometry folder"):
        read_kitti_sequence(tmp_path)


def test_no_images(tmp_path):
    seq_dir = tmp_path / "sequences" / "00"
    (seq_dir / "image_2").mkdir(parents=True)
    (seq_dir / "image_3").mkdir()
    with pytest.raises(InputError, match=r"image_2: no images"):
        read_kitti_sequence(tmp_path)
    (seq_dir / "image_3").rmdir()
    with pytest.raises(InputError, match="no complete stereo pair.*found image_2"):
        read_kitti_sequence(tmp_path)


def test_left_right_count_mismatch_names_both_counts(tmp_path):
    written = write_kitti_layout(tmp_path, n=4)
    (written["seq_dir"] / "image_3" / "000003.png").unlink()
    with pytest.raises(InputError, match=r"counts differ: 4 in .*image_2, 3 in .*image_3.*000003.png") as info:
        read_kitti_sequence(tmp_path)
    assert info.value.code == "image_count_mismatch"


def test_differing_image_sizes(tmp_path):
    written = write_kitti_layout(tmp_path, n=3)
    rng = np.random.default_rng(5)
    write_image(written["seq_dir"] / "image_3" / "000000.png", textured_image(rng, HEIGHT + 2, WIDTH))
    with pytest.raises(InputError, match="000000.png is 40x24 but .*000000.png is 40x26"):
        read_kitti_sequence(tmp_path)
    write_image(written["seq_dir"] / "image_3" / "000000.png", written["right"][0])
    write_image(written["seq_dir"] / "image_2" / "000002.png", textured_image(rng, HEIGHT, WIDTH + 4))
    seq = read_kitti_sequence(tmp_path)
    with pytest.raises(InputError, match=r"image_2/000002.png: image is 44x24 but the sequence's images are 40x24"):
        list(seq)


def test_unreadable_image_is_named(tmp_path):
    written = write_kitti_layout(tmp_path, n=3)
    bad = written["seq_dir"] / "image_3" / "000001.png"
    bad.write_bytes(bad.read_bytes()[:40])  # truncated PNG
    seq = read_kitti_sequence(tmp_path)
    frames = iter(seq)
    next(frames)
    with pytest.raises(InputError, match=r"image_3/000001.png: not a readable image"):
        next(frames)


def test_malformed_calib_names_the_line(tmp_path):
    written = write_kitti_layout(tmp_path, n=1)
    calib = written["seq_dir"] / "calib.txt"
    lines = calib.read_text().splitlines()
    calib.write_text("\n".join(lines[:2] + ["P2: 1 2 3"] + lines[3:]) + "\n")
    with pytest.raises(InputError, match=r"calib.txt:3: P2 needs 12 finite numbers"):
        read_kitti_sequence(tmp_path)
    calib.write_text("\n".join(lines[:3] + ["P3 " + lines[3][3:]]) + "\n")
    with pytest.raises(InputError, match=r"calib.txt:4: expected 'NAME: 12 numbers'"):
        read_kitti_sequence(tmp_path)
    calib.write_text("\n".join(lines[:3] + [lines[3].replace("e+00", "x", 1)]) + "\n")
    with pytest.raises(InputError, match=r"calib.txt:4: non-numeric value in P3"):
        read_kitti_calib(calib)
    calib.write_text("\n".join(lines[:3]) + "\n")
    with pytest.raises(InputError, match=r"calib.txt: lacks P3"):
        read_kitti_sequence(tmp_path)


def test_swapped_cameras_give_clear_baseline_error(tmp_path):
    written = write_kitti_layout(tmp_path, n=1)
    calib = written["seq_dir"] / "calib.txt"
    lines = calib.read_text().splitlines()
    p2, p3 = lines[2].split(":", 1)[1], lines[3].split(":", 1)[1]
    calib.write_text("\n".join(lines[:2] + [f"P2:{p3}", f"P3:{p2}"]) + "\n")
    with pytest.raises(InputError, match="calib.txt: stereo baseline must be > 0"):
        read_kitti_sequence(tmp_path)


def test_times_count_mismatch(tmp_path):
    written = write_kitti_layout(tmp_path, n=3)
    (written["seq_dir"] / "times.txt").write_text("0.0\n0.1\n")
    with pytest.raises(InputError, match=r"times.txt: 2 timestamps for 3 frames"):
        read_kitti_sequence(tmp_path)
    (written["seq_dir"] / "times.txt").write_text("0.0\nabc\n0.2\n")
    with pytest.raises(InputError, match=r"times.txt:2: expected one timestamp"):
        read_kitti_sequence(tmp_path)


def test_poses_longer_than_sequence(tmp_path):
    write_kitti_layout(tmp_path, n=3)
    poses = tmp_path / "poses" / "00.txt"
    poses.write_text(poses.read_text() * 2)
    with pytest.raises(InputError, match=r"00.txt: has a pose for frame 5 but the sequence has 3 frames"):
        read_kitti_sequence(tmp_path)
