"""Plain folder layout: write_folder_sequence round trips, calibration files, ground truth, and errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from model.camera import StereoCalibration
from model.data.folder import read_folder_sequence, write_folder_sequence
from model.errors import InputError
from model.geometry import matrix_to_quaternion
from model.sequence import subsample_sequence
from tests.data_samples import HEIGHT, WIDTH, memory_sequence, textured_image, tree, write_image


def _plain_folder(root, names, seed=0, calib="fx: 50\nfy: 50\ncx: 20\ncy: 12\nbaseline: 0.25\n"):
    """left/ and right/ images with the given file names plus calibration.yaml; returns the left images."""
    rng = np.random.default_rng(seed)
    lefts = []
    for name in names:
        left = textured_image(rng)
        write_image(root / "left" / name, left)
        write_image(root / "right" / name, textured_image(rng))
        lefts.append(left)
    if calib is not None:
        (root / "calibration.yaml").write_text(calib)
    return lefts


def test_write_then_read_round_trip(tmp_path):
    sequence, frames = memory_sequence(n=5)
    calls = []
    out = write_folder_sequence(sequence, tmp_path / "seq", progress=lambda done, total: calls.append((done, total)))
    assert calls[-1] == (5, 5)
    assert {"left/000000.png", "right/000004.png", "calibration.json", "times.txt", "poses.txt"} <= tree(out)
    back = read_folder_sequence(out)
    assert back.calibration == sequence.calibration
    assert len(back) == 5 and back.info["calibration"] == "calibration.json"
    for original, read in zip(frames, back):
        assert read.index == original.index
        assert read.timestamp_s == original.timestamp_s  # repr() keeps every bit
        np.testing.assert_array_equal(read.left, original.left)
        np.testing.assert_array_equal(read.right, original.right)
    np.testing.assert_allclose(back.ground_truth.T_world_cam, sequence.ground_truth.T_world_cam, atol=1e-8)
    np.testing.assert_array_equal(back.ground_truth.timestamps_s, sequence.ground_truth.timestamps_s)


def test_writing_is_deterministic(tmp_path):
    sequence, _ = memory_sequence(n=3, seed=4)
    a = write_folder_sequence(sequence, tmp_path / "a")
    b = write_folder_sequence(sequence, tmp_path / "b")
    assert tree(a) == tree(b)
    for rel in tree(a):
        if (a / rel).is_file():
            assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel


def test_subsampled_sequence_is_renumbered_with_its_poses(tmp_path):
    sequence, frames = memory_sequence(n=7)
    out = write_folder_sequence(subsample_sequence(sequence, stride=3), tmp_path / "sub")
    back = read_folder_sequence(out)
    read = list(back)
    assert [f.index for f in read] == [0, 1, 2]
    np.testing.assert_array_equal(read[2].left, frames[6].left)
    np.testing.assert_allclose(back.ground_truth.T_world_cam, sequence.ground_truth.T_world_cam[[0, 3, 6]], atol=1e-8)
    np.testing.assert_array_equal(back.ground_truth.frame_indices, [0, 1, 2])


def test_yaml_calibration_size_from_first_image_and_natural_order(tmp_path):
    lefts = _plain_folder(tmp_path, ["f10.png", "f2.png", "f1.png"])
    seq = read_folder_sequence(tmp_path)
    c = seq.calibration
    assert (c.fx, c.cx, c.baseline_m, c.width, c.height) == (50, 20, 0.25, WIDTH, HEIGHT)
    frames = list(seq)
    np.testing.assert_array_equal(frames[0].left, lefts[2])  # f1, f2, f10
    np.testing.assert_array_equal(frames[2].left, lefts[0])
    assert [f.timestamp_s for f in frames] == pytest.approx([0.0, 0.1, 0.2])
    assert seq.ground_truth is None


def test_json_calibration_and_jpeg(tmp_path):
    lefts = _plain_folder(tmp_path, ["a.jpg", "b.jpg"], calib=None)
    (tmp_path / "calibration.json").write_text(json.dumps(
        {"fx": 40, "fy": 41, "cx": 19.5, "cy": 11.5, "baseline_m": 0.12, "width": WIDTH, "height": HEIGHT}))
    seq = read_folder_sequence(tmp_path)
    assert seq.calibration.baseline_m == 0.12 and seq.calibration.fy == 41
    assert np.abs(next(iter(seq)).left.astype(int) - lefts[0]).mean() < 12


def test_tum_ground_truth_matched_by_timestamp(tmp_path):
    _plain_folder(tmp_path, [f"{i:03d}.png" for i in range(4)])
    stamps = np.array([10.0, 10.1, 10.2, 10.3])
    (tmp_path / "times.txt").write_text("".join(f"{t}\n" for t in stamps))
    # Ground truth at 200 Hz with a 0.4 ms clock offset, covering frames 1..3 only.
    gt_stamps = np.arange(10.05, 10.35, 0.005) + 0.0004
    lines = []
    for k, t in enumerate(gt_stamps):
        yaw = 0.001 * k
        q = matrix_to_quaternion(np.array([[np.cos(yaw), 0, np.sin(yaw)], [0, 1, 0], [-np.sin(yaw), 0, np.cos(yaw)]]))
        lines.append(f"{t:.6f} {k * 0.01:.6f} 0 0 {q[0]:.12f} {q[1]:.12f} {q[2]:.12f} {q[3]:.12f}")
    (tmp_path / "groundtruth.tum").write_text("# t tx ty tz qx qy qz qw\n" + "\n".join(lines) + "\n")
    seq = read_folder_sequence(tmp_path)
    gt = seq.ground_truth
    assert seq.info["ground_truth"] == "groundtruth.tum"
    np.testing.assert_array_equal(gt.frame_indices, [1, 2, 3])
    np.testing.assert_array_equal(gt.timestamps_s, stamps[1:])
    np.testing.assert_allclose(gt.positions[:, 0], [0.10, 0.30, 0.50], atol=1e-9)  # k = 10, 30, 50
    # Without times.txt the frames are at 0, 0.1, ... s: nothing matches, and the error says why.
    (tmp_path / "times.txt").unlink()
    with pytest.raises(InputError, match=r"groundtruth.tum: no pose within 1 ms of any frame timestamp.*times.txt"):
        read_folder_sequence(tmp_path)


def test_calibration_override_and_missing_calibration(tmp_path):
    _plain_folder(tmp_path, ["0.png"], calib=None)
    with pytest.raises(InputError, match=r"no calibration file \(looked for calibration.yaml"):
        read_folder_sequence(tmp_path)
    given = StereoCalibration(fx=30, fy=30, cx=20, cy=12, baseline_m=0.1, width=WIDTH, height=HEIGHT)
    assert read_folder_sequence(tmp_path, calibration=given).calibration == given


# ------------------------------------------------------------------------------------------------- errors


def test_unmatched_names_report_the_first(tmp_path):
    _plain_folder(tmp_path, ["000.png", "001.png", "002.png"])
    (tmp_path / "right" / "001.png").rename(tmp_path / "right" / "001b.png")
    with pytest.raises(InputError, match=r"do not match one to one: .*left/001.png has no partner in .*right") as info:
        read_folder_sequence(tmp_path)
    assert info.value.code == "image_name_mismatch"


def test_count_mismatch_names_both_counts(tmp_path):
    _plain_folder(tmp_path, ["000.png", "001.png", "002.png"])
    (tmp_path / "left" / "002.png").unlink()
    with pytest.raises(InputError, match=r"counts differ: 2 in .*left, 3 in .*right; first unmatched: .*right/002.png"):
        read_folder_sequence(tmp_path)


def test_missing_right_folder_and_empty_left(tmp_path):
    (tmp_path / "left").mkdir()
    with pytest.raises(InputError, match="no right/ folder"):
        read_folder_sequence(tmp_path)
    (tmp_path / "right").mkdir()
    with pytest.raises(InputError, match=r"left: no images"):
        read_folder_sequence(tmp_path)


def test_bad_calibration_files(tmp_path):
    _plain_folder(tmp_path, ["0.png"], calib="fx: 50\nfy: 50\ncx: [20\ncy: 12\n")
    with pytest.raises(InputError, match=r"calibration.yaml:\d+: invalid YAML"):
        read_folder_sequence(tmp_path)
    (tmp_path / "calibration.yaml").write_text("fx: 50\nfy: 50\ncx: 20\ncy: 12\n")
    with pytest.raises(InputError, match=r"calibration.yaml: calibration lacks the field 'baseline'"):
        read_folder_sequence(tmp_path)
    (tmp_path / "calibration.yaml").write_text("fx: 50\nfy: 50\ncx: 20\ncy: 12\nbaseline: 0.2\nwidth: 64\n")
    with pytest.raises(InputError, match=r"calibration is for 64x24 images but .*0.png is 40x24"):
        read_folder_sequence(tmp_path)
    (tmp_path / "calibration.json").write_text("{")
    with pytest.raises(InputError, match="several calibration files"):
        read_folder_sequence(tmp_path)
    (tmp_path / "calibration.yaml").unlink()
    with pytest.raises(InputError, match=r"calibration.json:1: invalid JSON"):
        read_folder_sequence(tmp_path)


def test_differing_sizes_and_unreadable_image(tmp_path):
    _plain_folder(tmp_path, ["0.png", "1.png", "2.png"])
    write_image(tmp_path / "right" / "1.png", textured_image(np.random.default_rng(1), HEIGHT, WIDTH - 2))
    (tmp_path / "left" / "2.png").write_bytes(b"\x89PNG\r\n\x1a\n broken")
    frames = iter(read_folder_sequence(tmp_path))
    next(frames)
    with pytest.raises(InputError, match=r"right/1.png: image is 38x24"):
        next(frames)
    seq = read_folder_sequence(tmp_path, stride=2)
    with pytest.raises(InputError, match=r"left/2.png: not a readable image"):
        list(seq)


def test_kitti_poses_file_in_folder_layout(tmp_path):
    _plain_folder(tmp_path, ["0.png", "1.png"])
    (tmp_path / "poses.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1 x\n")
    with pytest.raises(InputError, match=r"poses.txt:2: non-numeric"):
        read_folder_sequence(tmp_path)
    (tmp_path / "poses.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1 2\n")
    gt = read_folder_sequence(tmp_path).ground_truth
    np.testing.assert_allclose(gt.positions[:, 2], [0, 2])
