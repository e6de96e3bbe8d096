"""Stationary-vehicle detection on rendered street images (real images, real KLT)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from model.geometry import euler_to_matrix, make_transform
from model.stationary import (CameraMotion, MotionEvidence, StationaryConfig, StationaryDetector,
                              confirm_motion, evidence_from_displacements, hold_step, is_stationary, median_parallax_px,
                              motion_evidence, scale_intrinsics, settle_lone_moving, settle_slow_step,
                              settle_with_neighbours)
from tests.stereo_scene import StreetRenderer, kitti_like_calibration


@pytest.fixture(scope="module")
def renderer() -> StreetRenderer:
    return StreetRenderer(kitti_like_calibration(620, 188), seed=3)


def _view(renderer: StreetRenderer, z_m: float = 0.0, x_m: float = 0.0, noise: float = 2.0, gain: float = 1.0,
          offset: float = 0.0, seed: int = 0, pitch_deg: float = 0.0) -> np.ndarray:
    """Gray uint8 view from (x, 0, z) looking down +z (tilted by ``pitch_deg`` about the camera's x axis), with
    sensor noise (grey levels) and exposure change."""
    R = euler_to_matrix(np.radians([pitch_deg, 0.0, 0.0]))
    img = renderer.render(make_transform(R, [x_m, 0.0, z_m])) * gain + offset
    img = img + np.random.default_rng(seed).normal(0.0, noise, img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def test_identical_images_are_stationary(renderer):
    img = _view(renderer)
    ev = motion_evidence(img, img.copy())
    assert ev.identical and ev.median_displacement_px == 0.0
    assert is_stationary(ev)


def test_still_camera_with_sensor_noise_is_stationary(renderer):
    ev = motion_evidence(_view(renderer, seed=1), _view(renderer, seed=2))
    assert not ev.identical
    assert ev.n_points >= StationaryConfig().min_points
    assert ev.median_displacement_px < 0.05
    assert is_stationary(ev)


def test_global_exposure_change_is_not_motion(renderer):
    ref = _view(renderer, seed=1)
    for gain, offset in ((1.35, 0.0), (0.7, 10.0), (1.0, -25.0)):
        ev = motion_evidence(ref, _view(renderer, gain=gain, offset=offset, seed=5))
        assert is_stationary(ev), (gain, offset, ev)


def test_walking_pace_is_motion(renderer):
    """0.1 m forward (1 m/s at 10 Hz) and 0.05 m sideways both move the image far above the threshold."""
    ref = _view(renderer, seed=1)
    for z, x in ((0.1, 0.0), (0.0, 0.05)):
        ev = motion_evidence(ref, _view(renderer, z_m=z, x_m=x, seed=2))
        assert ev.median_displacement_px > 3 * StationaryConfig().max_median_displacement_px, (z, x, ev)
        assert not is_stationary(ev)


def test_a_moving_object_does_not_hide_a_stop(renderer):
    """A block covering a fifth of the image moves by 6 px; the median still says stationary."""
    ref = _view(renderer, seed=1)
    cur = _view(renderer, seed=2)
    h, w = ref.shape
    patch = ref[40:140, 100:224].copy()
    ref[40:140, 100:224] = patch
    cur[40:140, 106:230] = patch
    assert is_stationary(motion_evidence(ref, cur))


def test_uniform_image_gives_no_evidence(renderer):
    ev = motion_evidence(_view(renderer), np.zeros((188, 620), np.uint8))
    assert ev.n_points < StationaryConfig().min_points
    assert not is_stationary(ev)


def test_rgb_and_gray_inputs_agree(renderer):
    a, b = _view(renderer, seed=1), _view(renderer, z_m=0.3, seed=2)
    ev_gray = motion_evidence(a, b)
    ev_rgb = motion_evidence(np.repeat(a[:, :, None], 3, 2), np.repeat(b[:, :, None], 3, 2))
    assert ev_rgb.median_displacement_px == pytest.approx(ev_gray.median_displacement_px, rel=1e-6)


def test_detector_stream_stop_and_go(renderer):
    det = StationaryDetector()
    zs = [0.0, 0.5, 1.0, 1.0, 1.0, 1.0, 1.0, 1.5, 2.0]
    results = [det.update(_view(renderer, z_m=z, seed=i)) for i, z in enumerate(zs)]
    assert results == [False, False, False, True, True, True, True, False, False]
    assert det.last_evidence is not None and det.last_evidence.median_displacement_px > 1.0


def test_detector_catches_a_slow_creep(renderer):
    """4 mm per frame is below the per-frame threshold, but the reference is kept, so it adds up and is seen."""
    det = StationaryDetector()
    results = [det.update(_view(renderer, z_m=0.004 * i, seed=i)) for i in range(40)]
    assert results[0] is False
    assert results[1] is True  # 4 mm: too little to tell from noise
    first_moving = results.index(False, 1)
    assert first_moving < 40
    # after the motion was noticed the reference moved on: the next frame is judged against it
    assert det.last_evidence.median_displacement_px >= StationaryConfig().max_median_displacement_px


def test_detector_keeps_reference_across_black_frames(renderer):
    det = StationaryDetector()
    assert det.update(_view(renderer, seed=1)) is False
    assert det.update(np.zeros((188, 620), np.uint8)) is False  # no evidence: not stationary
    assert det.update(_view(renderer, seed=2)) is True  # compared with the first frame, not the black one


def test_detector_duplicate_frame_is_stationary(renderer):
    det = StationaryDetector()
    a = _view(renderer, seed=1)
    det.update(a)
    assert det.update(a.copy()) is True
    assert det.last_evidence.identical


def test_evidence_from_displacements_rescales_to_working_width():
    cfg = StationaryConfig(working_width=640)
    ev = evidence_from_displacements(np.full(50, 0.2), image_width=1280, config=cfg)
    assert ev.median_displacement_px == pytest.approx(0.1)
    assert ev.n_points == 50
    assert is_stationary(ev, cfg)
    assert not is_stationary(evidence_from_displacements(np.full(10, 0.0), 1280, cfg), cfg)  # too few points
    assert not is_stationary(MotionEvidence(float("inf"), 0, False))


def _K(renderer: StreetRenderer) -> np.ndarray:
    return renderer.calibration.K


def test_parallax_of_a_pure_rotation_is_zero_and_of_a_translation_is_not():
    """Exact projections of street-like points (road and two house fronts): a rotation leaves no parallax,
    10 cm forward leaves more than the threshold, and the parallax grows with the translation."""
    rng = np.random.default_rng(0)
    K = np.array([[360.0, 0.0, 310.0], [0.0, 360.0, 94.0], [0.0, 0.0, 1.0]])
    road = np.column_stack([rng.uniform(-4, 6, 100), np.full(100, 1.65), rng.uniform(5, 40, 100)])
    fronts = np.column_stack([rng.choice([-5.0, 7.0], 100), rng.uniform(-4, 1.6, 100), rng.uniform(5, 60, 100)])
    X_ref = np.vstack([road, fronts])

    def project(X):
        x = X @ K.T
        return x[:, :2] / x[:, 2:]

    R = euler_to_matrix(np.radians([0.4, -0.3, 0.2]))
    assert median_parallax_px(project(X_ref), project(X_ref @ R.T), K) < 1e-6
    parallax = [median_parallax_px(project(X_ref), project(X_ref @ R.T - [0.0, 0.0, t]), K) for t in (0.05, 0.1, 0.2)]
    assert parallax[1] > 1.5 * StationaryConfig().max_median_parallax_px
    assert parallax[0] < parallax[1] < parallax[2]


def test_scale_intrinsics_follows_the_resize_convention():
    K = np.array([[700.0, 0.0, 600.0], [0.0, 700.0, 180.0], [0.0, 0.0, 1.0]])
    half = scale_intrinsics(K, (360, 1200), (180, 600))
    assert half[0, 0] == pytest.approx(350.0) and half[1, 1] == pytest.approx(350.0)
    assert half[0, 2] == pytest.approx(299.75) and half[1, 2] == pytest.approx(89.75)


def test_a_camera_that_only_pitches_is_rotating_not_moving(renderer):
    """A stopped car settling on its suspension: 0.3 degrees of pitch moves the image by about two pixels."""
    ref, tilted = _view(renderer, seed=1), _view(renderer, pitch_deg=0.3, seed=2)
    with_K = StationaryDetector(K=_K(renderer))
    with_K.update_motion(ref)
    assert with_K.update_motion(tilted) is CameraMotion.ROTATING
    ev = with_K.last_evidence
    assert ev.median_displacement_px > 1.0 and ev.median_parallax_px < StationaryConfig().max_median_parallax_px
    without_K = StationaryDetector()
    without_K.update(ref)
    assert without_K.update_motion(tilted) is CameraMotion.MOVING  # no intrinsics: no parallax test


def test_forward_and_sideways_motion_with_pitch_is_moving(renderer):
    for z, x, pitch in ((0.05, 0.0, 0.0), (0.1, 0.0, 0.3), (0.0, 0.05, -0.2)):
        det = StationaryDetector(K=_K(renderer))
        det.update_motion(_view(renderer, seed=1))
        assert det.update_motion(_view(renderer, z_m=z, x_m=x, pitch_deg=pitch, seed=2)) is CameraMotion.MOVING, (
            z, x, pitch, det.last_evidence)


def test_rotation_keeps_the_reference_so_a_creep_behind_it_is_still_caught(renderer):
    """Pitching while creeping 4 mm per frame: rotating at first, then the parallax adds up to moving."""
    det = StationaryDetector(K=_K(renderer))
    motions = [det.update_motion(_view(renderer, z_m=0.004 * i, pitch_deg=0.1 * (i % 3), seed=i))
               for i in range(40)]
    assert CameraMotion.ROTATING in motions[1:5]
    assert CameraMotion.MOVING in motions[1:]


def test_hold_step_keeps_what_the_evidence_allows():
    T = make_transform(euler_to_matrix([0.01, 0.02, 0.0]), [0.1, 0.0, 1.2])
    np.testing.assert_array_equal(hold_step(T, CameraMotion.STATIONARY), np.eye(4))
    rotating = hold_step(T, CameraMotion.ROTATING)
    np.testing.assert_array_equal(rotating[:3, :3], T[:3, :3])
    np.testing.assert_array_equal(rotating[:3, 3], 0.0)
    np.testing.assert_array_equal(hold_step(T, CameraMotion.MOVING), T)


def test_a_stationary_verdict_stands_only_where_the_estimators_step_is_short(renderer):
    # A slow last step before a stop: the image test calls it stationary, and the estimator's step overrules it.
    still, creep = _view(renderer, seed=1), _view(renderer, z_m=0.01, seed=2)
    assert is_stationary(motion_evidence(still, creep)), "1 cm forward barely moves the median corner"
    limit = StationaryConfig().max_stationary_step_m
    assert limit == pytest.approx(0.005)
    step = make_transform(np.eye(3), [0.0, 0.0, 0.01])
    short = make_transform(euler_to_matrix([0.001, 0.0, 0.0]), [0.0, 0.0, 0.9 * limit])
    moving, stationary, rotating = CameraMotion.MOVING, CameraMotion.STATIONARY, CameraMotion.ROTATING
    assert confirm_motion(stationary, step, moving) is moving
    assert confirm_motion(stationary, step, None) is moving
    assert confirm_motion(stationary, short, moving) is stationary
    # only right after motion: inside a stop the image verdict stands, whatever the estimator says
    assert confirm_motion(stationary, step, stationary) is stationary
    assert confirm_motion(stationary, step, rotating) is stationary
    # a settling body's pitch reads as translation to a network, so its step cannot overrule ROTATING
    assert confirm_motion(rotating, step, moving) is rotating
    assert confirm_motion(moving, short, stationary) is moving
    assert confirm_motion(stationary, step, None, config=StationaryConfig(max_stationary_step_m=0.05)) is stationary
    assert confirm_motion(stationary, step, moving, identical=True) is stationary  # a duplicated frame
    with pytest.raises(ValueError, match="4,4"):
        confirm_motion(stationary, step[:3], None)


def test_a_creep_to_a_stop_is_checked_while_its_steps_shrink():
    """A car braking gently creeps for several frames the image calls stationary: after a "stationary" the
    estimator's step overruled, the next one is checked too, as long as the step is shorter than that one."""
    moving, stationary = CameraMotion.MOVING, CameraMotion.STATIONARY
    creep = make_transform(np.eye(3), [0.0, 0.0, 0.015])
    assert confirm_motion(stationary, creep, stationary, previous_overruled_m=0.025) is moving
    # the chain ends at the first step under the limit, or at one that does not shrink
    last = make_transform(np.eye(3), [0.0, 0.0, 0.004])
    assert confirm_motion(stationary, last, stationary, previous_overruled_m=0.015) is stationary
    assert confirm_motion(stationary, creep, stationary, previous_overruled_m=0.015) is stationary
    assert confirm_motion(stationary, creep, stationary, previous_overruled_m=None) is stationary
    assert confirm_motion(stationary, creep, stationary, identical=True, previous_overruled_m=0.025) is stationary


def test_pitching_after_standing_still_is_pulling_away(renderer):
    """After two or more stationary frames, a pitch the image reads as rotation alone is the car driving off:
    its first steps are too short to show parallax, so the detector says moving and the estimator keeps the step."""
    pulling_away = _view(renderer, z_m=0.003, pitch_deg=-0.3, seed=9)
    det = StationaryDetector(K=_K(renderer))
    det.update_motion(_view(renderer, seed=1))
    assert [det.update_motion(_view(renderer, seed=s)) for s in (2, 3)] == [CameraMotion.STATIONARY] * 2
    assert det.update_motion(pulling_away) is CameraMotion.MOVING
    assert det.last_evidence.median_parallax_px < StationaryConfig().max_median_parallax_px  # rotation-like
    # after a single stationary frame (a creeping step that settles) the same pitch reads as rotation alone
    det.reset()
    det.update_motion(_view(renderer, seed=1))
    assert det.update_motion(_view(renderer, seed=2)) is CameraMotion.STATIONARY
    assert det.update_motion(pulling_away) is CameraMotion.ROTATING


def test_a_slow_step_into_a_stop_is_moving_and_a_settling_body_is_rotating(renderer):
    """Right after a moving frame, displacement and parallax come from the same tracks: a creeping step of a few
    millimetres (its body still pitching slowly) leaves a good share of its image motion once the best rotation
    is removed, a settling body's pitch almost none, though both stay under the parallax threshold."""
    config = StationaryConfig()

    def after_a_move(current: np.ndarray,
                     config: StationaryConfig = config) -> tuple[CameraMotion, MotionEvidence]:
        det = StationaryDetector(config, K=_K(renderer))
        det.update_motion(_view(renderer, seed=1))
        assert det.update_motion(_view(renderer, z_m=0.3, seed=2)) is CameraMotion.MOVING
        return det.update_motion(current), det.last_evidence

    for z_m, pitch_deg in ((0.008, 0.04), (0.005, 0.03)):
        creep = _view(renderer, z_m=0.3 + z_m, pitch_deg=pitch_deg, seed=3)
        motion, evidence = after_a_move(creep)
        assert evidence.median_parallax_px < config.max_median_parallax_px  # rotation-like by parallax alone
        assert evidence.median_parallax_px >= config.min_translation_share * evidence.median_displacement_px
        assert motion is CameraMotion.MOVING, evidence
        assert after_a_move(creep, replace(config, min_translation_share=np.inf))[0] is CameraMotion.ROTATING
    for pitch_deg in (0.14, 0.05):
        motion, evidence = after_a_move(_view(renderer, z_m=0.3, pitch_deg=pitch_deg, seed=3))
        assert motion is CameraMotion.ROTATING, (pitch_deg, evidence)
    # the rule does not chain: a frame it judged moving does not make the next one eligible
    det = StationaryDetector(config, K=_K(renderer))
    frames = (_view(renderer, seed=1), _view(renderer, z_m=0.3, seed=2),
              _view(renderer, z_m=0.308, pitch_deg=0.04, seed=3))
    assert [det.update_motion(frame) for frame in frames] == [CameraMotion.MOVING] * 3
    assert det.update_motion(_view(renderer, z_m=0.313, pitch_deg=0.07, seed=4)) is CameraMotion.ROTATING
    evidence = det.last_evidence
    assert evidence.median_parallax_px >= config.min_translation_share * evidence.median_displacement_px
    # after a frame judged stationary the parallax may hold translation the held pair lost: the rule waits
    det = StationaryDetector(config, K=_K(renderer))
    frames = (_view(renderer, seed=1), _view(renderer, z_m=0.3, seed=2), _view(renderer, z_m=0.3, seed=3))
    moving, stationary = CameraMotion.MOVING, CameraMotion.STATIONARY
    assert [det.update_motion(frame) for frame in frames] == [moving, moving, stationary]
    assert det.update_motion(_view(renderer, z_m=0.308, pitch_deg=0.04, seed=4)) is CameraMotion.ROTATING
    evidence = det.last_evidence
    assert evidence.median_parallax_px >= config.min_translation_share * evidence.median_displacement_px
    # measured against an older position reference (after a rotation), the two medians are not comparable
    det = StationaryDetector(config, K=_K(renderer))
    for frame in (_view(renderer, seed=1), _view(renderer, z_m=0.3, seed=2)):
        det.update_motion(frame)
    assert det.update_motion(_view(renderer, z_m=0.3, pitch_deg=0.14, seed=3)) is CameraMotion.ROTATING
    assert det.update_motion(_view(renderer, z_m=0.305, pitch_deg=0.1, seed=4)) is CameraMotion.ROTATING
    evidence = det.last_evidence
    assert evidence.median_parallax_px >= config.min_translation_share * evidence.median_displacement_px


def test_a_lone_moving_verdict_is_read_with_its_neighbours():
    moving, stationary, rotating = CameraMotion.MOVING, CameraMotion.STATIONARY, CameraMotion.ROTATING
    # inside a stop (cloud shadows creeping over the scene): held
    assert settle_lone_moving(moving, [stationary, stationary], stationary) is stationary
    assert settle_lone_moving(moving, [moving, stationary, stationary], stationary) is stationary
    # a settling body whose parallax crossed the threshold for one frame: its rotation is kept
    assert settle_lone_moving(moving, [stationary, rotating], rotating) is rotating
    assert settle_lone_moving(moving, [rotating], stationary) is rotating
    # the car pulling away, a car still slowing down (one stationary verdict), and real motion stand
    assert settle_lone_moving(moving, [stationary, stationary], rotating) is moving
    assert settle_lone_moving(moving, [moving, stationary], stationary) is moving
    assert settle_lone_moving(moving, [stationary, stationary], moving) is moving
    assert settle_lone_moving(moving, [rotating], moving) is moving
    # no neighbour to read: the first pair, the last pair
    assert settle_lone_moving(moving, [], stationary) is moving
    assert settle_lone_moving(moving, [stationary, stationary], None) is moving
    # only MOVING verdicts are read
    for verdict in (stationary, rotating):
        assert settle_lone_moving(verdict, [rotating, rotating], moving) is verdict


def test_a_rotating_verdict_between_moves_is_a_slow_step():
    moving, stationary, rotating = CameraMotion.MOVING, CameraMotion.STATIONARY, CameraMotion.ROTATING
    # the car driving on slowly on either side: its step is integrated
    assert settle_slow_step(rotating, moving, [moving, moving]) is moving
    assert settle_slow_step(rotating, moving, [moving, moving, stationary]) is moving
    # settling before a stop, or a one-frame move among rotations (that move is lone): held
    assert settle_slow_step(rotating, moving, [rotating, rotating]) is rotating
    assert settle_slow_step(rotating, moving, [moving, rotating]) is rotating
    assert settle_slow_step(rotating, moving, [moving, stationary]) is rotating
    # pulling away after a rotation, not after a move; too few neighbours to read
    assert settle_slow_step(rotating, rotating, [moving, moving]) is rotating
    assert settle_slow_step(rotating, None, [moving, moving]) is rotating
    assert settle_slow_step(rotating, moving, [moving]) is rotating
    # only ROTATING verdicts are read
    for verdict in (moving, stationary):
        assert settle_slow_step(verdict, moving, [moving, moving]) is verdict


def test_neighbours_apply_both_rules_and_never_chain_them():
    moving, stationary, rotating = CameraMotion.MOVING, CameraMotion.STATIONARY, CameraMotion.ROTATING
    assert settle_with_neighbours(moving, [stationary, stationary], [stationary, moving]) is stationary
    assert settle_with_neighbours(rotating, [stationary, moving], [moving, moving]) is moving
    # a lone move after a rotation becomes a rotation, which the slow-step rule (after a move only) keeps
    assert settle_with_neighbours(moving, [moving, rotating], [stationary, moving]) is rotating
    # no pair after: the verdict stands
    for verdict in CameraMotion:
        assert settle_with_neighbours(verdict, [moving, moving], []) is verdict
