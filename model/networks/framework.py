"""The whole learned framework: DepthNet, the pair pose network (F2FPE or a Baseline variant) and TAPE.

:class:`VOFramework` builds the networks a :class:`~model.training.config.ModelConfig` describes. Its
state-dict keys are prefixed by part (``depth_net.``, ``pose_net.``, ``tape.``), so inference can build
only the parts it needs (``parts=("pose",)``) and load just their weights from a checkpoint.
"""

from __future__ import annotations

from collections.abc import Iterable

from torch import nn

from model.networks.baseline import Baseline
from model.networks.depth_net import DepthNet
from model.networks.dis_flow import DISFlow
from model.networks.f2fpe import F2FPE
from model.networks.pwc_net import PWCNet
from model.networks.tape import TAPE
from model.training.config import ModelConfig

PARTS = {"depth": "depth_net", "pose": "pose_net", "tape": "tape"}


def build_ifg(cfg: ModelConfig) -> nn.Module:
    """The initial flow generator of ``cfg`` (PWC-Net or DIS)."""
    ifg_cfg = cfg.ifg
    if ifg_cfg.kind == "dis":
        return DISFlow(ifg_cfg.dis_preset, ifg_cfg.dis_upsample, ifg_cfg.dis_passes)
    net = PWCNet(ifg_cfg.pwc_pyramid_widths, ifg_cfg.search_range, ifg_cfg.pwc_estimator_widths,
                 ifg_cfg.pwc_context_widths)
    if not ifg_cfg.trainable:
        net.requires_grad_(False)
    return net


def flow_scale_px(cfg: ModelConfig) -> float:
    """Pixels of flow that read as 1 at the encoder input (``flow_norm * width``)."""
    return cfg.pose.flow_norm * cfg.width


def build_pose_net(cfg: ModelConfig) -> nn.Module:
    """F2FPE (``f2fpe``, ``baseline+ifg``) or Baseline (``baseline``, ``baseline+ffg``) for ``cfg``."""
    p = cfg.pose
    common = dict(encoder_widths=p.encoder_widths, use_ffg=cfg.uses_ffg, flow_scale_px=flow_scale_px(cfg),
                  intrinsics_channels=p.intrinsics_channels, pool_grid=p.pool_grid, fc_hidden=p.fc_hidden,
                  rotation_scale=p.rotation_scale, translation_scale=p.translation_scale,
                  ffg_widths=p.ffg_widths)
    if cfg.uses_ifg:
        return F2FPE(build_ifg(cfg), **common)
    return Baseline(**common)


class VOFramework(nn.Module):
    """DepthNet + pose network + TAPE, as configured; ``parts`` picks which to build.

    Attributes:
        config: the :class:`ModelConfig`.
        depth_net: :class:`DepthNet` or ``None``.
        pose_net: :class:`F2FPE` / :class:`Baseline` or ``None``.
        tape: :class:`TAPE` or ``None`` (also ``None`` when ``config.tape`` is False).
    """

    def __init__(self, config: ModelConfig, parts: Iterable[str] = ("depth", "pose", "tape")) -> None:
        super().__init__()
        parts = set(parts)
        unknown = parts - set(PARTS)
        if unknown:
            raise ValueError(f"unknown framework parts {sorted(unknown)} (choose from {sorted(PARTS)})")
        self.config = config
        self.parts = frozenset(parts)
        d, t = config.depth, config.tape_net
        self.depth_net = (DepthNet(d.encoder_depth, d.encoder_width, d.decoder_widths, d.min_disp, d.max_disp)
                          if "depth" in parts else None)
        self.pose_net = build_pose_net(config) if "pose" in parts else None
        self.tape = (TAPE(t.encoder_depth, t.encoder_width, t.d_model, t.heads, t.d_k, t.d_v, t.d_ff, t.dropout,
                          config.pose.rotation_scale, config.pose.translation_scale, t.coordinate_channels,
                          t.pool_grid, t.refines_pair_poses)
                     if ("tape" in parts and config.tape) else None)

    @property
    def skipped_prefixes(self) -> tuple[str, ...]:
        """State-dict prefixes of the parts the caller chose not to build (their weights are not loaded)."""
        return tuple(f"{attr}." for part, attr in PARTS.items() if part not in self.parts)

    @property
    def built_prefixes(self) -> tuple[str, ...]:
        """State-dict prefixes of the parts that exist, e.g. ``("pose_net.",)``."""
        return tuple(f"{attr}." for attr in PARTS.values() if getattr(self, attr) is not None)

    def parameter_counts(self) -> dict[str, int]:
        """Parameters per built network (``depth_net``, ``pose_net`` and, inside it, ``ifg``; ``tape``)."""
        counts = {}
        for attr in PARTS.values():
            net = getattr(self, attr)
            if net is not None:
                counts[attr] = sum(p.numel() for p in net.parameters())
        if self.pose_net is not None and hasattr(self.pose_net, "ifg"):
            counts["ifg"] = sum(p.numel() for p in self.pose_net.ifg.parameters())
        return counts
