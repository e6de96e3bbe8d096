"""DepthNet: a monodepth-style encoder-decoder that predicts inverse depth from the left image.

As in monodepth (Godard et al. 2017), one network reads only the left image and predicts, at four scales,
two maps: the left view's and the right view's inverse depth (the right one serves the stereo image
synthesis and the left-right consistency loss). Following the seed paper the output is inverse depth
rather than raw disparity; we express it in a camera-independent unit, the *width-normalised
disparity*::

    disp = fx * baseline_m / (depth_m * width_px)          (dimensionless, = disparity_px / width_px)

so ``depth_m = fx * baseline_m / (disp * width_px)`` (:func:`disparity_to_depth`). Because the loss
synthesises the right image with the real baseline, the predicted depth is metric: this is what fixes the
scale of the whole framework (the pose losses warp with this depth).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from model.networks.resnet import ResNetEncoder

IMAGE_MEAN = 0.45
IMAGE_STD = 0.225


def conv_elu(in_ch: int, out_ch: int) -> nn.Sequential:
    """3x3 reflection-padded convolution followed by ELU (the monodepth decoder unit)."""
    return nn.Sequential(nn.ReflectionPad2d(1), nn.Conv2d(in_ch, out_ch, 3), nn.ELU(inplace=True))


class DepthNet(nn.Module):
    """Left image -> left and right inverse depth (width-normalised disparity) at four scales.

    Args:
        encoder_depth: ResNet depth of the encoder (18 or 50).
        encoder_width: ResNet base width (64 = standard).
        decoder_widths: channels of the five decoder stages, finest first.
        min_disp, max_disp: output range of ``disp`` (width-normalised disparity).
        num_scales: number of output scales (4 in the paper).
        initial_disp: what the untrained heads output (0.02, ~15 m on KITTI): starting with a far scene
            rather than the sigmoid's midpoint (0.15, ~2 m) lets the pose losses see forward motion early.

    ``forward(image (B,3,H,W) in [0,1]) -> [disp_s for s in 0..num_scales-1]``, finest first; ``disp_s`` is
    ``(B,2,H/2^s,W/2^s)`` with channel 0 the left view and channel 1 the right view. H and W should be
    multiples of 32.
    """

    def __init__(self, encoder_depth: int = 18, encoder_width: int = 64,
                 decoder_widths: tuple[int, ...] = (16, 32, 64, 128, 256), min_disp: float = 0.001,
                 max_disp: float = 0.3, num_scales: int = 4, initial_disp: float = 0.02) -> None:
        super().__init__()
        if len(decoder_widths) != 5:
            raise ValueError("decoder_widths needs five entries (one per encoder level)")
        self.encoder = ResNetEncoder(encoder_depth, 3, encoder_width)
        self.min_disp, self.max_disp, self.num_scales = min_disp, max_disp, num_scales
        enc = self.encoder.channels
        self.up_convs = nn.ModuleList()
        self.fuse_convs = nn.ModuleList()
        self.disp_heads = nn.ModuleDict()
        in_ch = enc[4]
        for level in range(4, -1, -1):
            self.up_convs.append(conv_elu(in_ch, decoder_widths[level]))
            skip = enc[level - 1] if level > 0 else 0
            self.fuse_convs.append(conv_elu(decoder_widths[level] + skip, decoder_widths[level]))
            if level < num_scales:
                head = nn.Conv2d(decoder_widths[level], 2, 3)
                fraction = (initial_disp - min_disp) / (max_disp - min_disp)
                nn.init.constant_(head.bias, math.log(fraction / (1.0 - fraction)))
                self.disp_heads[str(level)] = nn.Sequential(nn.ReflectionPad2d(1), head)
            in_ch = decoder_widths[level]

    def forward(self, image: torch.Tensor) -> list[torch.Tensor]:
        features = self.encoder((image - IMAGE_MEAN) / IMAGE_STD)
        x = features[4]
        outputs: dict[int, torch.Tensor] = {}
        for i, level in enumerate(range(4, -1, -1)):
            x = self.up_convs[i](x)
            x = F.interpolate(x, scale_factor=2.0, mode="nearest")
            if level > 0:
                skip = features[level - 1]
                if x.shape[-2:] != skip.shape[-2:]:
                    x = F.interpolate(x, size=skip.shape[-2:], mode="nearest")
                x = torch.cat([x, skip], dim=1)
            x = self.fuse_convs[i](x)
            if str(level) in self.disp_heads:
                sig = torch.sigmoid(self.disp_heads[str(level)](x))
                outputs[level] = self.min_disp + (self.max_disp - self.min_disp) * sig
        return [outputs[s] for s in range(self.num_scales)]


def disparity_to_depth(disp: torch.Tensor, fx_px: torch.Tensor, baseline_m: torch.Tensor,
                       width_px: int) -> torch.Tensor:
    """Width-normalised disparity ``(B,1,h,w)`` -> metric depth ``(B,1,h,w)`` metres.

    ``fx_px`` ``(B,)`` is the focal length at the image width ``width_px`` that ``disp`` refers to (the
    network input width; ``disp`` itself is independent of the map's own resolution); ``baseline_m`` ``(B,)``.
    """
    scale = (fx_px * baseline_m / width_px).reshape(-1, 1, 1, 1).to(disp.dtype)
    return scale / disp.clamp_min(1e-6)
