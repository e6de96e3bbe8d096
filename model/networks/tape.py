"""TAPE, the Transformer-based Auxiliary Pose Estimator of the seed paper (section 3.2).

TAPE "translates" the DF-Groups of a short window into the window's relative poses, one pose per group.
A DF-Group for the pair (t, t+1) stacks four channels: the inverse depth of frame t, the inverse depth of
frame t+1 and the optical flow ``F_{t->t+1}`` (2 channels). Stages:

  * TAPE-Encoder: a ResNet (ResNet-50 in the paper) over each DF-Group, spatial average pooling, and a
    linear projection to ``d_model`` (= 512) where the ResNet's width differs; a sinusoidal position
    encoding over the window position is added, giving ``F`` ``(B,N,d_model)``.
  * TAPE-Decoder: ``heads`` (2) attention heads on learned projections ``Q, K, V`` of sizes
    ``(d_k, d_k, d_v)`` = (256, 256, 256); ``Head_i = softmax(Q K^T / sqrt(d_k)) V``;
    ``q' = LN(F + Dropout(Concat(Head_i)))`` (the paper has no output projection, so ``heads * d_v`` must
    equal ``d_model``); ``T' = Conv1D(LN(q' + Dropout(FFN(q'))))`` where FFN is two kernel-1 convolutions
    with a ReLU between and the final Conv1D (kernel 1) maps ``d_model`` to the 6-vector.

Output ``(B,N,6)``: for each group n, the vector ``[rx, ry, rz, tx, ty, tz]`` of ``T_t_t1`` of its pair
(the paper's ``T'_{1->0}, T'_{2->1}, ...``).

Two options beyond the paper, both off by default, tell the encoder where in the image each flow vector lies.
Driving forward, the flow points left on the image's left and right on its right, and a global average
cancels the two, so the paper's pooled vector carries the forward translation only through what the ResNet
learns of image positions (from its zero padding) and of the ground's flow below the horizon.
``coordinate_channels`` appends each pixel's normalised camera coordinates (from ``K``, as F2FPE's intrinsics
channels do), and ``pool_grid`` averages over a grid of cells in place of the whole map, concatenating the
cells before the projection to ``d_model``.

A third option beyond the paper, off by default: ``refines_pair_poses``. TAPE then reads the pair network's
poses of the window ``(B,N,6)`` (embedded by a linear layer and added to ``F``) and predicts a correction to
them: its output is those poses plus the decoder's vector, zero at initialisation. A TAPE trained from
scratch starts far worse than F2FPE and stays worse at the ``cpu`` budget, so it has little to teach; one that
starts from F2FPE's poses can only teach where the window's context improves on them. The training
objective passes the poses without gradient, so this path never trains the pair network.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from model.networks.f2fpe import intrinsics_grid
from model.networks.resnet import ResNetEncoder

DF_GROUP_CHANNELS = 4


def sinusoidal_position_encoding(length: int, d_model: int, like: torch.Tensor) -> torch.Tensor:
    """Vaswani et al.'s fixed encoding ``(length, d_model)``: sin on even, cos on odd channels."""
    position = torch.arange(length, device=like.device, dtype=torch.float32).unsqueeze(1)
    freq = torch.exp(torch.arange(0, d_model, 2, device=like.device, dtype=torch.float32)
                     * (-math.log(10000.0) / d_model))
    pe = torch.zeros(length, d_model, device=like.device, dtype=torch.float32)
    pe[:, 0::2] = torch.sin(position * freq)
    pe[:, 1::2] = torch.cos(position * freq)[:, : d_model // 2]
    return pe.to(like.dtype)


def make_df_groups(left_disparity: torch.Tensor, flow: torch.Tensor, max_disp: float,
                   flow_scale_px: float) -> torch.Tensor:
    """DF-Groups of a window: ``left_disparity (B,n,1,H,W)`` (width-normalised, DepthNet's left channel) and
    forward flows ``flow (B,n-1,2,H,W)`` pixels -> ``(B,n-1,4,H,W)``, each channel brought to about unit range
    (disparities divided by ``max_disp``, flows by ``flow_scale_px``)."""
    if left_disparity.ndim != 5 or flow.ndim != 5 or flow.shape[1] != left_disparity.shape[1] - 1:
        raise ValueError(f"DF-Groups need disparities (B,n,1,H,W) and flows (B,n-1,2,H,W), got "
                         f"{tuple(left_disparity.shape)} and {tuple(flow.shape)}")
    return torch.cat([left_disparity[:, :-1] / max_disp, left_disparity[:, 1:] / max_disp, flow / flow_scale_px],
                     dim=2)


class TAPE(nn.Module):
    """DF-Groups ``(B,N,4,H,W)`` (and, with coordinate channels, the window's ``K (B,3,3)`` at ``H x W``)
    -> poses ``(B,N,6)`` of ``T_t_t1`` for each group.

    Args:
        encoder_depth, encoder_width: the ResNet of the TAPE-Encoder (50 and 64 in the paper).
        d_model: embedding size (512).
        heads, d_k, d_v: attention heads and their sizes (2, 256, 256).
        d_ff: hidden channels of the FFN.
        dropout: dropout rate (0.1).
        rotation_scale, translation_scale: output scaling (radians, metres), as in the Pose Estimator.
        coordinate_channels: append normalised camera coordinates to each DF-Group (beyond the paper).
        pool_grid: rows and columns of the average pooling; ``(1, 1)`` is the paper's global average.
        refines_pair_poses: read the pair network's poses and predict a correction to them (beyond the paper).
    """

    def __init__(self, encoder_depth: int = 50, encoder_width: int = 64, d_model: int = 512, heads: int = 2,
                 d_k: int = 256, d_v: int = 256, d_ff: int = 2048, dropout: float = 0.1,
                 rotation_scale: float = 0.1, translation_scale: float = 1.0, coordinate_channels: bool = False,
                 pool_grid: tuple[int, int] = (1, 1), refines_pair_poses: bool = False) -> None:
        super().__init__()
        if heads * d_v != d_model:
            raise ValueError(f"TAPE concatenates its heads into F: heads*d_v ({heads}*{d_v}) must equal "
                             f"d_model ({d_model})")
        if len(pool_grid) != 2 or min(pool_grid) < 1:
            raise ValueError(f"TAPE's pool grid is (rows, columns), each at least 1, got {tuple(pool_grid)}")
        self.coordinate_channels = coordinate_channels
        self.pool_grid = (int(pool_grid[0]), int(pool_grid[1]))
        self.encoder = ResNetEncoder(encoder_depth, DF_GROUP_CHANNELS + (2 if coordinate_channels else 0),
                                     encoder_width)
        pooled_ch = self.encoder.channels[-1] * self.pool_grid[0] * self.pool_grid[1]
        self.embed = nn.Identity() if pooled_ch == d_model else nn.Linear(pooled_ch, d_model)
        self.heads, self.d_k, self.d_v, self.d_model = heads, d_k, d_v, d_model
        self.w_q = nn.Linear(d_model, heads * d_k, bias=False)
        self.w_k = nn.Linear(d_model, heads * d_k, bias=False)
        self.w_v = nn.Linear(d_model, heads * d_v, bias=False)
        self.dropout = nn.Dropout(dropout)
        self.norm_attention = nn.LayerNorm(d_model)
        self.ffn = nn.Sequential(nn.Conv1d(d_model, d_ff, 1), nn.ReLU(inplace=True), nn.Conv1d(d_ff, d_model, 1))
        self.norm_ffn = nn.LayerNorm(d_model)
        self.out = nn.Conv1d(d_model, 6, 1)
        if refines_pair_poses:  # starts exactly at the pair network's poses
            nn.init.zeros_(self.out.weight)
        else:
            nn.init.normal_(self.out.weight, std=1e-3)
        nn.init.zeros_(self.out.bias)
        self.pose_embed = nn.Linear(6, d_model) if refines_pair_poses else None
        self.register_buffer("output_scale", torch.tensor([rotation_scale] * 3 + [translation_scale] * 3),
                             persistent=False)

    @property
    def refines_pair_poses(self) -> bool:
        """Whether this TAPE reads the pair network's poses and predicts a correction to them."""
        return self.pose_embed is not None

    def embeddings(self, df_groups: torch.Tensor, K: torch.Tensor | None = None) -> torch.Tensor:
        """TAPE-Encoder: ``(B,N,4,H,W)`` (with ``K (B,3,3)``) ``-> F (B,N,d_model)`` including the position
        encoding."""
        b, n, _, h, w = df_groups.shape
        x = df_groups.flatten(0, 1)
        if self.coordinate_channels:
            if K is None or K.shape != (b, 3, 3):
                raise ValueError(f"this TAPE reads coordinate channels: pass the window's K (B,3,3) = ({b},3,3), "
                                 f"got {None if K is None else tuple(K.shape)}")
            coords = intrinsics_grid(K, h, w).to(x.dtype).repeat_interleave(n, 0)
            x = torch.cat([x, coords], dim=1)
        features = self.encoder(x)[-1]
        pooled = F.adaptive_avg_pool2d(features, self.pool_grid).reshape(b, n, -1)
        embedded = self.embed(pooled)
        return embedded + sinusoidal_position_encoding(n, self.d_model, embedded)

    def forward(self, df_groups: torch.Tensor, K: torch.Tensor | None = None,
                pair_poses: torch.Tensor | None = None) -> torch.Tensor:
        """Poses ``(B,N,6)`` of the groups; ``pair_poses (B,N,6)``, the pair network's, only with
        ``refines_pair_poses`` (and then required)."""
        if df_groups.ndim != 5 or df_groups.shape[2] != DF_GROUP_CHANNELS:
            raise ValueError(f"TAPE expects DF-Groups (B,N,4,H,W), got {tuple(df_groups.shape)}")
        f = self.embeddings(df_groups, K)
        b, n, _ = f.shape
        if self.refines_pair_poses:
            if pair_poses is None or pair_poses.shape != (b, n, 6):
                raise ValueError(f"this TAPE refines the pair network's poses: pass them as (B,N,6) = ({b},{n},6), "
                                 f"got {None if pair_poses is None else tuple(pair_poses.shape)}")
            f = f + self.pose_embed(pair_poses.to(f.dtype) / self.output_scale.to(f.dtype))
        elif pair_poses is not None:
            raise ValueError("this TAPE does not read the pair network's poses (refines_pair_poses is off)")
        q = self.w_q(f).reshape(b, n, self.heads, self.d_k).transpose(1, 2)
        k = self.w_k(f).reshape(b, n, self.heads, self.d_k).transpose(1, 2)
        v = self.w_v(f).reshape(b, n, self.heads, self.d_v).transpose(1, 2)
        attention = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(self.d_k), dim=-1)
        heads = (attention @ v).transpose(1, 2).reshape(b, n, self.heads * self.d_v)
        q_prime = self.norm_attention(f + self.dropout(heads))
        ffn = self.ffn(q_prime.transpose(1, 2)).transpose(1, 2)
        x = self.norm_ffn(q_prime + self.dropout(ffn))
        poses = self.out(x.transpose(1, 2)).transpose(1, 2) * self.output_scale.to(x.dtype)
        return poses if pair_poses is None else pair_poses.to(poses.dtype) + poses
