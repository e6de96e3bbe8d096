"""The synthetic stereo world: its ground truth agrees with its pixels, and its files read back.

Everything here renders real images through the real ray caster at small sizes, writes real files
(PNG, KITTI layout, folder layout, MCAP) and reads them back with the project's readers.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from model.errors import InputError
from model.geometry import rotation_angle, se3_inverse
from model.synthetic import (PRESETS, make_scenario, make_sequence, make_world, preset_calibration,
                             render_frame)
from model.synthetic.photometric import parse_lighting
from model.synthetic.texture import Footprint, MipTexture, bands, box, fourier_noise, pulse, squash
from model.synthetic.writers import (depth_to_png16, encode_png, flow_to_png16, read_depth_png, read_flow_png,
                                     write_scenario)
from model.trajectory import read_kitti

SIZE = (128, 384)  # (H, W): small but wide like KITTI


@pytest.fixture(scope="module")
def scenario():
    """A drive without stops, static lighting and no sensor noise: brightness constancy holds."""
    return make_scenario("kitti-like", frames=40, seed=11, size=SIZE, stops="none", lighting="static", noise=0.0)


def _pixel_grid(calib):
    return np.meshgrid(np.arange(calib.width, dtype=np.float32), np.arange(calib.height, dtype=np.float32))


def _unoccluded_temporal(scenario, i, view, view1):
    """Pixels of frame i whose surface point is visible in frame i+1 (predicted depth matches rendered)."""
    calib = scenario.calibration
    uu, vv = _pixel_grid(calib)
    T_t1_t = se3_inverse(scenario.ground_truth.relative_motions()[i])
    xt, yt = (uu - calib.cx) / calib.fx, (vv - calib.cy) / calib.fy
    d = view.depth_m
    z1 = T_t1_t[2, 0] * xt * d + T_t1_t[2, 1] * yt * d + T_t1_t[2, 2] * d + T_t1_t[2, 3]
    mx, my = uu + view.flow_px[..., 0], vv + view.flow_px[..., 1]
    inside = (mx >= 0) & (mx <= calib.width - 1) & (my >= 0) & (my <= calib.height - 1)
    d1 = cv2.remap(view1.depth_m, mx, my, cv2.INTER_NEAREST)
    return view.flow_valid & inside & (np.abs(d1 - z1) < 0.02 * z1 + 0.05), mx, my


def test_stereo_warp_with_true_disparity_reproduces_left(scenario):
    calib = scenario.calibration
    uu, vv = _pixel_grid(calib)
    for i in (3, 25):
        view = scenario.render(i, with_flow=False)
        mapx = uu - view.disparity_px
        right = view.right.astype(np.float32) / 255.0
        warped = cv2.remap(right, mapx, vv, cv2.INTER_LINEAR)
        right_depth = cv2.remap(view.right_depth_m, mapx, vv, cv2.INTER_NEAREST)
        valid = ((view.depth_m > 0) & (mapx >= 0) & (mapx <= calib.width - 1)
                 & (np.abs(right_depth - view.depth_m) < 0.02 * view.depth_m + 0.05))
        assert valid.mean() > 0.6
        err = np.abs(warped - view.left.astype(np.float32) / 255.0).mean(axis=-1)[valid]
        assert np.median(err) < 0.02, np.median(err)
        # and the geometry is not trivially flat: disparities span a real range
        assert np.percentile(view.disparity_px[valid], 95) > 4 * np.percentile(view.disparity_px[valid], 5)


def test_temporal_warp_with_true_depth_and_pose_reproduces_frame(scenario):
    for i in (5, 30):
        view, view1 = scenario.render(i), scenario.render(i + 1)
        valid, mx, my = _unoccluded_temporal(scenario, i, view, view1)
        assert valid.mean() > 0.5
        warped = cv2.remap(view1.left.astype(np.float32) / 255.0, mx, my, cv2.INTER_LINEAR)
        err = np.abs(warped - view.left.astype(np.float32) / 255.0).mean(axis=-1)[valid]
        assert np.median(err) < 0.02, np.median(err)
        # the camera really moved: flow is not zero
        assert np.median(np.hypot(*np.moveaxis(view.flow_px[valid], -1, 0))) > 0.3


def test_flow_agrees_with_depth_and_relative_pose_by_reprojection(scenario):
    """The flow of a pixel is where its back-projected 3D point lands in the next camera (T_t_t1)."""
    i = 12
    view = scenario.render(i)
    calib = scenario.calibration
    T_t_t1 = scenario.ground_truth.relative_motions()[i]
    v, u = 70, 200
    z = float(view.depth_m[v, u])
    assert z > 0
    p_t = np.array([(u - calib.cx) / calib.fx * z, (v - calib.cy) / calib.fy * z, z, 1.0])
    p_t1 = se3_inverse(T_t_t1) @ p_t
    u1 = calib.fx * p_t1[0] / p_t1[2] + calib.cx
    v1 = calib.fy * p_t1[1] / p_t1[2] + calib.cy
    np.testing.assert_allclose(view.flow_px[v, u], [u1 - u, v1 - v], atol=2e-3)


def test_orb_matches_have_the_disparity_the_depth_predicts():
    scenario = make_scenario("kitti-like", frames=3, seed=4, size=(256, 768), stops="none", noise=0.0)
    view = scenario.render(1, with_flow=False)
    orb = cv2.ORB_create(nfeatures=1500)
    gl = cv2.cvtColor(view.left, cv2.COLOR_RGB2GRAY)
    gr = cv2.cvtColor(view.right, cv2.COLOR_RGB2GRAY)
    kl, dl = orb.detectAndCompute(gl, None)
    kr, dr = orb.detectAndCompute(gr, None)
    matches = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True).match(dl, dr)
    errors = []
    for m in matches:
        (xl, yl), (xr, yr) = kl[m.queryIdx].pt, kr[m.trainIdx].pt
        if abs(yl - yr) > 1.0:  # rectified: true matches share a row
            continue
        d_true = view.disparity_px[int(round(yl)), int(round(xl))]
        if d_true <= 0:
            continue
        errors.append(abs((xl - xr) - d_true))
    assert len(errors) > 100, len(errors)
    assert np.median(errors) < 1.0, np.median(errors)


def test_poses_file_integrates_to_the_rendered_camera_path(tmp_path):
    scenario = make_scenario("kitti-like", frames=40, seed=12, size=(64, 192), stops="3:0.5", noise=0.0)
    write_scenario(scenario, tmp_path, "kitti")
    poses = read_kitti(tmp_path / "poses" / "00.txt")
    assert len(poses) == scenario.frames
    np.testing.assert_allclose(poses.T_world_cam[0], np.eye(4), atol=1e-12)
    # chaining the file's relative motions from the first rendered pose gives every rendered pose
    T_map_cam = scenario.drive.T_map_cam
    chained = T_map_cam[0].copy()
    for k, T_step in enumerate(poses.relative_motions()):
        chained = chained @ T_step
        np.testing.assert_allclose(chained, T_map_cam[k + 1], atol=1e-6)
    # render_frame with a file pose reproduces the scenario's image of that frame
    k = 17
    direct = render_frame(scenario.world, poses.T_world_cam[k], scenario.calibration)
    from_scenario = scenario.render(k, with_flow=False)
    # (the file's poses differ from the rendered ones by rounding only, which can flip a silhouette pixel)
    diff = np.abs(direct.left.astype(int) - from_scenario.left.astype(int)).max(axis=-1)
    assert np.mean(diff <= 1) > 0.995
    close = np.isclose(direct.depth_m, from_scenario.depth_m, rtol=1e-4, atol=1e-4)
    assert close.mean() > 0.999
    np.testing.assert_allclose(np.diff(poses.timestamps_s), 0.1, atol=1e-9)


def test_kitti_layout_reads_back_with_the_kitti_reader(scenario, tmp_path):
    from model.data.kitti import read_kitti_calib, read_kitti_sequence

    small = make_scenario("kitti-like", frames=6, seed=2, size=(96, 320), noise=0.0)
    seq_dir = write_scenario(small, tmp_path, "kitti", sequence_id="07", flow=True)
    seq = read_kitti_sequence(tmp_path, "07")
    c, c0 = seq.calibration, small.calibration
    assert (c.width, c.height) == (320, 96)
    np.testing.assert_allclose([c.fx, c.fy, c.cx, c.cy, c.baseline_m], [c0.fx, c0.fy, c0.cx, c0.cy, c0.baseline_m],
                               rtol=1e-9)
    matrices = read_kitti_calib(seq_dir / "calib.txt")
    assert set(matrices) == {"P0", "P1", "P2", "P3", "Tr"}
    np.testing.assert_allclose(matrices["P1"][0, 3], -c0.fx * c0.baseline_m, rtol=1e-9)
    frames = list(seq)
    assert len(frames) == 6
    view = small.render(4)
    assert np.array_equal(frames[4].left, view.left) and np.array_equal(frames[4].right, view.right)
    np.testing.assert_allclose(seq.ground_truth.T_world_cam, small.ground_truth.T_world_cam, atol=1e-8)
    # depth PNG: metres * 256 in uint16, 0 for sky
    depth = read_depth_png(seq_dir / "depth_2" / "000004.png")
    sky = view.depth_m == 0
    assert sky.any() and np.all(depth[sky] == 0)
    near = (view.depth_m > 0) & (view.depth_m < 200)
    assert np.abs(depth[near] - view.depth_m[near]).max() <= 0.5 / 256 + 1e-6
    # flow PNG: KITTI flow format for frames 0..N-2
    flow, valid = read_flow_png(seq_dir / "flow_2" / "000004.png")
    assert np.array_equal(valid, view.flow_valid)
    assert np.abs(flow[valid] - view.flow_px[valid]).max() <= 0.5 / 64 + 1e-6
    assert not (seq_dir / "flow_2" / "000005.png").exists()
    assert len((seq_dir / "times.txt").read_text().split()) == 6


def test_png_encodings_round_trip_exactly(tmp_path):
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.5, 250.0, size=(7, 9)).astype(np.float32)
    depth[0, 0] = 0.0
    depth[1, 1] = 400.0  # beyond the format's range -> invalid
    (tmp_path / "d.png").write_bytes(encode_png(depth_to_png16(depth)))
    back = read_depth_png(tmp_path / "d.png")
    assert back[0, 0] == 0 and back[1, 1] == 0
    ok = (depth > 0) & (depth < 255)
    assert np.abs(back[ok] - depth[ok]).max() <= 0.5 / 256 + 1e-6
    flow = rng.uniform(-100, 100, size=(7, 9, 2)).astype(np.float32)
    valid = rng.random((7, 9)) > 0.3
    flow[2, 2] = (700.0, 0.0)  # out of range -> invalid
    (tmp_path / "f.png").write_bytes(encode_png(flow_to_png16(flow, valid)))
    raw = cv2.imread(str(tmp_path / "f.png"), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16 and raw.shape == (7, 9, 3)
    f_back, v_back = read_flow_png(tmp_path / "f.png")
    expect_valid = valid.copy()
    expect_valid[2, 2] = False
    assert np.array_equal(v_back, expect_valid)
    # channel order in the file is R = u, G = v, B = valid (cv2 reads BGR)
    assert np.array_equal(raw[..., 0][expect_valid], np.ones(expect_valid.sum()))
    assert np.abs(f_back[expect_valid] - flow[expect_valid]).max() <= 0.5 / 64 + 1e-6


def _digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def test_same_seed_gives_byte_identical_files(tmp_path):
    recipe = dict(preset="kitti-like", frames=5, seed=21, size=(64, 192), stops="0.1:0.2", lighting="all")
    write_scenario(make_scenario(**recipe), tmp_path / "a", "kitti", flow=True)
    write_scenario(make_scenario(**recipe), tmp_path / "b", "kitti", flow=True, workers=2)
    a, b = _digest(tmp_path / "a"), _digest(tmp_path / "b")
    assert len(a) == 5 * 3 + 4 + 3 + 1 and a == b
    write_scenario(make_scenario(**{**recipe, "seed": 22}), tmp_path / "c", "kitti", flow=True)
    c = _digest(tmp_path / "c")
    assert c["sequences/00/image_2/000000.png"] != a["sequences/00/image_2/000000.png"]


def test_different_seeds_give_different_worlds():
    w1, w2, w1_again = make_world("kitti-like", 1, 300.0), make_world("kitti-like", 2, 300.0), make_world(
        "kitti-like", 1, 300.0)
    assert np.array_equal(w1.boxes, w1_again.boxes) and np.array_equal(w1.cylinders, w1_again.cylinders)
    assert w1.boxes.shape != w2.boxes.shape or not np.allclose(w1.boxes, w2.boxes)
    pieces1 = [(p.kappa, p.length) for p in w1.road.pieces]
    pieces2 = [(p.kappa, p.length) for p in w2.road.pieces]
    assert pieces1 != pieces2
    a = make_scenario("kitti-like", 2, 1, (64, 192), stops="none", noise=0.0).render(0).left
    b = make_scenario("kitti-like", 2, 2, (64, 192), stops="none", noise=0.0).render(0).left
    assert np.abs(a.astype(int) - b.astype(int)).mean() > 10


def test_stops_hold_the_camera_still():
    sc = make_scenario("kitti-like", frames=80, seed=3, size=(48, 160), stops="2:3.5")
    gt = sc.ground_truth
    t = gt.timestamps_s
    at_rest = (t >= 2.0) & (t < 5.5)
    assert np.all(sc.drive.speed_mps[at_rest] == 0)
    positions = gt.positions[at_rest]
    assert np.abs(positions - positions[0]).max() == 0.0  # no creeping at all
    settled = (t >= 2.45) & (t < 5.5)
    poses = gt.T_world_cam[settled]
    assert np.array_equal(poses, np.repeat(poses[:1], len(poses), axis=0))
    assert set(np.flatnonzero(settled)[1:]) <= set(sc.sequence().info["stationary_frames"])
    # images of a settled stop differ only by sensor noise
    k = int(np.flatnonzero(settled)[3])
    a, b = sc.render(k, with_flow=False), sc.render(k + 1, with_flow=False)
    assert np.abs(a.left_float - b.left_float).mean() < 0.01
    assert np.array_equal(a.depth_m, b.depth_m)
    # moving before and after
    assert sc.drive.speed_mps[t < 1.0].min() > 0.5 and sc.drive.speed_mps[-1] > 0.5


def test_long_drive_turns_both_ways_and_stays_in_a_populated_street():
    sc = make_scenario("kitti-like", frames=800, seed=4, size=(40, 120), stops="auto")
    gt = sc.ground_truth
    assert gt.path_length_m() >= 500.0
    speeds = np.linalg.norm(np.diff(gt.positions, axis=0), axis=1) * 10.0
    assert speeds.max() <= 16.0 and speeds.max() > 9.0
    yaw_rate = []
    for T in gt.relative_motions():
        yaw_rate.append(np.arctan2(T[0, 2], T[2, 2]))  # rotation about the camera's y (down) axis
    yaw_rate = np.array(yaw_rate)
    assert yaw_rate.max() > np.deg2rad(0.2) and yaw_rate.min() < -np.deg2rad(0.2)  # right and left turns
    assert np.ptp(np.cumsum(yaw_rate)) > np.deg2rad(45.0)
    signs = [np.sign(p.kappa) for p in sc.world.road.pieces if p.kappa != 0]
    assert signs[0] == -signs[1]  # the generator's first two bends turn opposite ways
    heights = gt.positions[:, 1]
    assert np.ptp(heights) > 0.5  # the terrain has slopes
    steps = rotation_angle(gt.relative_motions())
    assert np.all(steps < np.deg2rad(6.0))  # no jumps
    from model.synthetic.render import GROUND, SKY

    for k in np.linspace(0, sc.frames - 1, 8).astype(int):
        left = sc.renderer.primitive_ids(sc.drive.T_map_cam[k])[0]
        objects = np.mean((left != SKY) & (left != GROUND))
        assert objects > 0.15, (k, objects)  # facades, cars, trees are in view all along


def test_presets_have_the_right_intrinsics_and_sizes():
    kitti = PRESETS["kitti-like"].calibration
    assert (kitti.width, kitti.height) == (1241, 376)
    assert kitti.fx == pytest.approx(718.856) and kitti.baseline_m == pytest.approx(0.54)
    malaga = PRESETS["malaga-like"].calibration
    assert (malaga.width, malaga.height) == (1024, 768)
    assert malaga.fx == pytest.approx(795.0, abs=1.0) and malaga.baseline_m == pytest.approx(0.12)
    small = preset_calibration("kitti-like", (256, 512))
    assert (small.height, small.width) == (256, 512)
    assert small.fx == pytest.approx(718.856 * 512 / 1241) and small.fy == pytest.approx(718.856 * 256 / 376)
    seq = make_sequence("malaga-like", frames=2, seed=0, size=(60, 80))
    frame = next(iter(seq))
    # rendering in worker processes gives the same frames
    par = list(make_sequence("malaga-like", frames=2, seed=0, size=(60, 80), workers=2))
    assert np.array_equal(par[0].left, frame.left) and par[1].index == 1
    assert frame.left.shape == (60, 80, 3) and frame.left.dtype == np.uint8
    assert seq.calibration.baseline_m == pytest.approx(0.12) and seq.length == 2
    np.testing.assert_allclose(seq.ground_truth.T_world_cam[0], np.eye(4))
    np.testing.assert_allclose(seq.ground_truth.timestamps_s, [0.0, 0.1])
    # the malaga look differs from the kitti look
    k_img = make_sequence("kitti-like", frames=1, seed=0, size=(60, 80))
    assert np.abs(next(iter(k_img)).left.astype(int) - frame.left.astype(int)).mean() > 5


def test_full_size_render_has_the_preset_size():
    sc = make_scenario("kitti-like", frames=1, seed=0, stops="none")
    view = sc.render(0)
    assert view.left.shape == (376, 1241, 3) and view.depth_m.shape == (376, 1241)
    assert view.flow_px is None  # no next frame


def test_lighting_options_change_pixels_but_not_geometry():
    static = make_scenario("kitti-like", 30, 8, (64, 192), stops="none", lighting="static", noise=0.0)
    lit = make_scenario("kitti-like", 30, 8, (64, 192), stops="none", lighting="all", noise=0.0)
    noisy = make_scenario("kitti-like", 30, 8, (64, 192), stops="none", lighting="static", noise=0.02)
    a, b, c = static.render(20), lit.render(20), noisy.render(20)
    assert np.array_equal(a.depth_m, b.depth_m) and np.array_equal(a.depth_m, c.depth_m)
    assert np.abs(a.left_float - b.left_float).mean() > 0.01
    diff = c.left_float - a.left_float
    assert 0.005 < diff.std() < 0.05
    # exposure is global: left and right of one frame share it, so stereo still matches
    assert parse_lighting("exposure+shadows") == parse_lighting("all")
    g = [lit.photometry.at(t).gain for t in np.arange(0, 30, 0.5)]
    assert np.ptp(g) > 0.05


def test_bad_options_raise_input_errors():
    with pytest.raises(InputError, match="stops entry 2"):
        make_scenario("kitti-like", 5, 0, (32, 64), stops="1:2,oops")
    with pytest.raises(InputError, match="overlap"):
        make_scenario("kitti-like", 5, 0, (32, 64), stops=[(1, 5), (2, 1)])
    with pytest.raises(InputError, match="lighting"):
        make_scenario("kitti-like", 5, 0, (32, 64), lighting="disco")
    with pytest.raises(InputError, match="preset"):
        make_scenario("carla", 5, 0, (32, 64))
    with pytest.raises(InputError, match="size"):
        make_scenario("kitti-like", 5, 0, (2, 64))
    with pytest.raises(InputError, match="seed"):
        make_scenario("kitti-like", 5, -3, (32, 64))
    with pytest.raises(InputError, match="frames"):
        make_scenario("kitti-like", 0, 0, (32, 64))


def test_folder_and_mcap_formats_read_back(tmp_path):
    from model.data import open_sequence

    sc = make_scenario("kitti-like", frames=4, seed=6, size=(48, 160))
    view = sc.render(2, with_flow=False)
    folder = write_scenario(sc, tmp_path / "folder", "folder")
    seq = open_sequence(folder)
    frames = list(seq)
    assert len(frames) == 4 and np.array_equal(frames[2].left, view.left)
    assert seq.calibration.baseline_m == pytest.approx(sc.calibration.baseline_m)
    mcap_path = write_scenario(sc, tmp_path / "mcap", "mcap")
    assert mcap_path.suffix == ".mcap"
    seq = open_sequence(mcap_path)
    frames = list(seq)
    assert len(frames) == 4 and np.array_equal(frames[2].right, view.right)
    assert seq.calibration.fx == pytest.approx(sc.calibration.fx)


def test_cli_synth_writes_the_kitti_layout(tmp_path):
    from typer.testing import CliRunner

    from services.cli import build_app

    result = CliRunner().invoke(build_app(), ["synth", "--out", str(tmp_path), "--frames", "3", "--seed", "1",
                                              "--size", "48x160", "--stops", "none", "--flow", "--workers", "1"])
    assert result.exit_code == 0, result.output
    seq_dir = tmp_path / "sequences" / "00"
    assert sorted(p.name for p in (seq_dir / "image_2").iterdir()) == ["000000.png", "000001.png", "000002.png"]
    assert len(list((seq_dir / "flow_2").iterdir())) == 2
    assert cv2.imread(str(seq_dir / "image_3" / "000001.png")).shape == (48, 160, 3)
    bad = CliRunner().invoke(build_app(), ["synth", "--out", str(tmp_path), "--format", "tiff"])
    assert bad.exit_code == 2 and "tiff" in bad.output


def test_cli_synth_brake_sets_how_hard_the_car_slows_for_a_stop(tmp_path):
    from typer.testing import CliRunner

    from services.cli import build_app

    def decelerations(brake: list[str], out: Path) -> np.ndarray:
        """m/s^2 between the frames of a drive that stops at 2 s, from the written poses (10 Hz)."""
        args = ["synth", "--out", str(out), "--frames", "40", "--size", "48x160", "--stops", "2:1", "--workers",
                "1", "--quiet", *brake]
        result = CliRunner().invoke(build_app(), args)
        assert result.exit_code == 0, result.output
        poses = np.loadtxt(out / "poses" / "00.txt").reshape(-1, 3, 4)
        speeds = np.linalg.norm(np.diff(poses[:, :, 3], axis=0), axis=1) / 0.1
        return -np.diff(speeds) / 0.1

    default, gentle = decelerations([], tmp_path / "default"), decelerations(["--brake", "1.0"], tmp_path / "b1")
    assert 2.0 < default.max() <= 2.5 + 0.05
    assert 0.8 < gentle.max() <= 1.0 + 0.05
    for rate in ("0", "-1", "inf", "nan"):
        bad = CliRunner().invoke(build_app(), ["synth", "--out", str(tmp_path / "bad"), "--brake", rate])
        assert bad.exit_code == 2 and "--brake must be a finite rate > 0" in bad.output, (rate, bad.output)


def test_cli_synth_quiet_has_no_progress_bar(tmp_path):
    from typer.testing import CliRunner

    from services.cli import build_app

    args = ["synth", "--frames", "2", "--size", "48x160", "--stops", "none", "--workers", "1"]
    loud = CliRunner().invoke(build_app(), args + ["--out", str(tmp_path / "loud")])
    quiet = CliRunner().invoke(build_app(), args + ["--out", str(tmp_path / "quiet"), "--quiet"])
    assert loud.exit_code == 0 and quiet.exit_code == 0, (loud.output, quiet.output)
    assert "pair" in loud.stderr and "synth kitti-like" in loud.stderr
    assert quiet.stderr == "" and quiet.stdout.startswith("wrote 2 frames")


def test_filtered_patterns_equal_brute_force_box_filtering():
    rng = np.random.default_rng(1)
    x = rng.uniform(-40, 40, 400).astype(np.float32)
    f = rng.uniform(0.002, 1.5, 400).astype(np.float32)
    offsets = np.linspace(-0.5, 0.5, 2001)
    samples = x[:, None] + f[:, None] * offsets[None, :]
    np.testing.assert_allclose(pulse(x, 0.6, 0.2, f), np.mean(np.mod(samples, 0.6) < 0.2, axis=1), atol=2e-3)
    np.testing.assert_allclose(box(x, -3.0, 4.0, f), np.mean((samples >= -3) & (samples < 4), axis=1), atol=2e-3)
    # far away (huge footprint) a pattern averages to its duty cycle
    assert pulse(np.float32(3.3), 0.24, 0.012, np.float32(50.0)) == pytest.approx(0.05, abs=0.01)


def test_fast_paths_agree_with_the_plain_definitions():
    """The renderer's shortcuts give the plain answers: prepared footprints, adjacent bands from cumulative
    coverage, and road coordinates searched only near each piece (for points within the reach)."""
    rng = np.random.default_rng(5)
    x = rng.uniform(-3, 12, 3000).astype(np.float32)
    f = rng.uniform(0.01, 4.0, 3000).astype(np.float32)  # float32 rounding: ~ulp(x) / f
    fp = Footprint(f)
    np.testing.assert_allclose(pulse(x, 0.6, 0.2, fp), pulse(x, 0.6, 0.2, f), atol=1e-5)
    np.testing.assert_allclose(box(x, -1.0, 5.5, fp), box(x, -1.0, 5.5, f), atol=1e-6)
    edges = (-1.0, 5.5, 5.65, 9.0)
    *inside, rest = bands(x, edges, fp)
    for (lo, hi), got in zip(zip(edges[:-1], edges[1:]), inside):
        np.testing.assert_allclose(got, box(x, lo, hi, f), atol=2e-4)
    np.testing.assert_allclose(rest, 1.0 - box(x, edges[0], edges[-1], f), atol=2e-4)
    assert np.all(rest >= 0) and rest.max() == pytest.approx(1.0)
    road = make_world("kitti-like", 3, 400.0).road
    pieces = list(range(len(road.pieces)))
    s_line, _, _, _ = road.sample(2.0)
    px, pz, _ = road.offset_point(np.repeat(s_line, 5), np.tile([-70.0, -20.0, 0.0, 9.0, 45.0], len(s_line)))
    px, pz = px.astype(np.float32) - 100.0, pz.astype(np.float32) - 50.0
    s_all, d_all = road.road_coordinates(px, pz, pieces, margin_m=2.0, origin=(100.0, 50.0))
    s_near, d_near = road.road_coordinates(px, pz, pieces, margin_m=2.0, origin=(100.0, 50.0), reach_m=60.0)
    close = np.abs(d_all) < 60.0
    assert close.mean() > 0.6 and (~close).any()
    np.testing.assert_allclose(d_near[close], d_all[close], atol=1e-3)
    np.testing.assert_allclose(s_near[close], s_all[close], atol=1e-3)
    assert np.all(np.abs(d_near[~close]) >= 60.0)


def test_mip_texture_is_continuous_in_position_and_level_of_detail():
    tex = MipTexture(squash(fourier_noise(np.random.default_rng(2), 256)), period_m=4.0)
    texel = 4.0 / 256
    u = np.random.default_rng(3).uniform(0, 8, 500).astype(np.float32)
    v = np.random.default_rng(4).uniform(0, 8, 500).astype(np.float32)
    for level in (1, 2, 8, 32):  # no seam where the lookup switches mip levels
        below = tex.sample(u, v, np.full(500, texel * level * 0.999, np.float32))
        above = tex.sample(u, v, np.full(500, texel * level * 1.001, np.float32))
        assert np.abs(below - above).max() < 2e-3
    # tiles repeat exactly, and a huge footprint gives the mean
    np.testing.assert_allclose(tex.sample(u + 4.0, v - 8.0, np.full(500, 0.05, np.float32)),
                               tex.sample(u, v, np.full(500, 0.05, np.float32)), atol=1e-4)
    assert np.allclose(tex.sample(u, v, np.full(500, 100.0, np.float32)), tex.mean(), atol=1e-5)
    # detail is removed as the footprint grows
    fine = tex.sample(u, v, np.full(500, texel, np.float32))
    coarse = tex.sample(u, v, np.full(500, texel * 16, np.float32))
    assert coarse.std() < 0.8 * fine.std()
