"""The seed paper's ablation Baseline: Feature Encoder + Pose Estimator on a stacked RGB pair.

The paper's Baseline (after Zhan et al.'s Depth-VO-Feat) is DepthNet + FE + PE reading the two images
stacked along the channels instead of an optical flow; "Baseline+FFG" adds the Final Flow Generator on the
same encoder. The DepthNet is shared by every variant and lives in the framework. The blocks are those of
F2FPE (:mod:`model.networks.f2fpe`); only the input differs.

Pose direction: ``T_t_t1`` for (img0 = frame t, img1 = frame t+1), as in F2FPE.
"""

from __future__ import annotations

import torch
from torch import nn

from model.networks.depth_net import IMAGE_MEAN, IMAGE_STD
from model.networks.f2fpe import FeatureEncoder, FinalFlowGenerator, PoseEstimator, PoseNetOutput, intrinsics_grid


class Baseline(nn.Module):
    """Stacked RGB pair ``(B,6,H,W)`` -> FE -> PE (and optionally FFG).

    Args are those of :class:`~model.networks.f2fpe.F2FPE` except that there is no IFG.
    ``forward(img0, img1 (B,3,H,W) in [0,1], K=None, need_flow=True) -> PoseNetOutput`` with
    ``initial_flow=None``.
    """

    def __init__(self, encoder_widths: tuple[int, ...] = (16, 32, 64, 128, 256, 256, 256), use_ffg: bool = False,
                 flow_scale_px: float = 10.0, intrinsics_channels: bool = False, pool_grid: tuple[int, int] = (2, 4),
                 fc_hidden: int = 512, rotation_scale: float = 0.1, translation_scale: float = 1.0,
                 ffg_widths: tuple[int, ...] | None = None) -> None:
        super().__init__()
        self.intrinsics_channels = intrinsics_channels
        self.encoder = FeatureEncoder(6 + (2 if intrinsics_channels else 0), encoder_widths)
        self.ffg = FinalFlowGenerator(encoder_widths, flow_scale_px, ffg_widths) if use_ffg else None
        self.pose_estimator = PoseEstimator(encoder_widths[-1], pool_grid, fc_hidden, rotation_scale,
                                            translation_scale)

    def forward(self, img0: torch.Tensor, img1: torch.Tensor, K: torch.Tensor | None = None,
                need_flow: bool = True) -> PoseNetOutput:
        x = (torch.cat([img0, img1], dim=1) - IMAGE_MEAN) / IMAGE_STD
        if self.intrinsics_channels:
            if K is None:
                raise ValueError("this Baseline reads intrinsics channels: pass K")
            x = torch.cat([x, intrinsics_grid(K, *x.shape[-2:]).to(x.dtype)], dim=1)
        features = self.encoder(x)
        pose = self.pose_estimator(features[-1])
        flows = None
        if need_flow and self.ffg is not None:
            flows = self.ffg(features, tuple(img0.shape[-2:]))
        return PoseNetOutput(pose=pose, flows=flows, initial_flow=None)
