"""model.trajectory: the Trajectory type and its KITTI / TUM / JSON files, including malformed ones."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from model.errors import InputError
from model.geometry import axis_angle_to_matrix, make_transform
from model.trajectory import (
    Trajectory,
    guess_format,
    read_json,
    read_kitti,
    read_trajectory,
    read_tum,
    write_json,
    write_kitti,
    write_trajectory,
    write_tum,
)


def _trajectory(n: int = 40, frame_indices=None, seed: int = 0) -> Trajectory:
    rng = np.random.default_rng(seed)
    T = make_transform(axis_angle_to_matrix(rng.normal(0, 0.5, (n, 3))), rng.normal(0, 20, (n, 3)))
    return Trajectory.from_poses(T, frame_indices=frame_indices)


def _kitti_line(T: np.ndarray, index: int | None = None) -> str:
    numbers = " ".join(f"{v:.6e}" for v in T[:3, :4].reshape(-1))
    return numbers if index is None else f"{index} {numbers}"


def test_kitti_round_trip_12_numbers(tmp_path: Path):
    traj = _trajectory()
    write_kitti(traj, tmp_path / "a.txt")
    lines = (tmp_path / "a.txt").read_text().splitlines()
    assert len(lines) == 40 and all(len(line.split()) == 12 for line in lines)
    back = read_kitti(tmp_path / "a.txt")
    assert np.allclose(back.T_world_cam, traj.T_world_cam, atol=1e-7)
    assert np.array_equal(back.frame_indices, np.arange(40)) and np.allclose(back.timestamps_s, np.arange(40) / 10)


def test_kitti_round_trip_13_numbers_with_skipped_frames(tmp_path: Path):
    idx = np.array([3, 4, 7, 8, 20, 21, 50])
    traj = _trajectory(len(idx), frame_indices=idx)
    write_kitti(traj, tmp_path / "b.txt")
    assert all(len(line.split()) == 13 for line in (tmp_path / "b.txt").read_text().splitlines())
    back = read_trajectory(tmp_path / "b.txt")
    assert np.array_equal(back.frame_indices, idx)
    assert np.allclose(back.timestamps_s, idx / 10.0)
    assert np.allclose(back.T_world_cam, traj.T_world_cam, atol=1e-7)


def test_tum_round_trip(tmp_path: Path):
    traj = _trajectory(25)
    write_tum(traj, tmp_path / "c.tum")
    text = (tmp_path / "c.tum").read_text()
    assert text.startswith("#") and all(len(line.split()) == 8 for line in text.splitlines()[1:])
    back = read_tum(tmp_path / "c.tum")
    assert np.allclose(back.T_world_cam, traj.T_world_cam, atol=1e-8)
    assert np.allclose(back.timestamps_s, traj.timestamps_s)
    assert guess_format(tmp_path / "c.tum") == "tum"
    plain = tmp_path / "c.txt"
    plain.write_text(text)
    assert guess_format(plain) == "tum"  # from the column count


def test_json_round_trip(tmp_path: Path):
    traj = _trajectory(10, frame_indices=np.arange(5, 25, 2))
    write_json(traj, tmp_path / "d.json")
    data = json.loads((tmp_path / "d.json").read_text())
    assert set(data) == {"frame_indices", "timestamps_s", "T_world_cam"} and len(data["T_world_cam"][0]) == 16
    back = read_json(tmp_path / "d.json")
    assert np.array_equal(back.frame_indices, traj.frame_indices)
    assert np.allclose(back.T_world_cam, traj.T_world_cam, atol=1e-12)


@pytest.mark.parametrize("fmt", ["kitti", "tum", "json"])
def test_write_read_every_format(tmp_path: Path, fmt: str):
    traj = _trajectory(12, seed=3)
    path = tmp_path / f"t.{ {'kitti': 'txt', 'tum': 'tum', 'json': 'json'}[fmt] }"
    write_trajectory(traj, path, fmt)
    back = read_trajectory(path)  # format guessed
    assert np.allclose(back.T_world_cam, traj.T_world_cam, atol=1e-7)
    back_explicit = read_trajectory(path, fmt)
    assert np.allclose(back_explicit.positions, traj.positions, atol=1e-7)


def _good_lines(n: int = 5) -> list[str]:
    return [_kitti_line(T) for T in _trajectory(n).T_world_cam]


def _assert_input_error(path: Path, line_no: int, fragment: str, reader=read_kitti) -> None:
    with pytest.raises(InputError) as info:
        reader(path)
    message = str(info.value)
    assert str(path) in message and f":{line_no}:" in message and fragment in message, message
    assert info.value.code == "bad_trajectory"


def test_wrong_column_count_names_file_and_line(tmp_path: Path):
    lines = _good_lines()
    lines[2] = " ".join(lines[2].split()[:11])
    path = tmp_path / "cols.txt"
    path.write_text("\n".join(lines) + "\n")
    _assert_input_error(path, 3, "found 11")


def test_non_numeric_value_names_file_and_line(tmp_path: Path):
    lines = _good_lines()
    parts = lines[3].split()
    parts[5] = "abc"
    lines[3] = " ".join(parts)
    path = tmp_path / "nan.txt"
    path.write_text("\n".join(lines) + "\n")
    _assert_input_error(path, 4, "non-numeric")


def test_non_rotation_names_file_and_line(tmp_path: Path):
    lines = _good_lines()
    T = np.eye(4)
    T[:3, :3] *= 2.0
    lines[1] = _kitti_line(T)
    path = tmp_path / "rot.txt"
    path.write_text("\n".join(lines) + "\n")
    _assert_input_error(path, 2, "not a rotation")


def test_non_increasing_index_names_file_and_line(tmp_path: Path):
    Ts = _trajectory(4).T_world_cam
    lines = [_kitti_line(Ts[0], 0), _kitti_line(Ts[1], 5), _kitti_line(Ts[2], 5), _kitti_line(Ts[3], 9)]
    path = tmp_path / "idx.txt"
    path.write_text("\n".join(lines) + "\n")
    _assert_input_error(path, 3, "does not increase")


def test_tum_errors_name_file_and_line(tmp_path: Path):
    path = tmp_path / "bad.tum"
    path.write_text("# t x y z qx qy qz qw\n0.0 0 0 0 0 0 0 1\n0.1 1 0 0 0 0 0.5 0.5\n")
    _assert_input_error(path, 3, "unit length", reader=read_tum)
    path.write_text("0.0 0 0 0 0 0 0 1\n0.0 1 0 0 0 0 0 1\n")
    _assert_input_error(path, 2, "timestamp does not increase", reader=read_tum)


def test_missing_and_empty_files_are_input_errors(tmp_path: Path):
    with pytest.raises(InputError, match="not found"):
        read_trajectory(tmp_path / "nope.txt")
    (tmp_path / "empty.txt").write_text("# only a comment\n\n")
    with pytest.raises(InputError, match="no poses"):
        read_trajectory(tmp_path / "empty.txt")
    (tmp_path / "bin.txt").write_bytes(b"\xff\xfe\x00\x81" * 10)
    with pytest.raises(InputError, match="bin.txt"):
        read_kitti(tmp_path / "bin.txt")


def test_relative_motions_and_from_relative_round_trip():
    traj = _trajectory(30, seed=5).relative_to_first()
    assert np.allclose(traj.T_world_cam[0], np.eye(4), atol=1e-12)
    steps = traj.relative_motions()  # T_t_t1: frame t+1 -> frame t
    assert steps.shape == (29, 4, 4)
    assert np.allclose(traj.T_world_cam[:-1] @ steps, traj.T_world_cam[1:], atol=1e-9)
    again = Trajectory.from_relative(steps, traj.timestamps_s, traj.frame_indices)
    assert np.allclose(again.T_world_cam, traj.T_world_cam, atol=1e-9)


def test_select_path_length_and_index_checks():
    T = make_transform(np.broadcast_to(np.eye(3), (5, 3, 3)), np.array([[0, 0, z] for z in (0, 1, 3, 6, 10)]))
    traj = Trajectory.from_poses(T, frame_indices=[0, 2, 4, 6, 8])
    assert traj.path_length_m() == pytest.approx(10.0)
    sub = traj.select([2, 6])
    assert np.array_equal(sub.frame_indices, [2, 6]) and np.allclose(sub.positions[:, 2], [1, 6])
    with pytest.raises(KeyError):
        traj.select([3])
    with pytest.raises(InputError):
        Trajectory.from_poses(T, frame_indices=[0, 2, 2, 6, 8])


def test_tum_prediction_that_skips_frames_is_matched_to_ground_truth_by_time(tmp_path: Path):
    from model.trajectory import match_frames_by_time, write_tum

    gt = _trajectory(12)
    kept = np.array([0, 1, 2, 5, 6, 11])
    pred = gt.select(gt.frame_indices[kept])
    path = tmp_path / "pred.tum"
    write_tum(pred, path)
    matched = match_frames_by_time(gt, read_tum(path))
    assert matched.frame_indices.tolist() == gt.frame_indices[kept].tolist()
    assert np.allclose(matched.T_world_cam, pred.T_world_cam, atol=1e-8)
    late = Trajectory(pred.T_world_cam[:1], pred.timestamps_s[:1] + 100.0, [0])
    with pytest.raises(InputError, match="no ground-truth frame"):
        match_frames_by_time(gt, late)
