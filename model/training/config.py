"""Training and model configuration, and the two presets ``paper`` and ``cpu``.

Every config is a pydantic model (JSON round trip via :meth:`TrainConfig.to_json` /
:meth:`TrainConfig.from_json`); a checkpoint stores the whole :class:`TrainConfig` it was trained with, and
the networks are rebuilt from its :class:`ModelConfig`.

Ablation variants (the seed paper's Table 4), selected by ``ModelConfig.ablation`` and ``ModelConfig.tape``:

=================  =====================================================================
``baseline``       FE + PE on the stacked RGB pair (Zhan et al.'s Depth-VO-Feat style)
``baseline+ffg``   the Baseline with a Final Flow Generator on its encoder
``baseline+ifg``   IFG flow -> FE + PE (no FFG)
``f2fpe``          the full F2FPE: IFG -> FE -> PE + FFG
``tape = True``    adds TAPE and the pose-consistency loss ``l_pc`` (needs flow: not with ``baseline``)
=================  =====================================================================
"""

from __future__ import annotations

import json
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from model.errors import InputError

Ablation = Literal["baseline", "baseline+ffg", "baseline+ifg", "f2fpe"]
PRESETS = ("paper", "cpu")


class _Config(BaseModel):
    model_config = ConfigDict(extra="forbid")


class DepthNetConfig(_Config):
    """DepthNet: ResNet encoder (18 or 50, base width) and decoder widths (finest first); output range of the
    width-normalised disparity (see :mod:`model.networks.depth_net`)."""

    encoder_depth: Literal[18, 50] = 50
    encoder_width: int = 64
    decoder_widths: tuple[int, int, int, int, int] = (16, 32, 64, 128, 256)
    min_disp: float = 0.001
    max_disp: float = 0.3


class IFGConfig(_Config):
    """Initial flow generator: ``pwc`` (PWC-Net, learns unless ``trainable`` is False) or ``dis`` (OpenCV:
    ``dis_preset`` on images upsampled ``dis_upsample`` times, ``dis_passes`` passes; see
    :mod:`model.networks.dis_flow`)."""

    kind: Literal["pwc", "dis"] = "pwc"
    trainable: bool = True
    pwc_pyramid_widths: tuple[int, int, int, int, int, int] = (16, 32, 64, 96, 128, 196)
    pwc_estimator_widths: tuple[int, ...] = (128, 128, 96, 64, 32)
    pwc_context_widths: tuple[int, int, int, int, int, int] = (128, 128, 128, 96, 64, 32)
    search_range: int = 4
    dis_preset: Literal["ultrafast", "fast", "medium"] = "fast"
    dis_upsample: int = Field(1, ge=1, le=4)
    dis_passes: int = Field(1, ge=1, le=4)


class PoseNetConfig(_Config):
    """Feature Encoder / Final Flow Generator / Pose Estimator sizes (F2FPE and Baseline).

    ``flow_norm``: flows enter the encoder (and TAPE) divided by ``flow_norm * width`` pixels, so the same
    apparent motion reads the same at any input size (2 % of the width -> 1).
    """

    encoder_widths: tuple[int, int, int, int, int, int, int] = (16, 32, 64, 128, 256, 256, 256)
    ffg_widths: tuple[int, int, int, int, int, int, int] | None = None
    pool_grid: tuple[int, int] = (2, 4)
    fc_hidden: int = 512
    flow_norm: float = 0.02
    intrinsics_channels: bool = False
    rotation_scale: float = 0.1
    translation_scale: float = 1.0


class TAPEConfig(_Config):
    """TAPE sizes (the paper: ResNet-50, d_model 512, 2 heads of 256, dropout 0.1).

    ``coordinate_channels`` and ``pool_grid`` (beyond the paper; off and ``(1, 1)`` by default) tell TAPE's
    encoder where each flow vector lies, and ``refines_pair_poses`` (beyond the paper; off by default) makes
    TAPE correct the pair network's poses instead of predicting its own: see :mod:`model.networks.tape`.
    """

    encoder_depth: Literal[18, 50] = 50
    encoder_width: int = 64
    d_model: int = 512
    heads: int = 2
    d_k: int = 256
    d_v: int = 256
    d_ff: int = 2048
    dropout: float = 0.1
    coordinate_channels: bool = False
    pool_grid: tuple[int, int] = (1, 1)
    refines_pair_poses: bool = False


class ModelConfig(_Config):
    """The networks and their input size (``height x width`` pixels, multiples of 32, at least 64)."""

    height: int = 256
    width: int = 512
    ablation: Ablation = "f2fpe"
    tape: bool = True
    depth: DepthNetConfig = Field(default_factory=DepthNetConfig)
    ifg: IFGConfig = Field(default_factory=IFGConfig)
    pose: PoseNetConfig = Field(default_factory=PoseNetConfig)
    tape_net: TAPEConfig = Field(default_factory=TAPEConfig)

    @model_validator(mode="after")
    def _check(self) -> "ModelConfig":
        if self.height % 32 or self.width % 32 or min(self.height, self.width) < 64:
            raise ValueError(f"network input {self.height}x{self.width} must be multiples of 32 and at least 64")
        if self.tape and self.ablation == "baseline":
            raise ValueError("TAPE reads flow: use it with baseline+ffg, baseline+ifg or f2fpe, not baseline")
        return self

    @property
    def uses_ifg(self) -> bool:
        return self.ablation in ("baseline+ifg", "f2fpe")

    @property
    def uses_ffg(self) -> bool:
        return self.ablation in ("baseline+ffg", "f2fpe")


class LossConfig(_Config):
    """Loss weights (the paper: ``[l_sm, l_lr, l_reg, l_pc] = [0.1, 0.4, 0.02, 1.0]``, ``l_pc = 10`` for the
    Baseline variants, SSIM weight ``alpha = 0.85``).

    Attributes:
        pose_consistency: ``l_pc``; ``None`` picks the paper's value for the ablation (10 for ``baseline*``
            without an IFG, 1 otherwise).
        pose_consistency_reduction: ``sum`` (the paper's ``sum_N ||T' - T||_1``) or ``mean`` (divided by the
            6N vector elements; see :func:`model.losses.pose_consistency`). We default to ``mean``: with
            ``sum`` the L1 term's gradient (``l_pc`` per element, of random sign while the two estimators
            nearly agree) is ~40x the photometric gradient on a pose element, Adam's step normalisation
            then all but stops both estimators, and from a cold start their poses stay at zero (measured:
            translation error 0.54 m -> 0.53 m after 120 full-stage steps with ``sum``, -> 0.03 m with
            ``mean``; tiny model, 40-frame synthetic drive).
        tape_synthesis: also synthesise frames with TAPE's poses (our reading of the paper: without it TAPE
            only learns to imitate F2FPE).
        automask: ignore pixels whose unwarped source already matches better than the warp (monodepth2's
            auto-masking; beyond the paper, off unless measured to help).
        backward_pairs: run the pair network on the reversed pairs too (its own backward pose and flow);
            when False the backward pose synthesis uses the inverse of the forward pose and the flow
            synthesis runs forward only (half the pair-network cost).
        rigid_flow: weight of a term beyond the paper (0 turns it off): the end-point distance, in units of
            ``flow_norm * width`` pixels, between the rigid flow that F2FPE's pose and the first frame's
            (detached) DepthNet depth predict and the IFG's measured flow (detached), at full resolution.
            Only the pose learns from it. The photometric pose term only pulls a pose towards the truth from
            within about a pixel of image texture; this one pulls from any distance.
        rigid_flow_tape: apply the rigid-flow term to TAPE's poses too (same weight; its gradient also reaches
            TAPE's inputs, DepthNet's disparities and the final flow, as ``L_pc``'s does). Without it TAPE learns
            its poses only from the photometric terms and ``L_pc``, and ``L_pc`` then pulls F2FPE towards a
            weaker estimate (measured: TAPE's own poses 30.9 % t_err against F2FPE's 14.6 %).
        rigid_flow_max_px: leave pixels whose rigid flow is longer than this many pixels (at the network input)
            out of the rigid-flow terms (None: keep all). DIS, the ``cpu`` preset's IFG, reads flows below about
            10 px at 0.99 of their length and longer ones short (0.88-0.95 for 10-30 px at 96x320). Measured
            while fine-tuning (``tgvo bench finetune --seeds 1,2 --frames 600 --size 384x512``) with the term on
            and 8 px: scale error -1.9 / -9.5 %, t_err 13.2 / 10.8 %, against -2.0 / -10.7 % and 13.1 / 11.2 % with
            the term off; not a default anywhere.
        pose_in_view_only: the pose syntheses (F2FPE's and TAPE's) average their error only over target pixels
            whose point lands in front of the source camera and inside its image (the mask itself carries no
            gradient). Otherwise the pixels that leave the image are sampled from its border, and their error
            favours short translations: with the true poses and the kitti-like default's depth, the backward
            pairs' gradient at the true scale points to a 2.4 % shorter translation, 0.9 % with the mask.
        far_disparity_px: pixels whose DepthNet disparity is below this many pixels (at the network input) move
            by the rotation alone in the pose syntheses and the rigid-flow term, as if at infinity (None: every
            pixel at its DepthNet depth; beyond the paper). DepthNet cannot read depth from sub-pixel disparity:
            the DepthNet of commit cde4ae8's kitti-like default puts the sky at about 130 m (0.8 px at 96x320)
            and pixels beyond 40 m at 0.81 of their depth. With that depth, a metre of forward motion moves the top of the image
            up, and the photometric pose term makes up for it by pitching up: its optimum is +0.017 deg/frame
            (+0.002 with exact depth), the pitch bias that default learned. With 1.5 px (67 m at 96x320), +0.005
            (``python scripts/photometric_pitch_probe.py --checkpoint default --seed 1 --far-disparity-px 1.5`` at
            that commit). The ``cpu`` preset uses 1.5 px.
        pose_consistency_gated: ``l_pc`` picks a teacher per pair (beyond the paper, which pulls both poses
            towards each other): whichever of TAPE's and F2FPE's forward poses synthesises frame t+1 from frame
            t with the lower mean photometric error (scale 0, over the pixels both keep in view) carries no
            gradient, and only the other is pulled (:func:`model.losses.gated_pose_consistency`). A TAPE that
            is still worse than F2FPE then cannot pull F2FPE towards its errors. The training log's
            ``tape_teaches_share`` is the share of pairs where TAPE is the teacher. Off by default.
        tape_detach_inputs: TAPE's DF-Groups (DepthNet's disparities and the final flow) and the depth of its
            pose synthesis carry no gradient, so TAPE's terms (``L_pc``, its synthesis, its rigid-flow term)
            train TAPE and, through ``L_pc``, F2FPE's pose (its encoder and pose estimator), but never DepthNet
            or the FFG (beyond the paper, which trains everything jointly). Measured with the ``cpu`` preset,
            ``l_pc`` 0.1 (docs/accuracy.md): F2FPE 7.02 % t_err on kitti-like drives against 5.96 % trained jointly and
            4.34 % without TAPE; 22.5 % on malaga-like drives against 25.2 and 26.2 %. Off by default.
        pose_depth_detached: the pose syntheses (F2FPE's and TAPE's) read DepthNet's depth without gradient, so
            DepthNet learns from the stereo terms alone and the pose term cannot bend the depth towards the
            pose network's motion (beyond the paper, which trains both on the pose term). The metric scale
            then comes from the stereo baseline alone. Measured with the ``cpu`` preset, no TAPE, seed 1 (docs/accuracy.md,
            "DepthNet's depth: the loss or the fit?"): 3.86 % t_err on kitti-like drives against the default's
            3.75 %, and the same DepthNet error by depth range, so the pose term is not what biases DepthNet.
            Off by default.
        stereo_hints: weight of a term beyond the paper (0 turns it off): where a classical matcher's disparity
            (:mod:`model.training.stereo_hints`, SGBM at the source resolution) synthesises a view better than
            DepthNet's scale-0 disparity, DepthNet's disparity at every scale (upsampled to scale 0) is pulled
            towards it by the L1 distance of their logarithms, a relative error like the pose term's
            sensitivity to depth, averaged over all pixels (0 where unused; after Watson et al. 2019, "depth
            hints"). Hints under
            ``STEREO_HINT_MIN_PX`` pixels are left out. It needs the batch's hints (the trainer matches its
            sequences when the weight is above 0); fine-tuning turns it off.
        pose_depth_from_hints: the pose syntheses (F2FPE's and TAPE's) and the rigid-flow terms read the depth of
            the stereo hint wherever a pixel has one (:func:`model.training.objective.hint_pyramid` at the
            coarser scales) and DepthNet's elsewhere; TAPE's DF-Groups keep DepthNet's (beyond the paper). With
            the renderer's exact depth the pose term's optimum is within 0.004 deg/frame of roll and 0.1 cm of
            forward step of the truth, with DepthNet's -0.011 and -2.3 cm (docs/accuracy.md, "Where the default's
            error is"); the hints are the nearest thing to that depth that the stereo pair alone gives. Needs the
            batch's hints: the trainer matches its sequences when this is on; fine-tuning turns it off.
        pose_hinted_pixels_only: with ``pose_depth_from_hints``, the pose syntheses and the rigid-flow terms
            leave out the pixels that have no hint and are nearer than the far field (``far_disparity_px``),
            instead of reading DepthNet's depth there. Most such pixels lie along a left view's left border,
            where the right camera does not see (a third of the left tenth of a kitti-like view), and
            mirrored windows put them on the same side again, so DepthNet's error there is a bias of the rig
            that mirroring does not cancel (beyond the paper; off by default).
        pose_hints: weight of a term beyond the paper (0 turns it off): F2FPE's poses of each pair (both
            directions with ``backward_pairs``) are pulled towards the classical stereo VO's measurement of the
            same pair (:mod:`model.training.pose_hints`; no ground truth), by
            :func:`model.training.objective.pose_hint_term`. Needs the batch's pose hints (the trainer runs the
            classical estimator over its sequences when the weight is above 0); fine-tuning turns it off.
        pose_hint_rotation_m_per_rad: in that term, metres of translation error that a radian of rotation error
            counts as. At 10, 0.1 deg of rotation (1.7 mrad) counts as 1.7 cm, both about the size of the
            network's per-pair errors.
    """

    alpha: float = 0.85
    smoothness: float = 0.1
    left_right: float = 0.4
    regularisation: float = 0.02
    pose_consistency: float | None = None
    pose_consistency_reduction: Literal["sum", "mean"] = "mean"
    pose_consistency_gated: bool = False
    num_scales: int = 4
    backward_pairs: bool = True
    tape_synthesis: bool = True
    automask: bool = False
    rigid_flow: float = Field(0.0, ge=0.0)
    rigid_flow_tape: bool = False
    rigid_flow_max_px: float | None = Field(None, gt=0.0)
    pose_in_view_only: bool = False
    far_disparity_px: float | None = Field(None, gt=0.0)
    tape_detach_inputs: bool = False
    pose_depth_detached: bool = False
    stereo_hints: float = Field(0.0, ge=0.0)
    pose_depth_from_hints: bool = False
    pose_hinted_pixels_only: bool = False
    pose_hints: float = Field(0.0, ge=0.0)
    pose_hint_rotation_m_per_rad: float = Field(10.0, gt=0.0)

    @model_validator(mode="after")
    def _check(self) -> "LossConfig":
        if self.pose_hinted_pixels_only and not self.pose_depth_from_hints:
            raise ValueError("loss.pose_hinted_pixels_only needs loss.pose_depth_from_hints")
        return self

    def pose_consistency_weight(self, ablation: str) -> float:
        if self.pose_consistency is not None:
            return self.pose_consistency
        return 10.0 if ablation in ("baseline", "baseline+ffg") else 1.0


class OptimConfig(_Config):
    """Adam with the paper's settings; the learning rate halves every ``1 / halvings`` of each stage.

    ``grad_clip`` caps the gradient's L2 norm before each step (``None``: no cap). With
    ``grad_clip_per_network`` (beyond the paper; off by default) each network of the framework (DepthNet, the
    pair network, TAPE) is capped on its own, so that one network's large gradient does not shrink the
    others' steps. The training log has each network's norm before clipping (``grad_norm_depth_net``,
    ``grad_norm_pose_net``, ``grad_norm_tape``).
    """

    lr: float = 2e-4
    betas: tuple[float, float] = (0.9, 0.999)
    halvings: int = 5
    weight_decay: float = 0.0
    grad_clip: float | None = 10.0
    grad_clip_per_network: bool = False


class DataConfig(_Config):
    """Windows of ``window`` consecutive frames, ``batch_size`` windows per step, photometric augmentation.

    Augmentation (one draw per window, applied to all its images alike, with probability ``augment_prob``):
    brightness factor, gamma and per-channel colour factors drawn uniformly from the given ranges.

    ``mirror_prob`` (beyond the paper; monodepth flips its stereo pairs the same way): with this probability a
    window is mirrored left-right: every image is flipped horizontally and the left and right images swap
    roles, which is exactly what the mirrored world looks like through the same rig. Turns to one side
    become turns to the other (yaw, roll and sideways translation change sign), so a training set whose
    drives turn mostly one way still teaches both.

    Two horizontal shifts of a window's images and hints (beyond the paper; both off by default): the content
    moves by a whole number of pixels, the columns that come in repeat the edge (their hints are NaN), and the
    intrinsics' ``cx`` moves with it, so the geometry stays exact.

    * ``mirror_keeps_cx``: a mirrored window is shifted by ``round(2 cx - (W - 1))`` pixels, which brings its
      ``cx`` back to within half a pixel of the rig's. Mirroring alone moves it to ``W - 1 - cx`` (6.6 px
      away at the ``cpu`` preset's 96x320 for the kitti-like rig), a cue by which a network with intrinsics
      channels tells mirrored windows from direct ones (docs/accuracy.md, "A third hint run").
    * ``shift_px``: every window is also shifted by a random whole number of pixels in ``[-shift_px,
      shift_px]``, so that neither ``cx`` nor the repeated band says which kind a window is.
    """

    window: int = 3
    batch_size: int = 4
    augment_prob: float = 0.5
    brightness: tuple[float, float] = (0.8, 1.2)
    gamma: tuple[float, float] = (0.8, 1.2)
    colour: tuple[float, float] = (0.8, 1.2)
    mirror_prob: float = Field(0.0, ge=0.0, le=1.0)
    mirror_keeps_cx: bool = False
    shift_px: int = Field(0, ge=0)

    @model_validator(mode="after")
    def _check(self) -> "DataConfig":
        if self.window < 2:
            raise ValueError("a training window needs at least 2 frames")
        return self


class TrainConfig(_Config):
    """Everything a training run needs besides its data.

    Attributes:
        steps: total optimiser steps, both stages together.
        depth_fraction: the share of ``steps`` spent on stage 1 (DepthNet alone, stereo losses only); the
            rest trains the whole framework (see :mod:`model.training.schedule`). 1: DepthNet alone
            throughout (``tgvo train --depth-only``).
        pc_warmup_fraction: ``l_pc`` ramps linearly from 0 to its weight over this share of stage 2 (not in
            the paper: from a cold start the L1 consistency between two untrained estimators swamps the
            photometric gradients and holds both poses at zero; measured in tests/test_training.py).
        checkpoint_every: write ``last.ckpt`` every this many steps (and at the end).
        log_every: append a line to ``train_log.jsonl`` every this many steps.
        amp: bf16 autocast on CUDA (ignored on CPU).
        weight_average: the decay of an exponential moving average of the weights kept beside the iterate
            (:class:`~model.training.weight_average.WeightAverage`, updated every step, the BatchNorm
            statistics included) and written to ``average.ckpt`` with each checkpoint; ``None``: off. 0.995
            averages over about the last 200 steps.
    """

    preset: str = "paper"
    model: ModelConfig = Field(default_factory=ModelConfig)
    loss: LossConfig = Field(default_factory=LossConfig)
    optim: OptimConfig = Field(default_factory=OptimConfig)
    data: DataConfig = Field(default_factory=DataConfig)
    steps: int = 200_000
    depth_fraction: float = Field(0.2, ge=0.0, le=1.0)
    pc_warmup_fraction: float = 0.25
    checkpoint_every: int = 1000
    log_every: int = 20
    seed: int = 0
    amp: bool = True
    weight_average: float | None = Field(None, ge=0.0, lt=1.0)

    def to_json(self) -> str:
        return self.model_dump_json(indent=2)

    @classmethod
    def from_json(cls, text: str) -> "TrainConfig":
        return cls.model_validate(json.loads(text))


def preset(name: str) -> TrainConfig:
    """The named preset: ``paper`` (the seed paper's sizes) or ``cpu`` (small, trains on 2 cores).

    ``paper``: 256x512 input, DepthNet on ResNet-50 (monodepth's ResNet variant), PWC-Net IFG, F2FPE with
    the paper's seven-layer FE, TAPE on ResNet-50 with d_model 512 and 2 heads of 256, window 3, batch 4,
    Adam (0.9, 0.999) at 2e-4 halved every 1/5 of the iterations (~40 KITTI epochs).

    ``cpu``: 96x320 input, ResNet-18 DepthNet at a quarter width, DIS IFG (no weights; the ``medium`` preset
    on 2x upsampled images, two passes, see :mod:`model.networks.dis_flow`), narrow F2FPE with intrinsics
    channels, a ResNet-18 TAPE at a quarter width with d_model 128. Beyond the paper (see :class:`LossConfig`
    and :class:`DataConfig`): the rigid-flow term at 0.2 on both pose estimators, pose syntheses over the
    pixels that stay in view, the far field (below 1.5 px of disparity) warped by the rotation alone, and
    mirrored windows half the time. 1600 steps (400 DepthNet-only at ~1.3-1.8 step/s, 1200 full at
    ~0.33-0.6 step/s on 2 cores: 40-65 minutes).
    """
    if name == "paper":
        return TrainConfig(preset="paper")
    if name == "cpu":
        return TrainConfig(
            preset="cpu",
            model=ModelConfig(
                height=96, width=320,
                depth=DepthNetConfig(encoder_depth=18, encoder_width=16, decoder_widths=(8, 16, 32, 64, 128)),
                ifg=IFGConfig(kind="dis", trainable=False, dis_preset="medium", dis_upsample=2, dis_passes=2),
                pose=PoseNetConfig(encoder_widths=(16, 32, 64, 96, 128, 128, 128),
                                   ffg_widths=(128, 128, 96, 64, 32, 16, 8), pool_grid=(1, 3), fc_hidden=256,
                                   intrinsics_channels=True),
                tape_net=TAPEConfig(encoder_depth=18, encoder_width=16, d_model=128, heads=2, d_k=64, d_v=64,
                                    d_ff=256),
            ),
            loss=LossConfig(rigid_flow=0.2, rigid_flow_tape=True, pose_in_view_only=True, far_disparity_px=1.5),
            data=DataConfig(mirror_prob=0.5),
            steps=1600,
            depth_fraction=0.25,
            checkpoint_every=100,
            log_every=10,
        )
    raise InputError(f"unknown training preset {name!r} (choose from {', '.join(PRESETS)})", code="bad_preset")
