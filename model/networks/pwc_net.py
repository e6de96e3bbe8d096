"""PWC-Net (Sun et al. 2018), an initial flow generator (IFG) for F2FPE, in plain PyTorch.

Pyramid, Warping, Cost volume: a shared feature pyramid of six levels (stride 2 to 64) is built for both
images; from the coarsest level down to level ``output_level`` (stride 4), the second image's features are
warped towards the first by the upsampled flow of the level above, a cost volume (correlation over a
``(2r+1)^2`` window, ``r`` = search range 4) is computed, and a densely connected estimator predicts the
flow. A dilated-convolution context network refines the last flow, which is then upsampled to the input
resolution. Widths are configurable so that small presets stay cheap.

Flow convention: ``flow (B,2,H,W)`` in input pixels, ``F_{0->1}``: pixel ``x`` of ``img0`` corresponds to
``x + flow(x)`` in ``img1`` (channel 0 = horizontal, channel 1 = vertical).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from model.warping import warp_by_flow


def conv_lrelu(in_ch: int, out_ch: int, stride: int = 1, dilation: int = 1) -> nn.Sequential:
    """3x3 convolution + LeakyReLU(0.1), padded to keep the size (divided by ``stride``)."""
    return nn.Sequential(nn.Conv2d(in_ch, out_ch, 3, stride, dilation, dilation), nn.LeakyReLU(0.1, inplace=True))


def correlation(f1: torch.Tensor, f2: torch.Tensor, search_range: int) -> torch.Tensor:
    """Cost volume ``(B,(2r+1)^2,H,W)``: mean over channels of ``f1(x) * f2(x + d)`` for every ``|d|_inf <= r``.

    Displacements are ordered row-major over ``(dy, dx)``; ``f2`` is zero outside the image.
    """
    r = search_range
    h, w = f1.shape[-2:]
    padded = F.pad(f2, (r, r, r, r))
    costs = [
        (f1 * padded[:, :, dy:dy + h, dx:dx + w]).mean(dim=1)
        for dy in range(2 * r + 1)
        for dx in range(2 * r + 1)
    ]
    return torch.stack(costs, dim=1)


class FlowEstimator(nn.Module):
    """DenseNet-style flow estimator of one pyramid level: returns ``(flow (B,2,h,w), features)``."""

    def __init__(self, in_ch: int, widths: tuple[int, ...]) -> None:
        super().__init__()
        self.layers = nn.ModuleList()
        ch = in_ch
        for width in widths:
            self.layers.append(conv_lrelu(ch, width))
            ch += width
        self.out_channels = ch
        self.predict = nn.Conv2d(ch, 2, 3, 1, 1)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        for layer in self.layers:
            x = torch.cat([layer(x), x], dim=1)
        return self.predict(x), x


class ContextNetwork(nn.Module):
    """Dilated convolutions (dilations 1, 2, 4, 8, 16, 1) predicting a flow residual."""

    def __init__(self, in_ch: int, widths: tuple[int, ...]) -> None:
        super().__init__()
        dilations = (1, 2, 4, 8, 16, 1)
        layers = []
        ch = in_ch
        for width, dilation in zip(widths, dilations):
            layers.append(conv_lrelu(ch, width, dilation=dilation))
            ch = width
        layers.append(nn.Conv2d(ch, 2, 3, 1, 1))
        self.net = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class PWCNet(nn.Module):
    """Two RGB images ``(B,3,H,W)`` in [0,1] -> flow ``F_{0->1}`` ``(B,2,H,W)`` in pixels.

    Args:
        pyramid_widths: channels of pyramid levels 1..6 (the paper: 16, 32, 64, 96, 128, 196).
        search_range: cost-volume radius ``r`` in pixels of each level (4).
        estimator_widths: dense layers of each flow estimator (128, 128, 96, 64, 32).
        context_widths: the context network's six dilated layers (128, 128, 128, 96, 64, 32).
        output_level: finest level estimated (2 = stride 4); its flow is upsampled to the input.

    Any input size works: images are padded to a multiple of 64 and the flow is cropped back.
    """

    def __init__(self, pyramid_widths: tuple[int, ...] = (16, 32, 64, 96, 128, 196), search_range: int = 4,
                 estimator_widths: tuple[int, ...] = (128, 128, 96, 64, 32),
                 context_widths: tuple[int, ...] = (128, 128, 128, 96, 64, 32), output_level: int = 2) -> None:
        super().__init__()
        if len(pyramid_widths) != 6 or len(context_widths) != 6:
            raise ValueError("PWC-Net needs six pyramid widths and six context widths")
        self.search_range = search_range
        self.output_level = output_level
        self.levels = len(pyramid_widths)
        pyramid = []
        ch = 3
        for width in pyramid_widths:
            pyramid.append(nn.Sequential(conv_lrelu(ch, width, stride=2), conv_lrelu(width, width),
                                         conv_lrelu(width, width)))
            ch = width
        self.pyramid = nn.ModuleList(pyramid)
        n_cost = (2 * search_range + 1) ** 2
        self.estimators = nn.ModuleDict()
        self.upsample_flow = nn.ModuleDict()
        self.upsample_features = nn.ModuleDict()
        for level in range(self.levels, output_level - 1, -1):
            extra = 0 if level == self.levels else 2 + 2  # upsampled flow + upsampled features
            in_ch = n_cost + (pyramid_widths[level - 1] + extra if level < self.levels else 0)
            estimator = FlowEstimator(in_ch, estimator_widths)
            self.estimators[str(level)] = estimator
            if level > output_level:
                self.upsample_flow[str(level)] = nn.ConvTranspose2d(2, 2, 4, 2, 1)
                self.upsample_features[str(level)] = nn.ConvTranspose2d(estimator.out_channels, 2, 4, 2, 1)
        self.context = ContextNetwork(self.estimators[str(output_level)].out_channels, context_widths)

    def _features(self, image: torch.Tensor) -> list[torch.Tensor]:
        feats = []
        x = image
        for block in self.pyramid:
            x = block(x)
            feats.append(x)
        return feats

    def forward(self, img0: torch.Tensor, img1: torch.Tensor) -> torch.Tensor:
        h, w = img0.shape[-2:]
        multiple = 2**self.levels
        pad_h, pad_w = (-h) % multiple, (-w) % multiple
        both = torch.cat([img0, img1], dim=0)
        if pad_h or pad_w:
            both = F.pad(both, (0, pad_w, 0, pad_h), mode="replicate")
        feats = self._features(both - 0.5)
        batch = img0.shape[0]
        flow = up_flow = up_feat = None
        x = None
        for level in range(self.levels, self.output_level - 1, -1):
            f1, f2 = feats[level - 1][:batch], feats[level - 1][batch:]
            if level == self.levels:
                cost = F.leaky_relu(correlation(f1, f2, self.search_range), 0.1)
                flow, x = self.estimators[str(level)](cost)
            else:
                warped = warp_by_flow(f2, up_flow)
                cost = F.leaky_relu(correlation(f1, warped, self.search_range), 0.1)
                flow, x = self.estimators[str(level)](torch.cat([cost, f1, up_flow, up_feat], dim=1))
            if level > self.output_level:
                # the deconvolution learns the upsampling; flows are in pixels of their level, so x2
                up_flow = self.upsample_flow[str(level)](flow) + 2.0 * F.interpolate(
                    flow, scale_factor=2.0, mode="bilinear", align_corners=False)
                up_feat = self.upsample_features[str(level)](x)
        flow = flow + self.context(x)
        scale = 2**self.output_level
        flow = scale * F.interpolate(flow, scale_factor=float(scale), mode="bilinear", align_corners=False)
        return flow[:, :, :h, :w]
