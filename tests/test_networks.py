"""The learned networks: output shapes at two input sizes, pose-vector geometry, gradient flow, FLOP bench."""

from __future__ import annotations

import dataclasses
import json

import cv2
import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from model import geometry
from model import geometry_torch as gt
from model.networks.baseline import Baseline
from model.networks.depth_net import DepthNet, disparity_to_depth
from model.networks.dis_flow import DISFlow
from model.networks.f2fpe import F2FPE, FeatureEncoder, FinalFlowGenerator, PoseEstimator
from model.networks.framework import VOFramework
from model.networks.pwc_net import PWCNet, correlation
from model.networks.resnet import ResNetEncoder
from model.networks.tape import TAPE
from model.synthetic import make_scenario
from model.training.config import DepthNetConfig, IFGConfig, LossConfig, ModelConfig, PoseNetConfig, TAPEConfig, preset
from model.training.data import resize_rgb
from model.training.objective import Batch, framework_losses, hint_pyramid, hinted_or_far
from services.cli import build_app

SIZES = [(64, 160), (96, 224)]
SMALL_PWC = dict(pyramid_widths=(4, 8, 8, 12, 12, 16), estimator_widths=(8, 8, 8), context_widths=(8, 8, 8, 8, 8, 8))
SMALL_FE = (4, 8, 8, 16, 16, 16, 16)


def _images(b: int, h: int, w: int, seed: int = 0) -> torch.Tensor:
    return torch.rand(b, 3, h, w, generator=torch.Generator().manual_seed(seed))


def _K(b: int, h: int, w: int) -> torch.Tensor:
    return torch.tensor([[0.8 * w, 0.0, w / 2], [0.0, 0.8 * w, h / 2], [0.0, 0.0, 1.0]]).expand(b, 3, 3).clone()


def tiny_model_config(h: int = 64, w: int = 160, ifg: str = "dis", **update) -> ModelConfig:
    """A framework small enough to run forward and backward in well under a second."""
    ifg_cfg = (IFGConfig(kind="dis") if ifg == "dis" else
               IFGConfig(kind="pwc", pwc_pyramid_widths=SMALL_PWC["pyramid_widths"],
                         pwc_estimator_widths=SMALL_PWC["estimator_widths"],
                         pwc_context_widths=SMALL_PWC["context_widths"]))
    fields = dict(
        height=h, width=w, ifg=ifg_cfg,
        depth=DepthNetConfig(encoder_depth=18, encoder_width=8, decoder_widths=(4, 8, 16, 32, 64)),
        pose=PoseNetConfig(encoder_widths=SMALL_FE, ffg_widths=(16, 16, 16, 8, 8, 8, 4), pool_grid=(1, 2),
                           fc_hidden=32, intrinsics_channels=True),
        tape_net=TAPEConfig(encoder_depth=18, encoder_width=8, d_model=64, heads=2, d_k=32, d_v=32, d_ff=64),
    )
    return ModelConfig(**{**fields, **update})


# ------------------------------------------------------------------------------------------ geometry (torch)


def test_pose_vector_matches_numpy_geometry_both_ways():
    rng = np.random.default_rng(0)
    vectors = np.concatenate([rng.uniform(-0.6, 0.6, (20, 3)), rng.uniform(-3, 3, (20, 3))], axis=1)
    T_np = geometry.pose_vector_to_matrix(vectors)
    T_t = gt.pose_vector_to_matrix(torch.from_numpy(vectors))
    np.testing.assert_allclose(T_t.numpy(), T_np, atol=1e-12)
    np.testing.assert_allclose(gt.matrix_to_pose_vector(T_t).numpy(), vectors, atol=1e-10)
    np.testing.assert_allclose(gt.se3_inverse(T_t).numpy(), geometry.se3_inverse(T_np), atol=1e-12)
    np.testing.assert_allclose(gt.se3_compose(T_t[:-1], T_t[1:]).numpy(), T_np[:-1] @ T_np[1:], atol=1e-12)
    np.testing.assert_allclose(gt.rotation_angle(T_t[:, :3, :3]).numpy(),
                               geometry.rotation_angle(T_np[:, :3, :3]), atol=1e-6)


def test_rotation_angle_reads_small_angles_exactly():
    """0.01 deg per frame is the size of the rotation errors that matter; an arccos of a clamped cosine read
    every angle below 0.026 deg as 0.026 deg."""
    angles = torch.tensor([0.0, 1e-6, 1.7e-4, 0.3, 3.0], dtype=torch.float64)
    R = gt.euler_to_matrix(torch.stack([torch.zeros_like(angles), angles, torch.zeros_like(angles)], -1))
    np.testing.assert_allclose(gt.rotation_angle(R).numpy(), angles.numpy(), rtol=1e-9, atol=1e-15)


def test_pose_vector_to_matrix_is_differentiable():
    vector = torch.tensor([[0.1, -0.2, 0.05, 0.3, -0.1, 1.0]], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(gt.pose_vector_to_matrix, (vector,))


# ------------------------------------------------------------------------------------------ shapes


@pytest.mark.parametrize("depth,channels", [(18, [8, 8, 16, 32, 64]), (50, [8, 32, 64, 128, 256])])
@pytest.mark.parametrize("h,w", SIZES)
def test_resnet_encoder_pyramid(depth, channels, h, w):
    enc = ResNetEncoder(depth, in_channels=4, base_width=8)
    feats = enc(torch.rand(2, 4, h, w))
    assert enc.channels == channels
    assert [tuple(f.shape) for f in feats] == [(2, c, -(-h // 2**(i + 1)), -(-w // 2**(i + 1)))
                                               for i, c in enumerate(channels)]


@pytest.mark.parametrize("h,w", SIZES)
def test_depth_net_four_scales_in_range(h, w):
    net = DepthNet(encoder_depth=18, encoder_width=8, decoder_widths=(4, 8, 16, 32, 64))
    disps = net(_images(2, h, w))
    assert [tuple(d.shape) for d in disps] == [(2, 2, h // 2**s, w // 2**s) for s in range(4)]
    for d in disps:
        assert float(d.detach().min()) >= net.min_disp and float(d.detach().max()) <= net.max_disp
    depth = disparity_to_depth(disps[0][:, :1], torch.full((2,), 0.8 * w), torch.full((2,), 0.5), w)
    expected = 0.8 * w * 0.5 / (disps[0][:, :1] * w)
    torch.testing.assert_close(depth, expected)


@pytest.mark.parametrize("h,w", SIZES)
def test_pwc_net_flow_at_input_size(h, w):
    net = PWCNet(**SMALL_PWC)
    flow = net(_images(2, h, w, 0), _images(2, h, w, 1))
    assert flow.shape == (2, 2, h, w)
    assert torch.isfinite(flow).all()


def test_correlation_peaks_at_the_true_shift():
    f1 = torch.randn(1, 8, 16, 20)
    f2 = torch.roll(f1, shifts=(1, -2), dims=(2, 3))  # f2(x + d) = f1(x) for d = (dy=1, dx=-2)
    cost = correlation(f1, f2, 4)
    assert cost.shape == (1, 81, 16, 20)
    best = cost[0, :, 5:-5, 5:-5].mean(dim=(1, 2)).argmax().item()
    assert divmod(best, 9) == (1 + 4, -2 + 4)


@pytest.mark.parametrize("upsample", [1, 2])
@pytest.mark.parametrize("h,w", SIZES)
def test_dis_flow_recovers_a_shift_without_gradient(h, w, upsample):
    base = _images(1, h + 8, w + 8)
    base = torch.nn.functional.avg_pool2d(base, 3, 1, 1)  # smoother texture tracks better
    img0, img1 = base[..., 4:4 + h, 4:4 + w], base[..., 4:4 + h, 2:2 + w]  # content moves 2 px right
    flow = DISFlow("medium", upsample)(img0, img1)  # in input pixels whatever the upsampling
    assert flow.shape == (1, 2, h, w) and not flow.requires_grad
    inner = flow[:, :, 8:-8, 8:-8]
    assert abs(float(inner[:, 0].median()) - 2.0) < 0.3 and abs(float(inner[:, 1].median())) < 0.3


def test_dis_upsampling_halves_the_flow_error_on_a_fast_rendered_road():
    """The cpu preset's IFG setting: on a real rendered pair at 1.1 m/frame, shrunk 192x640 -> 96x320 as the
    trainer does, DIS on 2x upsampled images has under 0.75x the median end-point error of plain DIS."""
    scenario = make_scenario("kitti-like", 60, 7, size=(192, 640), stops="none")
    view, nxt = scenario.render(40, with_flow=True), scenario.render(41, with_flow=False)
    step = np.linalg.inv(scenario.ground_truth.T_world_cam[40]) @ scenario.ground_truth.T_world_cam[41]
    assert np.linalg.norm(step[:3, 3]) > 0.9  # a fast frame: the case DIS at this size gets wrong
    true_flow = cv2.resize(view.flow_px, (320, 96), interpolation=cv2.INTER_AREA) / 2.0
    valid = cv2.resize(view.flow_valid.astype(np.float32), (320, 96), interpolation=cv2.INTER_AREA) == 1.0

    def as_tensor(rgb):
        return torch.from_numpy(resize_rgb(rgb, 320, 96)).permute(2, 0, 1)[None].float() / 255.0

    median_epe = {}
    for upsample in (1, 2):
        flow = DISFlow("medium", upsample)(as_tensor(view.left), as_tensor(nxt.left))[0].permute(1, 2, 0).numpy()
        median_epe[upsample] = float(np.median(np.linalg.norm(flow - true_flow, axis=2)[valid]))
    assert median_epe[2] < 0.75 * median_epe[1] and median_epe[2] < 0.5, median_epe


def test_a_residual_dis_pass_reads_the_fast_road_closer_to_its_length():
    """``passes=2`` (the second pass on the image warped by the first flow): on a real rendered pair at over
    1 m/frame, at 96x320 as the trainer feeds it, the flow on fast pixels (over 4 px) is read closer to its
    true length and its median end-point error falls below 0.95x that of one pass."""
    scenario = make_scenario("kitti-like", 60, 7, size=(192, 640), stops="none")
    view, nxt = scenario.render(40, with_flow=True), scenario.render(41, with_flow=False)
    true_flow = cv2.resize(view.flow_px, (320, 96), interpolation=cv2.INTER_AREA) / 2.0
    valid = cv2.resize(view.flow_valid.astype(np.float32), (320, 96), interpolation=cv2.INTER_AREA) == 1.0
    true_len = np.linalg.norm(true_flow, axis=2)
    fast = valid & (true_len > 4.0)
    assert fast.sum() > 500

    def as_tensor(rgb):
        return torch.from_numpy(resize_rgb(rgb, 320, 96)).permute(2, 0, 1)[None].float() / 255.0

    median_epe, length_ratio = {}, {}
    for passes in (1, 2):
        flow = DISFlow("medium", 2, passes)(as_tensor(view.left), as_tensor(nxt.left))[0].permute(1, 2, 0).numpy()
        median_epe[passes] = float(np.median(np.linalg.norm(flow - true_flow, axis=2)[fast]))
        length_ratio[passes] = float(np.median(np.linalg.norm(flow, axis=2)[fast] / true_len[fast]))
    assert median_epe[2] < 0.95 * median_epe[1], median_epe  # measured 0.37 against 0.41 px
    assert abs(1.0 - length_ratio[2]) < 0.8 * abs(1.0 - length_ratio[1]), length_ratio  # 0.991 against 0.985


def test_dis_rejects_a_bad_upsampling_factor_or_pass_count():
    with pytest.raises(ValueError, match="upsample"):
        DISFlow("fast", 0)
    with pytest.raises(ValueError, match="passes"):
        DISFlow("fast", 1, 0)


@pytest.mark.parametrize("h,w", SIZES)
def test_f2fpe_parts_shapes(h, w):
    enc = FeatureEncoder(4, SMALL_FE)
    feats = enc(torch.rand(2, 4, h, w))
    assert len(feats) == 7 and feats[-1].shape[:2] == (2, 16)
    ffg = FinalFlowGenerator(SMALL_FE)
    flows = ffg(feats, (h, w), initial_flow=torch.ones(2, 2, h, w))
    assert [tuple(f.shape) for f in flows] == [(2, 2, h // 2**s, w // 2**s) for s in range(4)]
    # freshly initialised heads predict no residual: the final flow starts at the initial flow (rescaled)
    torch.testing.assert_close(flows[2], torch.full_like(flows[2], 0.25))
    pose = PoseEstimator(16, (1, 2), 32)(feats[-1])
    assert pose.shape == (2, 6)


@pytest.mark.parametrize("ifg", ["dis", "pwc"])
@pytest.mark.parametrize("h,w", SIZES)
def test_f2fpe_and_baseline_outputs(ifg, h, w):
    ifg_net = DISFlow() if ifg == "dis" else PWCNet(**SMALL_PWC)
    img0, img1, K = _images(3, h, w, 0), _images(3, h, w, 1), _K(3, h, w)
    out = F2FPE(ifg_net, SMALL_FE, intrinsics_channels=True, pool_grid=(1, 2), fc_hidden=32)(img0, img1, K)
    assert out.pose.shape == (3, 6)
    assert out.initial_flow.shape == (3, 2, h, w)
    assert [tuple(f.shape) for f in out.flows] == [(3, 2, h // 2**s, w // 2**s) for s in range(4)]
    pose_only = F2FPE(ifg_net, SMALL_FE, use_ffg=False, pool_grid=(1, 2), fc_hidden=32)(img0, img1, need_flow=False)
    assert pose_only.flows is None and pose_only.pose.shape == (3, 6)
    base = Baseline(SMALL_FE, use_ffg=True, pool_grid=(1, 2), fc_hidden=32)(img0, img1)
    assert base.pose.shape == (3, 6) and base.initial_flow is None and len(base.flows) == 4


@pytest.mark.parametrize("h,w", SIZES)
def test_tape_one_pose_per_df_group(h, w):
    net = TAPE(encoder_depth=18, encoder_width=8, d_model=64, heads=2, d_k=32, d_v=32, d_ff=64).eval()
    groups = torch.rand(2, 3, 4, h, w)
    poses = net(groups)
    assert poses.shape == (2, 3, 6)
    # attention mixes the window: changing one group changes the other groups' poses too
    net.out.weight.data.normal_(std=0.1)
    before = net(groups)
    groups[:, 2] = torch.rand(2, 4, h, w)
    after = net(groups)
    assert not torch.allclose(before[:, 0], after[:, 0])
    with pytest.raises(ValueError, match="heads\\*d_v"):
        TAPE(encoder_depth=18, d_model=64, heads=2, d_k=32, d_v=16)


def test_tape_coordinate_channels_read_k_and_the_pool_grid_keeps_cells_apart():
    groups = torch.rand(2, 3, 4, 64, 160)
    K = torch.tensor([[80.0, 0.0, 80.0], [0.0, 80.0, 32.0], [0.0, 0.0, 1.0]]).repeat(2, 1, 1)
    moved = K.clone()
    moved[:, 0, 2] = 40.0  # the principal point a quarter of the width to the left
    sizes = dict(encoder_depth=18, encoder_width=8, d_model=64, heads=2, d_k=32, d_v=32, d_ff=64)
    torch.manual_seed(0)
    paper = TAPE(**sizes).eval()
    paper.out.weight.data.normal_(std=0.1)
    torch.testing.assert_close(paper(groups, K), paper(groups, moved))  # the paper's TAPE never reads K
    torch.manual_seed(0)
    located = TAPE(**sizes, coordinate_channels=True, pool_grid=(1, 3)).eval()
    located.out.weight.data.normal_(std=0.1)
    assert located(groups, K).shape == (2, 3, 6)
    assert not torch.allclose(located(groups, K), located(groups, moved))
    # three cells of the last feature map reach the projection to d_model, not their mean
    assert located.embed.in_features == 3 * located.encoder.channels[-1]
    with pytest.raises(ValueError, match="K \\(B,3,3\\)"):
        located(groups)
    with pytest.raises(ValueError, match="K \\(B,3,3\\)"):
        located(groups, K[:1])
    with pytest.raises(ValueError, match="pool grid"):
        TAPE(**sizes, pool_grid=(0, 3))


def test_a_refining_tape_starts_from_the_pair_poses_and_reads_them():
    groups = torch.rand(2, 3, 4, 64, 96)
    pair_poses = torch.tensor([0.01, -0.02, 0.005, 0.1, -0.05, 1.2]).repeat(2, 3, 1)
    sizes = dict(encoder_depth=18, encoder_width=8, d_model=64, heads=2, d_k=32, d_v=32, d_ff=64)
    torch.manual_seed(0)
    refining = TAPE(**sizes, refines_pair_poses=True).eval()
    # at initialisation TAPE's poses are the poses it refines
    torch.testing.assert_close(refining(groups, pair_poses=pair_poses), pair_poses)
    refining.out.weight.data.normal_(std=0.1)
    correction = refining(groups, pair_poses=pair_poses) - pair_poses
    other = pair_poses.clone()
    other[..., 5] = 0.3
    # the correction depends on the poses read, not only on the DF-Groups
    assert not torch.allclose(correction, refining(groups, pair_poses=other) - other)
    with pytest.raises(ValueError, match="refines the pair network's poses"):
        refining(groups)
    with pytest.raises(ValueError, match="refines the pair network's poses"):
        refining(groups, pair_poses=pair_poses[:, :2])
    with pytest.raises(ValueError, match="does not read the pair network's poses"):
        TAPE(**sizes)(groups, pair_poses=pair_poses)


def test_a_refining_tape_trains_from_the_pair_poses_without_training_the_pair_network():
    tape_net = TAPEConfig(encoder_depth=18, encoder_width=8, d_model=64, heads=2, d_k=32, d_v=32, d_ff=64,
                          refines_pair_poses=True)
    cfg = tiny_model_config(tape=True, tape_net=tape_net)
    batch = _window_batch(cfg)
    # L_pc off and TAPE's inputs detached: then no TAPE term may reach the pair network
    loss = preset("cpu").loss.model_copy(update={"pose_consistency": 0.0, "pose_consistency_gated": True,
                                                 "tape_detach_inputs": True})
    torch.manual_seed(0)
    net = VOFramework(cfg).train()
    out = framework_losses(net, batch, loss, "full")
    out.total.backward()
    # the correction (zero at first) learns from TAPE's synthesis
    assert out.terms["tape_pose"] > 0.0 and net.tape.out.weight.grad.abs().sum() > 0
    with_tape = [p.grad.clone() for p in net.pose_net.parameters() if p.grad is not None]
    net.zero_grad()
    net.tape = None
    framework_losses(net, batch, loss, "full").total.backward()
    without_tape = [p.grad for p in net.pose_net.parameters() if p.grad is not None]
    assert len(with_tape) == len(without_tape) > 0
    for a, b in zip(with_tape, without_tape):
        torch.testing.assert_close(a, b)


def test_the_objective_gives_a_located_tape_its_windows_k():
    cfg = tiny_model_config(tape=True, tape_net=TAPEConfig(encoder_depth=18, encoder_width=8, d_model=64, heads=2,
                                                           d_k=32, d_v=32, d_ff=64, coordinate_channels=True,
                                                           pool_grid=(1, 3)))
    batch = _window_batch(cfg)
    torch.manual_seed(0)
    net = VOFramework(cfg).train()
    assert net.tape.coordinate_channels and net.tape.pool_grid == (1, 3)
    out = framework_losses(net, batch, preset("cpu").loss.model_copy(update={"pose_consistency": 0.1}), "full")
    out.total.backward()
    assert torch.isfinite(out.total) and out.terms["pose_consistency"] > 0.0
    first_conv = next(p for name, p in net.tape.named_parameters() if name.startswith("encoder."))
    assert first_conv.shape[1] == 6 and first_conv.grad is not None and first_conv.grad[:, 4:].abs().sum() > 0


def test_paper_preset_matches_the_paper_sizes():
    cfg = preset("paper")
    assert (cfg.model.height, cfg.model.width) == (256, 512)
    assert (cfg.data.window, cfg.data.batch_size, cfg.optim.lr, cfg.optim.betas) == (3, 4, 2e-4, (0.9, 0.999))
    t = cfg.model.tape_net
    assert (t.encoder_depth, t.d_model, t.heads, t.d_k, t.d_v, t.dropout) == (50, 512, 2, 256, 256, 0.1)
    assert cfg.model.ifg.kind == "pwc" and cfg.model.ifg.search_range == 4
    net = VOFramework(cfg.model, parts=("pose",))
    assert len(net.pose_net.encoder.layers) == 7 and len(net.pose_net.ffg.deconvs) == 7
    counts = net.parameter_counts()
    assert 8e6 < counts["ifg"] < 1.1e7  # PWC-Net is ~9 M parameters


# ------------------------------------------------------------------------------------------ gradients


def _window_batch(cfg: ModelConfig) -> Batch:
    """One random window of 3 frames at ``cfg``'s input size."""
    b, n, h, w = 1, 3, cfg.height, cfg.width
    return Batch(torch.rand(b, n, 3, h, w), torch.rand(b, n, 3, h, w), _K(b, h, w), torch.full((b,), 0.5))


def _parameter_gradients(net: VOFramework, batch: Batch, loss_cfg, stage: str = "full") -> dict[str, torch.Tensor]:
    """The gradient of each of ``net``'s parameters that gets one from ``stage``'s losses on ``batch``."""
    net.zero_grad(set_to_none=True)
    framework_losses(net, batch, loss_cfg, stage).total.backward()
    return {name: p.grad.clone() for name, p in net.named_parameters() if p.grad is not None}


@pytest.mark.parametrize("ifg,ablation", [("dis", "f2fpe"), ("pwc", "f2fpe"), ("dis", "baseline+ffg")])
def test_gradients_reach_every_learnable_parameter(ifg, ablation):
    torch.manual_seed(0)
    cfg = tiny_model_config(ifg=ifg, ablation=ablation)
    net = VOFramework(cfg).train()
    batch = _window_batch(cfg)
    optimizer = torch.optim.SGD(net.parameters(), lr=1e-3)
    for _ in range(2):  # after one step: the residual blocks' zero-initialised last BN scales are no longer 0
        optimizer.zero_grad()
        framework_losses(net, batch, preset("cpu").loss, "full").total.backward()
        optimizer.step()
    learnable = {name: p for name, p in net.named_parameters() if p.requires_grad}
    assert learnable
    dead = [name for name, p in learnable.items() if p.grad is None or float(p.grad.abs().sum()) == 0.0]
    assert dead == []
    if ifg == "pwc":
        assert any(name.startswith("pose_net.ifg.") for name in learnable)


def test_rigid_flow_term_trains_the_pose_and_leaves_the_depth_net_alone():
    cfg = tiny_model_config(tape=False)
    batch = _window_batch(cfg)
    grads = {}
    for weight in (0.0, 1.0):
        torch.manual_seed(0)
        net = VOFramework(cfg).train()
        loss_cfg = preset("cpu").loss.model_copy(update={"rigid_flow": weight})
        out = framework_losses(net, batch, loss_cfg, "full")
        out.total.backward()
        assert ("rigid_flow" in out.terms) == (weight > 0) and out.terms.get("rigid_flow", 1.0) > 0.0
        grads[weight] = {name: p.grad.clone() for name, p in net.named_parameters() if p.grad is not None}
    for name, grad in grads[0.0].items():
        if name.startswith("depth_net."):
            torch.testing.assert_close(grads[1.0][name], grad)
    pose_head = "pose_net.pose_estimator.translation.4.weight"
    assert not torch.allclose(grads[1.0][pose_head], grads[0.0][pose_head])


def test_rigid_flow_tape_adds_the_term_for_tapes_poses():
    cfg = tiny_model_config(tape=True)
    batch = _window_batch(cfg)
    grads, terms = {}, {}
    for on in (False, True):
        torch.manual_seed(0)
        net = VOFramework(cfg).train()
        loss_cfg = preset("cpu").loss.model_copy(update={"rigid_flow": 1.0, "rigid_flow_tape": on})
        out = framework_losses(net, batch, loss_cfg, "full")
        out.total.backward()
        terms[on] = out.terms
        grads[on] = {name: p.grad.clone() for name, p in net.named_parameters() if p.grad is not None}
    assert "tape_rigid_flow" not in terms[False] and terms[True]["tape_rigid_flow"] > 0.0
    assert terms[True]["rigid_flow"] == terms[False]["rigid_flow"]  # F2FPE's own term is unchanged
    tape_head = [name for name in grads[True] if name.startswith("tape.")][-1]
    assert not torch.allclose(grads[True][tape_head], grads[False][tape_head])


def test_tape_detach_inputs_keeps_tapes_terms_out_of_the_depth_net_and_the_ffg():
    cfg = tiny_model_config(tape=True)
    batch = _window_batch(cfg)
    torch.manual_seed(0)
    net = VOFramework(cfg).train()

    loss_cfg = preset("cpu").loss
    detached = _parameter_gradients(net, batch, loss_cfg.model_copy(update={"tape_detach_inputs": True}))
    joint = _parameter_gradients(net, batch, loss_cfg)
    tape = net.tape
    net.tape = None  # the same weights without TAPE's terms
    without_tape = _parameter_gradients(net, batch, loss_cfg)
    net.tape = tape
    shared = [name for name in without_tape if name.startswith(("depth_net.", "pose_net.ffg."))]
    assert shared
    for name in shared:
        torch.testing.assert_close(detached[name], without_tape[name])
    assert any(not torch.allclose(joint[name], without_tape[name]) for name in shared)
    assert any(name.startswith("tape.") for name in detached)  # TAPE itself still learns


def test_gated_pose_consistency_keeps_the_value_and_changes_who_learns_from_it():
    cfg = tiny_model_config(tape=True)
    batch = _window_batch(cfg)
    torch.manual_seed(0)
    net = VOFramework(cfg).train()
    loss_cfg = preset("cpu").loss.model_copy(update={"pose_consistency": 10.0})
    gated_cfg = loss_cfg.model_copy(update={"pose_consistency_gated": True})

    def terms_and_gradients(c):  # the same dropout masks for both
        torch.manual_seed(1)
        net.zero_grad(set_to_none=True)
        out = framework_losses(net, batch, c, "full")
        out.total.backward()
        return out.terms, {name: p.grad.clone() for name, p in net.named_parameters() if p.grad is not None}

    (mutual, mutual_grads), (gated, gated_grads) = terms_and_gradients(loss_cfg), terms_and_gradients(gated_cfg)
    assert gated["pose_consistency"] == pytest.approx(mutual["pose_consistency"])
    assert gated["total"] == pytest.approx(mutual["total"])
    assert 0.0 <= gated["tape_teaches_share"] <= 1.0 and "tape_teaches_share" not in mutual
    changed = [name for name in gated_grads if not torch.allclose(gated_grads[name], mutual_grads[name])]
    # F2FPE's pose path loses its pull where TAPE is not the teacher, TAPE its pull where it is
    share = gated["tape_teaches_share"]
    assert (share < 1.0) == any(name.startswith("pose_net.pose_estimator.") for name in changed)
    assert (share > 0.0) == any(name.startswith("tape.") for name in changed)


def test_depth_stage_trains_only_the_depth_net():
    cfg = tiny_model_config()
    net = VOFramework(cfg).train()
    batch = _window_batch(cfg)
    framework_losses(net, batch, preset("cpu").loss, "depth").total.backward()
    with_grad = {name.split(".")[0] for name, p in net.named_parameters() if p.grad is not None}
    assert with_grad == {"depth_net"}


# ------------------------------------------------------------------------------------------ bench


def test_bench_model_cli_reports_flops_and_rates(tmp_path):
    out = tmp_path / "bench.json"
    result = CliRunner().invoke(build_app(), ["bench", "model", "--json", str(out), "--presets", "cpu",
                                              "--seconds", "0", "--pose-batch", "2"])
    assert result.exit_code == 0, result.output
    report = json.loads(out.read_text())
    assert report["machine_gemm_gflops"] > 0
    cpu = report["presets"]["cpu"]
    assert set(cpu["params"]) == {"depth_net", "pose_net", "ifg", "tape"} and cpu["params"]["ifg"] == 0
    assert cpu["pose_gflop_per_pair"] > 0 and cpu["pose_pairs_per_s"] > 0
    assert cpu["achieved_gflops"] == pytest.approx(cpu["pose_gflop_per_pair"] * cpu["pose_pairs_per_s"])
    assert cpu["train_forward_gflop_per_window"] > 10 * cpu["pose_gflop_per_pair"]
    assert cpu["train_forward_windows_per_s"] > 0
    bad = CliRunner().invoke(build_app(), ["bench", "model", "--json", str(out), "--presets", "nope"])
    assert bad.exit_code == 2


def test_pose_depth_detached_leaves_depth_net_to_the_stereo_terms():
    cfg = tiny_model_config(tape=False)
    batch = _window_batch(cfg)
    torch.manual_seed(0)
    net = VOFramework(cfg).train()

    loss_cfg = preset("cpu").loss
    stereo_only = _parameter_gradients(net, batch, loss_cfg, "depth")
    detached = _parameter_gradients(net, batch, loss_cfg.model_copy(update={"pose_depth_detached": True}))
    joint = _parameter_gradients(net, batch, loss_cfg)
    depth_params = [name for name in stereo_only if name.startswith("depth_net.")]
    assert depth_params
    for name in depth_params:
        torch.testing.assert_close(detached[name], stereo_only[name])
    assert any(not torch.allclose(joint[name], stereo_only[name]) for name in depth_params)
    pose_head = "pose_net.pose_estimator.translation.4.weight"
    torch.testing.assert_close(detached[pose_head], joint[pose_head])  # the pose learns as before


def _net_and_hinted_batches() -> tuple[VOFramework, Batch, Batch, Batch]:
    """A tiny no-TAPE framework (seed 0) and one window batch three ways: without hints, with a 4 px hint at
    every pixel of both views, and with hints that are all NaN (none)."""
    cfg = tiny_model_config(tape=False)
    batch = _window_batch(cfg)
    everywhere = dataclasses.replace(batch, hints=torch.full((1, 3, 2, cfg.height, cfg.width), 4.0 / cfg.width))
    nowhere = dataclasses.replace(batch, hints=torch.full_like(everywhere.hints, float("nan")))
    torch.manual_seed(0)
    return VOFramework(cfg).train(), batch, everywhere, nowhere


def test_pose_depth_from_hints_reads_the_hints_where_they_exist():
    """With a hint at every pixel the pose syntheses read no DepthNet depth (DepthNet's gradient is the stereo
    terms' alone) and the pose term changes; with no hint anywhere everything is as without the option."""
    net, batch, everywhere, nowhere = _net_and_hinted_batches()
    loss_cfg = preset("cpu").loss
    from_hints = loss_cfg.model_copy(update={"pose_depth_from_hints": True})
    stereo_only = _parameter_gradients(net, batch, loss_cfg, "depth")
    hinted = _parameter_gradients(net, everywhere, from_hints)
    depth_params = [name for name in stereo_only if name.startswith("depth_net.")]
    for name in depth_params:
        torch.testing.assert_close(hinted[name], stereo_only[name])
    torch.manual_seed(1)
    plain_terms = framework_losses(net, batch, loss_cfg, "full").terms
    torch.manual_seed(1)
    assert framework_losses(net, nowhere, from_hints, "full").terms == plain_terms
    torch.manual_seed(1)
    assert framework_losses(net, everywhere, from_hints, "full").terms["pose"] != plain_terms["pose"]
    with pytest.raises(ValueError, match="no stereo hints"):
        framework_losses(net, batch, from_hints, "full")


def test_pose_hinted_pixels_only_leaves_out_the_unhinted_pixels_short_of_the_far_field():
    """With a hint everywhere the option changes nothing; with none, the pose and rigid-flow terms are taken
    over the far field alone; the option needs the hints' depth."""
    net, batch, everywhere, nowhere = _net_and_hinted_batches()
    from_hints = preset("cpu").loss.model_copy(update={"pose_depth_from_hints": True})
    hinted_only = from_hints.model_copy(update={"pose_hinted_pixels_only": True})
    runs = {}
    for name, data, loss_cfg in (("hints", everywhere, from_hints), ("hinted only", everywhere, hinted_only),
                                 ("no hints", nowhere, from_hints), ("no hints, hinted only", nowhere, hinted_only)):
        torch.manual_seed(1)
        runs[name] = framework_losses(net, data, loss_cfg, "full").terms
    assert runs["hinted only"] == runs["hints"]
    for term in ("pose", "rigid_flow"):
        assert runs["no hints, hinted only"][term] != runs["no hints"][term]
    with pytest.raises(ValueError, match="needs loss.pose_depth_from_hints"):
        LossConfig(pose_hinted_pixels_only=True)


def testhinted_or_far_keeps_hinted_pixels_and_the_far_field():
    disp = torch.tensor([[[[0.5, 3.0, 3.0, 0.5]]]]) / 320
    hint = torch.tensor([[[[float("nan"), float("nan"), 3.1, 0.6]]]]) / 320
    assert hinted_or_far(disp, hint, 1.5 / 320).tolist() == [[[[True, False, True, True]]]]
    assert hinted_or_far(disp, hint, None).tolist() == [[[[False, False, True, True]]]]


def test_the_hint_pyramid_keeps_a_coarse_pixel_only_where_all_its_fine_ones_have_a_hint():
    hints = torch.full((1, 1, 4, 8), 2.0 / 8)
    hints[0, 0, 0, 0] = float("nan")
    hints[0, 0, 3, 7] = 0.5 / 8  # under STEREO_HINT_MIN_PX: dropped
    fine, coarse = hint_pyramid(hints, 2)
    assert torch.isnan(fine[0, 0, 0, 0]) and torch.isnan(fine[0, 0, 3, 7])
    assert int(torch.isfinite(fine).sum()) == 30
    assert coarse.shape == (1, 1, 2, 4)
    assert torch.isnan(coarse[0, 0, 0, 0]) and torch.isnan(coarse[0, 0, 1, 3])
    torch.testing.assert_close(coarse[0, 0, 0, 1:], torch.full((3,), 2.0 / 8))
