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
"""

from __future__ import annotations

import math

import torch
from torch import nn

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
    """DF-Groups ``(B,N,4,H,W)`` -> poses ``(B,N,6)`` of ``T_t_t1`` for each group.

    Args:
        encoder_depth, encoder_width: the ResNet of the TAPE-Encoder (50 and 64 in the paper).
        d_model: embedding size (512).
        heads, d_k, d_v: attention heads and their sizes (2, 256, 256).
        d_ff: hidden channels of the FFN.
        dropout: dropout rate (0.1).
        rotation_scale, translation_scale: output scaling (radians, metres), as in the Pose Estimator.
    """

    def __init__(self, encoder_depth: int = 50, encoder_width: int = 64, d_model: int = 512, heads: int = 2,
                 d_k: int = 256, d_v: int = 256, d_ff: int = 2048, dropout: float = 0.1,
                 rotation_scale: float = 0.1, translation_scale: float = 1.0) -> None:
        super().__init__()
        if heads * d_v != d_model:
            raise ValueError(f"TAPE concatenates its heads into F: heads*d_v ({heads}*{d_v}) must equal "
                             f"d_model ({d_model})")
        self.encoder = ResNetEncoder(encoder_depth, DF_GROUP_CHANNELS, encoder_width)
        enc_ch = self.encoder.channels[-1]
        self.embed = nn.Identity() if enc_ch == d_model else nn.Linear(enc_ch, d_model)
        self.heads, self.d_k, self.d_v, self.d_model = heads, d_k, d_v, d_model
        self.w_q = nn.Linear(d_model, heads * d_k, bias=False)
        self.w_k = nn.Linear(d_model, heads * d_k, bias=False)
        self.w_v = nn.Linear(d_model, heads * d_v, bias=False)
        self.dropout = nn.Dropout(dropout)
        self.norm_attention = nn.LayerNorm(d_model)
        self.ffn = nn.Sequential(nn.Conv1d(d_model, d_ff, 1), nn.ReLU(inplace=True), nn.Conv1d(d_ff, d_model, 1))
        self.norm_ffn = nn.LayerNorm(d_model)
        self.out = nn.Conv1d(d_model, 6, 1)
        nn.init.normal_(self.out.weight, std=1e-3)
        nn.init.zeros_(self.out.bias)
        self.register_buffer("output_scale", torch.tensor([rotation_scale] * 3 + [translation_scale] * 3),
                             persistent=False)

    def embeddings(self, df_groups: torch.Tensor) -> torch.Tensor:
        """TAPE-Encoder: ``(B,N,4,H,W) -> F (B,N,d_model)`` including the position encoding."""
        b, n = df_groups.shape[:2]
        features = self.encoder(df_groups.flatten(0, 1))[-1]
        pooled = features.mean(dim=(2, 3)).reshape(b, n, -1)
        embedded = self.embed(pooled)
        return embedded + sinusoidal_position_encoding(n, self.d_model, embedded)

    def forward(self, df_groups: torch.Tensor) -> torch.Tensor:
        if df_groups.ndim != 5 or df_groups.shape[2] != DF_GROUP_CHANNELS:
            raise ValueError(f"TAPE expects DF-Groups (B,N,4,H,W), got {tuple(df_groups.shape)}")
        f = self.embeddings(df_groups)
        b, n, _ = f.shape
        q = self.w_q(f).reshape(b, n, self.heads, self.d_k).transpose(1, 2)
        k = self.w_k(f).reshape(b, n, self.heads, self.d_k).transpose(1, 2)
        v = self.w_v(f).reshape(b, n, self.heads, self.d_v).transpose(1, 2)
        attention = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(self.d_k), dim=-1)
        heads = (attention @ v).transpose(1, 2).reshape(b, n, self.heads * self.d_v)
        q_prime = self.norm_attention(f + self.dropout(heads))
        ffn = self.ffn(q_prime.transpose(1, 2)).transpose(1, 2)
        x = self.norm_ffn(q_prime + self.dropout(ffn))
        poses = self.out(x.transpose(1, 2)).transpose(1, 2)
        return poses * self.output_scale.to(poses.dtype)
