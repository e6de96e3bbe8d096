"""ResNet-18 / ResNet-50 encoders in plain torch (no torchvision), as feature pyramids.

The layout follows He et al. (2016): a 7x7 stride-2 stem, a 3x3 stride-2 max pool, then four stages of
basic (ResNet-18) or bottleneck (ResNet-50) residual blocks. ``base_width`` scales every stage (64 is the
standard network; the ``cpu`` preset uses narrower ones) and ``in_channels`` lets the encoder read other
inputs than RGB (TAPE reads 4-channel DF-Groups).
"""

from __future__ import annotations

import torch
from torch import nn

STAGE_BLOCKS = {18: (2, 2, 2, 2), 50: (3, 4, 6, 3)}


class BasicBlock(nn.Module):
    """Two 3x3 convolutions with a residual connection (ResNet-18/34)."""

    expansion = 1

    def __init__(self, in_ch: int, width: int, stride: int = 1) -> None:
        super().__init__()
        out_ch = width * self.expansion
        self.conv1 = nn.Conv2d(in_ch, width, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(width)
        self.conv2 = nn.Conv2d(width, out_ch, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(out_ch)
        self.relu = nn.ReLU(inplace=True)
        self.shortcut = _shortcut(in_ch, out_ch, stride)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        return self.relu(y + self.shortcut(x))


class Bottleneck(nn.Module):
    """1x1 reduce, 3x3 (strided), 1x1 expand by 4, with a residual connection (ResNet-50)."""

    expansion = 4

    def __init__(self, in_ch: int, width: int, stride: int = 1) -> None:
        super().__init__()
        out_ch = width * self.expansion
        self.conv1 = nn.Conv2d(in_ch, width, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(width)
        self.conv2 = nn.Conv2d(width, width, 3, stride, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(width)
        self.conv3 = nn.Conv2d(width, out_ch, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(out_ch)
        self.relu = nn.ReLU(inplace=True)
        self.shortcut = _shortcut(in_ch, out_ch, stride)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.relu(self.bn1(self.conv1(x)))
        y = self.relu(self.bn2(self.conv2(y)))
        y = self.bn3(self.conv3(y))
        return self.relu(y + self.shortcut(x))


def _shortcut(in_ch: int, out_ch: int, stride: int) -> nn.Module:
    if stride == 1 and in_ch == out_ch:
        return nn.Identity()
    return nn.Sequential(nn.Conv2d(in_ch, out_ch, 1, stride, bias=False), nn.BatchNorm2d(out_ch))


class ResNetEncoder(nn.Module):
    """A ResNet trunk returning its five feature maps.

    Args:
        depth: 18 or 50.
        in_channels: channels of the input tensor.
        base_width: width of the stem and of the first stage (64 in the standard networks).

    ``forward(x (B,in_channels,H,W)) -> [f1, f2, f3, f4, f5]`` at strides 2, 4, 8, 16, 32 with
    ``self.channels`` channels each (ResNet-18/64: 64, 64, 128, 256, 512; ResNet-50/64: 64, 256, 512,
    1024, 2048).
    """

    def __init__(self, depth: int = 18, in_channels: int = 3, base_width: int = 64) -> None:
        super().__init__()
        if depth not in STAGE_BLOCKS:
            raise ValueError(f"ResNet depth must be one of {sorted(STAGE_BLOCKS)}, got {depth}")
        block = BasicBlock if depth == 18 else Bottleneck
        self.stem = nn.Sequential(
            nn.Conv2d(in_channels, base_width, 7, 2, 3, bias=False),
            nn.BatchNorm2d(base_width),
            nn.ReLU(inplace=True),
        )
        self.pool = nn.MaxPool2d(3, 2, 1)
        stages = []
        in_ch = base_width
        channels = [base_width]
        for i, n_blocks in enumerate(STAGE_BLOCKS[depth]):
            width = base_width * 2**i
            blocks = []
            for j in range(n_blocks):
                blocks.append(block(in_ch, width, stride=2 if (j == 0 and i > 0) else 1))
                in_ch = width * block.expansion
            stages.append(nn.Sequential(*blocks))
            channels.append(in_ch)
        self.stages = nn.ModuleList(stages)
        self.channels = channels
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
        for m in self.modules():  # start each residual branch near identity (zero-init the last BN)
            if isinstance(m, BasicBlock):
                nn.init.zeros_(m.bn2.weight)
            elif isinstance(m, Bottleneck):
                nn.init.zeros_(m.bn3.weight)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        features = [self.stem(x)]
        y = self.pool(features[0])
        for stage in self.stages:
            y = stage(y)
            features.append(y)
        return features
