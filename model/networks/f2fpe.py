"""F2FPE, the Flow-to-Flow Pose Estimator of the seed paper, and its building blocks.

F2FPE has four parts (paper section 3.3 and 3.5):
  * IFG, the Initial Flow Generator: any module ``(img0, img1) -> F_{0->1} (B,2,H,W) pixels``
    (:class:`~model.networks.pwc_net.PWCNet` in the paper, :class:`~model.networks.dis_flow.DISFlow` in the
    ``cpu`` preset); it is passed in, so it is pluggable.
  * FE, the Feature Encoder: seven stride-2 convolutions over the initial flow.
  * FFG, the Final Flow Generator: seven deconvolutions back to full resolution (with skip connections
    from the encoder, our choice) that refine the flow at four scales.
  * PE, the Pose Estimator: two separate groups of three fully connected layers on the encoder's last
    features, regressing three Euler angles and a 3-D translation.

Pose direction: the output vector ``[rx, ry, rz, tx, ty, tz]`` is ``T_t_t1`` for the pair (img0 = frame t,
img1 = frame t+1): it maps points of frame t+1 into frame t (the paper's ``T_{1->0}``), see
:mod:`model.geometry_torch`.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from model.warping import resize_flow

ENCODER_KERNELS = (7, 5, 3, 3, 3, 3, 3)


@dataclass
class PoseNetOutput:
    """What a pair pose network returns.

    Attributes:
        pose: ``(B,6)`` vector of ``T_t_t1`` (radians, metres).
        flows: final flows ``F_{0->1}`` at four scales, finest first, ``(B,2,H/2^s,W/2^s)`` pixels of that
            scale; ``None`` when the network has no FFG or the caller did not ask for flow.
        initial_flow: the IFG's flow ``(B,2,H,W)`` pixels, or ``None`` without an IFG.
    """

    pose: torch.Tensor
    flows: list[torch.Tensor] | None = None
    initial_flow: torch.Tensor | None = None


def init_relu_layers(module: nn.Module) -> None:
    """He (Kaiming) initialisation for every convolution and linear layer of ``module``, zero biases: keeps
    activations of a deep plain ReLU stack at unit scale (torch's default shrinks them layer by layer)."""
    for m in module.modules():
        if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d, nn.Linear)):
            nn.init.kaiming_normal_(m.weight, nonlinearity="relu")
            if m.bias is not None:
                nn.init.zeros_(m.bias)


def intrinsics_grid(K: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Normalised camera coordinates ``((u-cx)/fx, (v-cy)/fy)`` ``(B,2,h,w)`` of an ``h x w`` map.

    ``K (B,3,3)`` is given at the input resolution ``height x width``; the map may be coarser.
    """
    b = K.shape[0]
    us = torch.linspace(0, width - 1, width, device=K.device, dtype=K.dtype)
    vs = torch.linspace(0, height - 1, height, device=K.device, dtype=K.dtype)
    x = (us.reshape(1, 1, -1) - K[:, 0, 2].reshape(b, 1, 1)) / K[:, 0, 0].reshape(b, 1, 1)
    y = (vs.reshape(1, -1, 1) - K[:, 1, 2].reshape(b, 1, 1)) / K[:, 1, 1].reshape(b, 1, 1)
    return torch.stack([x.expand(b, height, width), y.expand(b, height, width)], dim=1)


class FeatureEncoder(nn.Module):
    """Seven stride-2 convolutions (kernels 7, 5, 3, 3, 3, 3, 3), each followed by ReLU.

    ``forward(x (B,in_channels,H,W)) -> [f1..f7]`` at strides 2..128 with ``widths`` channels.
    """

    def __init__(self, in_channels: int, widths: tuple[int, ...] = (16, 32, 64, 128, 256, 256, 256)) -> None:
        super().__init__()
        if len(widths) != 7:
            raise ValueError(f"the Feature Encoder has seven layers, got {len(widths)} widths")
        layers = []
        ch = in_channels
        for width, k in zip(widths, ENCODER_KERNELS):
            layers.append(nn.Sequential(nn.Conv2d(ch, width, k, 2, k // 2), nn.ReLU(inplace=True)))
            ch = width
        self.layers = nn.ModuleList(layers)
        self.widths = tuple(widths)
        init_relu_layers(self)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        features = []
        for layer in self.layers:
            x = layer(x)
            features.append(x)
        return features


class FinalFlowGenerator(nn.Module):
    """Seven 4x4 stride-2 deconvolutions from the encoder's last features, predicting flow at four scales.

    Stage ``i`` upsamples, concatenates the encoder feature of the same stride (U-Net skip) and, for the
    last four stages (strides 8, 4, 2, 1), predicts a flow; the previous scale's flow (upsampled) also
    feeds the next stage. With an initial flow the heads predict a residual on it (refinement).

    ``widths`` are the seven deconvolution widths, coarsest first (default: the encoder's mirrored).

    ``forward(features, initial_flow=None, size=(H, W)) -> [flow_s]`` finest first, ``(B,2,H/2^s,W/2^s)``
    pixels of scale s, ``F_{0->1}``.
    """

    def __init__(self, encoder_widths: tuple[int, ...], flow_scale_px: float = 10.0,
                 widths: tuple[int, ...] | None = None) -> None:
        super().__init__()
        widths = tuple(widths) if widths else tuple(encoder_widths[5::-1]) + (encoder_widths[0],)
        if len(widths) != 7:
            raise ValueError(f"the Final Flow Generator has seven deconvolutions, got {len(widths)} widths")
        self.flow_scale_px = flow_scale_px
        self.deconvs = nn.ModuleList()
        self.fuse = nn.ModuleList()
        self.heads = nn.ModuleList()
        ch = encoder_widths[6]
        for i, width in enumerate(widths):
            self.deconvs.append(nn.Sequential(nn.ConvTranspose2d(ch, width, 4, 2, 1), nn.ReLU(inplace=True)))
            skip = encoder_widths[5 - i] if i < 6 else 0
            prev_flow = 2 if i >= 4 else 0
            self.fuse.append(nn.Sequential(nn.Conv2d(width + skip + prev_flow, width, 3, 1, 1),
                                           nn.ReLU(inplace=True)))
            if i >= 3:
                head = nn.Conv2d(width, 2, 3, 1, 1)
                nn.init.zeros_(head.weight)
                nn.init.zeros_(head.bias)
                self.heads.append(head)
            ch = width
        init_relu_layers(self.deconvs)
        init_relu_layers(self.fuse)

    def forward(self, features: list[torch.Tensor], size: tuple[int, int],
                initial_flow: torch.Tensor | None = None) -> list[torch.Tensor]:
        x = features[6]
        flows: list[torch.Tensor] = []
        flow = None
        for i, (deconv, fuse) in enumerate(zip(self.deconvs, self.fuse)):
            target = features[5 - i].shape[-2:] if i < 6 else size
            x = deconv(x)
            if x.shape[-2:] != tuple(target):
                x = F.interpolate(x, size=target, mode="bilinear", align_corners=False)
            parts = [x]
            if i < 6:
                parts.append(features[5 - i])
            if flow is not None:
                parts.append(resize_flow(flow, tuple(target)) / self.flow_scale_px)
            x = fuse(torch.cat(parts, dim=1))
            if i >= 3:
                scale = 2 ** (6 - i)
                flow = self.heads[i - 3](x) * (self.flow_scale_px / scale)
                if initial_flow is not None:
                    flow = flow + resize_flow(initial_flow, tuple(target))
                flows.append(flow)
        return flows[::-1]


class PoseEstimator(nn.Module):
    """Two separate groups of three fully connected layers: Euler angles and translation.

    The encoder's last feature map is average-pooled to a fixed ``pool_grid`` (identity at the paper's
    256x512 input, whose map is 2x4) and flattened. Outputs are scaled by ``rotation_scale`` (radians) and
    ``translation_scale`` (metres) so that a freshly initialised network predicts small motions.

    ``forward(feature (B,C,h,w)) -> (B,6)`` ``[rx, ry, rz, tx, ty, tz]`` of ``T_t_t1``.
    """

    def __init__(self, in_channels: int, pool_grid: tuple[int, int] = (2, 4), hidden: int = 512,
                 rotation_scale: float = 0.1, translation_scale: float = 1.0) -> None:
        super().__init__()
        self.pool_grid = tuple(pool_grid)
        n_in = in_channels * self.pool_grid[0] * self.pool_grid[1]
        self.rotation = self._branch(n_in, hidden)
        self.translation = self._branch(n_in, hidden)
        self.rotation_scale, self.translation_scale = rotation_scale, translation_scale

    @staticmethod
    def _branch(n_in: int, hidden: int) -> nn.Sequential:
        hidden_layers = nn.Sequential(nn.Linear(n_in, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, hidden),
                                      nn.ReLU(inplace=True))
        init_relu_layers(hidden_layers)
        last = nn.Linear(hidden, 3)
        nn.init.normal_(last.weight, std=1e-3)
        nn.init.zeros_(last.bias)
        return nn.Sequential(*hidden_layers, last)

    def forward(self, feature: torch.Tensor) -> torch.Tensor:
        x = F.adaptive_avg_pool2d(feature, self.pool_grid).flatten(1)
        return torch.cat([self.rotation(x) * self.rotation_scale, self.translation(x) * self.translation_scale], 1)


class F2FPE(nn.Module):
    """IFG -> FE -> (PE, FFG): pose ``T_t_t1`` and refined flow ``F_{0->1}`` from two images.

    Args:
        ifg: the initial flow generator (PWC-Net, DIS, or any ``(img0, img1) -> (B,2,H,W)`` module).
        encoder_widths: the seven FE widths.
        use_ffg: build the Final Flow Generator (without it this is the paper's "Baseline+IFG").
        flow_scale_px: flows are divided by this before entering the encoder.
        intrinsics_channels: append normalised camera coordinates (from K) to the encoder input; not in the
            paper, it tells the encoder where each flow vector sits relative to the principal point.
        pool_grid, fc_hidden, rotation_scale, translation_scale: see :class:`PoseEstimator`.
        ffg_widths: the FFG's deconvolution widths (see :class:`FinalFlowGenerator`).

    ``forward(img0, img1 (B,3,H,W) in [0,1], K (B,3,3) at this resolution or None, need_flow=True)
    -> PoseNetOutput``; ``need_flow=False`` skips the FFG (the inference pose path).
    """

    def __init__(self, ifg: nn.Module, encoder_widths: tuple[int, ...] = (16, 32, 64, 128, 256, 256, 256),
                 use_ffg: bool = True, flow_scale_px: float = 10.0, intrinsics_channels: bool = False,
                 pool_grid: tuple[int, int] = (2, 4), fc_hidden: int = 512, rotation_scale: float = 0.1,
                 translation_scale: float = 1.0, ffg_widths: tuple[int, ...] | None = None) -> None:
        super().__init__()
        self.ifg = ifg
        self.flow_scale_px = flow_scale_px
        self.intrinsics_channels = intrinsics_channels
        self.encoder = FeatureEncoder(2 + (2 if intrinsics_channels else 0), encoder_widths)
        self.ffg = FinalFlowGenerator(encoder_widths, flow_scale_px, ffg_widths) if use_ffg else None
        self.pose_estimator = PoseEstimator(encoder_widths[-1], pool_grid, fc_hidden, rotation_scale,
                                            translation_scale)

    def encode(self, initial_flow: torch.Tensor, K: torch.Tensor | None = None) -> list[torch.Tensor]:
        """The Feature Encoder's seven maps (strides 2..128) of an IFG flow ``(B,2,H,W)`` pixels, with
        ``K (B,3,3)`` at this resolution when the encoder reads intrinsics channels."""
        x = initial_flow / self.flow_scale_px
        if self.intrinsics_channels:
            if K is None:
                raise ValueError("this F2FPE reads intrinsics channels: pass K")
            x = torch.cat([x, intrinsics_grid(K, *x.shape[-2:]).to(x.dtype)], dim=1)
        return self.encoder(x)

    def pose_from_flow(self, initial_flow: torch.Tensor, K: torch.Tensor | None = None) -> torch.Tensor:
        """The pose ``(B,6)`` of ``T_t_t1`` that the encoder and pose estimator read from an IFG flow
        ``(B,2,H,W)`` pixels (see :meth:`encode`); what :meth:`forward` predicts for that flow."""
        return self.pose_estimator(self.encode(initial_flow, K)[-1])

    def forward(self, img0: torch.Tensor, img1: torch.Tensor, K: torch.Tensor | None = None,
                need_flow: bool = True) -> PoseNetOutput:
        initial_flow = self.ifg(img0, img1)
        features = self.encode(initial_flow, K)
        pose = self.pose_estimator(features[-1])
        flows = None
        if need_flow and self.ffg is not None:
            flows = self.ffg(features, tuple(img0.shape[-2:]), initial_flow)
        return PoseNetOutput(pose=pose, flows=flows, initial_flow=initial_flow)
