"""Differentiable warps and loss terms on images rendered analytically (a textured plane of known depth)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from model.geometry import se3_inverse
from model.losses import (disparity_regularisation, edge_aware_smoothness, flow_consistency, gated_pose_consistency,
                          left_right_consistency, masked_mean, photometric_error, pose_consistency, ssim)
from model.training.config import LossConfig
from model.training.objective import first_pose_explains_better, image_pyramid, stereo_terms
from model.warping import (backproject, project, resize_flow, rigid_flow, scale_intrinsics, warp_by_disparity,
                           warp_by_flow, warp_by_flow_masked, warp_by_pose)
from tests import plane_scene as ps

CALIB = ps.calibration(160, 96)


def _t(image: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(image).permute(2, 0, 1)[None].float()


def _depth(depth: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(depth)[None, None].float()


K = torch.from_numpy(CALIB.K).float()[None]
T_0_1 = ps.pose(ry=0.03, tz=0.6, tx=0.1)  # frame 1 -> frame 0: forward and a slight turn
I0, D0 = ps.render(np.eye(4), CALIB)
I1, D1 = ps.render(T_0_1, CALIB)


def _pose_error(T_source_target: np.ndarray) -> float:
    synthesised, valid = warp_by_pose(_t(I0), _depth(D1), torch.from_numpy(T_source_target).float()[None], K)
    return float(masked_mean(photometric_error(synthesised, _t(I1)), valid))


def test_ssim_of_an_image_with_itself_is_one():
    image = _t(I0)
    torch.testing.assert_close(ssim(image, image), torch.ones_like(image), atol=1e-5, rtol=0)
    assert float(photometric_error(image, image).max()) < 1e-5
    assert float(ssim(image, _t(I1)).mean()) < 0.9


def test_backproject_then_project_is_the_identity():
    points = backproject(_depth(D0), K)
    pixels, in_front = project(points, K, *D0.shape)
    u, v = np.meshgrid(np.arange(CALIB.width), np.arange(CALIB.height))
    np.testing.assert_allclose(pixels[0, 0].numpy(), u, atol=1e-3)
    np.testing.assert_allclose(pixels[0, 1].numpy(), v, atol=1e-3)
    assert bool(in_front.all())
    torch.testing.assert_close(points[0, 2].reshape(D0.shape), _depth(D0)[0, 0])


def test_pose_warp_with_true_depth_and_pose_reconstructs_the_frame():
    true_error = _pose_error(T_0_1)
    identity_error = float(photometric_error(_t(I0), _t(I1)).mean())
    assert true_error < 2e-3
    assert identity_error > 30 * true_error
    # perturbations of the pose by 0.5 degree or 10 cm are clearly visible
    for perturbation in (ps.pose(ry=np.radians(0.5)), ps.pose(rx=np.radians(0.5)), ps.pose(tx=0.1)):
        assert _pose_error(T_0_1 @ perturbation) > 10 * true_error
    # the wrong direction (T_1_0 instead of T_0_1) is as bad as no motion
    assert _pose_error(se3_inverse(T_0_1)) > 10 * true_error


def test_pose_warp_is_differentiable_towards_the_true_pose():
    from model.geometry_torch import pose_vector_to_matrix

    vector = torch.tensor([[0.0, 0.03, 0.0, 0.1, 0.0, 0.5]], requires_grad=True)  # tz off by 0.1 m
    synthesised, valid = warp_by_pose(_t(I0), _depth(D1), pose_vector_to_matrix(vector), K)
    masked_mean(photometric_error(synthesised, _t(I1)), valid).backward()
    assert vector.grad[0, 5] < 0  # increasing tz (towards the true 0.6 m) lowers the loss


def test_stereo_warp_with_true_disparity_and_left_right_consistency():
    right, _ = ps.render(ps.pose(tx=CALIB.baseline_m), CALIB)
    disparity = torch.from_numpy(CALIB.disparity_from_depth(D0)).float()[None, None]
    left_hat, valid = warp_by_disparity(_t(right), -disparity)
    assert float(masked_mean(photometric_error(left_hat, _t(I0)), valid)) < 2e-3
    wrong, valid_wrong = warp_by_disparity(_t(right), -1.2 * disparity)
    assert float(masked_mean(photometric_error(wrong, _t(I0)), valid_wrong)) > 0.01
    # consistent disparities (a constant map seen from both views) have zero left-right error
    flat = torch.full((1, 1, 40, 60), 0.05)
    assert float(left_right_consistency(flat, flat)) < 1e-7
    assert float(left_right_consistency(flat, 1.5 * flat)) == pytest.approx(2 * 0.025, rel=1e-4)


def test_flow_warp_with_the_true_flow():
    points = backproject(_depth(D1), K)
    T = torch.from_numpy(T_0_1).float()
    pixels, _ = project(T[:3, :3] @ points + T[:3, 3:], K, *D1.shape)
    u, v = np.meshgrid(np.arange(CALIB.width), np.arange(CALIB.height))
    flow_1_to_0 = pixels - torch.from_numpy(np.stack([u, v]))[None].float()  # frame 1 pixel -> frame 0 pixel
    synthesised = warp_by_flow(_t(I0), flow_1_to_0)  # I_1(x) = I_0(x + F_{1->0}(x))
    assert float(photometric_error(synthesised, _t(I1))[..., 4:-4, 4:-4].mean()) < 2e-3
    assert float(photometric_error(warp_by_flow(_t(I0), 0 * flow_1_to_0), _t(I1)).mean()) > 0.03
    half = resize_flow(flow_1_to_0, (48, 80))
    torch.testing.assert_close(half[0, :, 10, 20], flow_1_to_0[0, :, 20:22, 40:42].mean(dim=(1, 2)) / 2,
                               atol=0.05, rtol=0.05)


def test_rigid_flow_of_the_true_depth_and_pose_is_the_optical_flow():
    T_1_0 = torch.from_numpy(se3_inverse(T_0_1)).float()[None]  # frame-0 points into frame 1
    flow_0_to_1, valid = rigid_flow(_depth(D0), T_1_0, K)
    assert flow_0_to_1.shape == (1, 2, *D0.shape) and 0.5 < float(valid.mean()) < 1.0  # some leave the image
    synthesised, _ = warp_by_flow_masked(_t(I1), flow_0_to_1)  # I_0(x) = I_1(x + F_{0->1}(x))
    assert float(masked_mean(photometric_error(synthesised, _t(I0)), valid)) < 2e-3
    assert float(flow_consistency(flow_0_to_1, flow_0_to_1, valid, 6.4)) == 0.0


def test_flow_consistency_pulls_the_pose_from_far_away():
    """Where the photometric pose term has no slope (a pose 0.5 m off), the rigid-flow term still points to
    the truth; at the truth it is zero."""
    from model.geometry_torch import pose_vector_to_matrix, se3_inverse as se3_inverse_torch

    measured, valid = rigid_flow(_depth(D0), torch.from_numpy(se3_inverse(T_0_1)).float()[None], K)
    vector = torch.tensor([[0.0, 0.03, 0.0, 0.1, 0.0, 0.1]], requires_grad=True)  # T_0_1 with tz 0.1, not 0.6
    rigid, valid_rigid = rigid_flow(_depth(D0), se3_inverse_torch(pose_vector_to_matrix(vector)), K)
    term = flow_consistency(rigid, measured, valid_rigid * valid, 6.4)
    term.backward()
    assert float(term.detach()) > 0.1 and vector.grad[0, 5] < 0  # more tz lowers it


def test_rigid_flow_max_px_leaves_long_flows_out_of_the_term():
    """A measured flow read 0.88x short above 3 px (DIS on the malaga-like rig, above 10 px): with
    ``max_px = 3`` only the unbiased short flows count, so the true pose scores ~0 and a shortened one more."""
    from model.geometry_torch import matrix_to_pose_vector
    from model.training.objective import _rigid_flow_term

    T_1_0 = torch.from_numpy(se3_inverse(T_0_1)).float()[None]
    true_flow, _ = rigid_flow(_depth(D0), T_1_0, K)
    long = true_flow.norm(dim=1, keepdim=True) > 3.0
    assert 0.2 < float(long.float().mean()) < 0.9  # both kinds of pixels are there
    measured = torch.where(long, 0.88 * true_flow, true_flow)
    baseline_m = torch.tensor([0.5])
    disp = K[0, 0, 0] * baseline_m / (_depth(D0) * CALIB.width)
    true_pose = matrix_to_pose_vector(torch.from_numpy(T_0_1).float()[None])
    short_pose = true_pose * torch.tensor([1.0, 1.0, 1.0, 0.9, 0.9, 0.9])

    def term(pose, max_px):
        return float(_rigid_flow_term(disp, measured, pose, K, baseline_m, 6.4, LossConfig(rigid_flow_max_px=max_px)))

    assert term(true_pose, 3.0) < 1e-3 < term(short_pose, 3.0)
    assert term(true_pose, None) > 10 * term(true_pose, 3.0)  # all pixels: the long ones' shortfall counts


def test_far_disparity_px_moves_far_pixels_by_the_rotation_alone():
    """``far_disparity_px``: pixels of smaller disparity go to the far field in the pose warps, without a gradient
    to their disparity; the others keep their depth. A forward step then leaves the far pixels in place (no
    rigid flow: the rotation is zero), where at their own depth they would move."""
    from model.geometry_torch import matrix_to_pose_vector
    from model.training.objective import FAR_FIELD_DEPTH_M, _rigid_flow_term, _warp_depth

    baseline_m = torch.tensor([0.5])
    disp_px = K[0, 0, 0] * baseline_m / _depth(D0)
    threshold_px = float(disp_px.median())
    disp = (disp_px / CALIB.width).requires_grad_(True)
    depth = _warp_depth(disp, K[:, 0, 0], baseline_m, threshold_px / CALIB.width)
    far = disp_px < threshold_px
    assert 0.2 < float(far.float().mean()) < 0.8
    assert bool((depth[far] == FAR_FIELD_DEPTH_M).all())
    torch.testing.assert_close(depth[~far], _depth(D0)[~far], rtol=1e-4, atol=0)
    depth.sum().backward()
    assert bool((disp.grad[far] == 0).all()) and bool((disp.grad[~far] != 0).all())

    forward = matrix_to_pose_vector(torch.from_numpy(ps.pose(tz=0.6)).float()[None])
    no_flow = torch.zeros(1, 2, *D0.shape)

    def term(far_disparity_px):
        return float(_rigid_flow_term(disp.detach(), no_flow, forward, K, baseline_m, 6.4,
                                      LossConfig(far_disparity_px=far_disparity_px)))

    assert term(float(disp_px.max()) + 1.0) < 1e-3 < term(None)

    from model.training.objective import _pose_synthesis

    def synthesis_error_of_the_step(far_disparity_px):  # frame 0 from frame 1 with frame 0's depth
        T_1_0 = torch.from_numpy(se3_inverse(T_0_1)).float()[None]
        return float(_pose_synthesis([_t(I1)], [_t(I0)], [disp.detach()], T_1_0, K, baseline_m,
                                     LossConfig(far_disparity_px=far_disparity_px)))

    unwarped = float(photometric_error(_t(I1), _t(I0)).mean())
    assert synthesis_error_of_the_step(None) < 0.5 * unwarped  # the true step with the true depth
    all_far = synthesis_error_of_the_step(float(disp_px.max()) + 1.0)  # the step's rotation alone
    assert all_far > 2 * synthesis_error_of_the_step(None)


def test_in_view_pose_synthesis_does_not_favour_short_translations():
    """Frame 0 from frame 1 with frame 0's true depth (a backward pair of a forward drive): the pixels whose
    point leaves frame 1 are sampled from its border. Averaged in, they pull the translation short at the true
    pose; ``pose_in_view_only`` leaves them out."""
    from model.training.objective import _pose_synthesis

    T_1_0 = torch.from_numpy(se3_inverse(T_0_1)).float()[None]

    def gradient_at_the_true_scale(in_view_only: bool) -> float:
        cfg = LossConfig(pose_in_view_only=in_view_only)
        scale = torch.tensor(1.0, requires_grad=True)
        T = torch.cat([torch.cat([T_1_0[:, :3, :3], T_1_0[:, :3, 3:] * scale], 2), T_1_0[:, 3:]], 1)
        loss = _pose_synthesis([_t(I1)], [_t(I0)], [K[0, 0, 0] * 0.5 / (_depth(D0) * CALIB.width)], T, K,
                               torch.tensor([0.5]), cfg)
        (grad,) = torch.autograd.grad(loss, scale)
        return float(grad)

    all_pixels, in_view = gradient_at_the_true_scale(False), gradient_at_the_true_scale(True)
    assert all_pixels > 0.0  # lowering the scale lowers the loss: short translations favoured
    assert abs(in_view) < 0.5 * all_pixels


def test_smoothness_regularisation_and_pose_consistency_terms():
    image = _t(I0)
    flat = torch.full((1, 1, CALIB.height, CALIB.width), 0.1)
    noisy = flat * (1 + 0.3 * torch.rand_like(flat))
    assert float(edge_aware_smoothness(flat, image)) < 1e-7
    assert float(edge_aware_smoothness(noisy, image)) > 0.05
    # scaling the disparity does not lower the (mean-normalised) smoothness
    assert float(edge_aware_smoothness(0.1 * noisy, image)) == pytest.approx(float(edge_aware_smoothness(noisy, image)),
                                                                              rel=1e-4)
    assert float(disparity_regularisation(flat)) == pytest.approx(0.1)
    a = torch.zeros(2, 3, 6)
    b = torch.zeros(2, 3, 6)
    b[0, 1, 5] = 0.6  # one pose of one window is 0.6 m off
    b[1, :, 0] = 0.01  # every pose of the other window is 0.01 rad off
    assert float(pose_consistency(a, b)) == pytest.approx((0.6 + 0.03) / 2)


def test_gated_pose_consistency_pulls_only_the_pose_that_explains_the_pair_worse():
    tape = torch.tensor([[[0.0, 0.0, 0.0, 0.0, 0.0, 1.0], [0.01, 0.0, 0.0, 0.0, 0.0, 0.8]]], requires_grad=True)
    pair = torch.tensor([[[0.0, 0.0, 0.0, 0.1, 0.0, 0.9], [0.0, 0.0, 0.0, 0.0, 0.0, 1.0]]], requires_grad=True)
    tape_better = torch.tensor([[True, False]])
    gated = gated_pose_consistency(tape, pair, tape_better, "mean")
    assert float(gated.detach()) == pytest.approx(float(pose_consistency(tape, pair, "mean").detach()))
    gated.backward()
    assert float(tape.grad[0, 0].abs().sum()) == 0.0 and float(pair.grad[0, 0].abs().sum()) > 0.0  # TAPE teaches
    assert float(pair.grad[0, 1].abs().sum()) == 0.0 and float(tape.grad[0, 1].abs().sum()) > 0.0  # F2FPE teaches
    with pytest.raises(ValueError, match="tape_better"):
        gated_pose_consistency(tape, pair, torch.tensor([True, False]))


def test_the_pose_that_explains_the_pair_better_is_the_true_one():
    wrong = T_0_1 @ ps.pose(tx=0.1)  # 10 cm sideways
    as_batch = lambda *poses: torch.from_numpy(np.stack(poses)).float()  # noqa: E731
    disp = torch.from_numpy(CALIB.disparity_from_depth(D1) / CALIB.width).float()[None, None].repeat(2, 1, 1, 1)
    better = first_pose_explains_better(_t(I0).repeat(2, 1, 1, 1), _t(I1).repeat(2, 1, 1, 1), disp,
                                        as_batch(T_0_1, wrong), as_batch(wrong, T_0_1), K.repeat(2, 1, 1),
                                        torch.full((2,), CALIB.baseline_m), LossConfig())
    assert better.tolist() == [True, False]


def test_stereo_terms_small_for_true_depth_large_for_wrong_depth():
    right, _ = ps.render(ps.pose(tx=CALIB.baseline_m), CALIB)
    left_t, right_t = _t(I0), _t(right)
    true_disp_left = torch.from_numpy(CALIB.disparity_from_depth(D0) / CALIB.width).float()[None, None]
    _, D_right = ps.render(ps.pose(tx=CALIB.baseline_m), CALIB)
    true_disp_right = torch.from_numpy(CALIB.disparity_from_depth(D_right) / CALIB.width).float()[None, None]
    disp = torch.cat([true_disp_left, true_disp_right], 1)
    pyramid_l, pyramid_r = image_pyramid(left_t, 4), image_pyramid(right_t, 4)
    disps = [torch.nn.functional.avg_pool2d(disp, 2**s) if s else disp for s in range(4)]
    cfg = LossConfig()
    good = stereo_terms(disps, pyramid_l, pyramid_r, cfg)
    bad = stereo_terms([0.7 * d for d in disps], pyramid_l, pyramid_r, cfg)
    assert float(good["stereo"]) < 0.03
    assert float(bad["stereo"]) > 2 * float(good["stereo"])
    assert float(good["left_right"]) < 1e-3


def test_scaled_intrinsics_follow_the_calibration_convention():
    half = scale_intrinsics(K, 0.5)[0].numpy()
    np.testing.assert_allclose(half, CALIB.scaled_to(CALIB.width // 2, CALIB.height // 2).K, rtol=1e-6)


def test_automask_ignores_pixels_the_unwarped_source_explains():
    from model.training.objective import synthesis_error

    moved = torch.roll(_t(I0), shifts=3, dims=3)  # a wrong synthesis of a frame that did not move
    plain, masked = LossConfig(), LossConfig(automask=True)
    assert float(synthesis_error(moved, _t(I0), _t(I0), plain)) > 0.02
    assert float(synthesis_error(moved, _t(I0), _t(I0), masked)) == 0.0  # stationary: nothing to learn from
    # where the camera did move, the synthesis that explains it keeps its pixels
    good, _ = warp_by_pose(_t(I0), _depth(D1), torch.from_numpy(T_0_1).float()[None], K)
    assert float(synthesis_error(good, _t(I1), _t(I0), masked)) == pytest.approx(
        float(synthesis_error(good, _t(I1), _t(I0), plain)), rel=0.5)
