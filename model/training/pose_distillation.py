"""Pose distillation: F2FPE's encoder and pose estimator fitted to the pose hints alone (beyond the paper).

Training the whole framework costs 1.3 to 2 s a step on the 2-core CPU, most of it DepthNet, the Final Flow
Generator and the image syntheses, and the pose hints (:mod:`model.training.pose_hints`) then add one more
term among many. F2FPE's pose, though, reads only the IFG's flow and the intrinsics: with DIS as the IFG (no
weights) the flow of every training pair can be computed once and cached, and the encoder and pose estimator
trained on the hints by themselves: a step of 32 pairs takes about 0.25 s on that CPU, a tenth of a framework
step's cost per pair (1.3 to 2 s for 16 pairs, both directions of 4 windows of 3 frames). DepthNet, the IFG
and the Final Flow Generator keep the starting checkpoint's weights (the FFG then reads features the encoder
has moved away from; only training uses its flow).

Each sample is one stored pair, in one of four forms drawn at random:
  * forward: the IFG flow ``F_{t->t+1}`` and the hint ``T_t_t1``;
  * backward: ``F_{t+1->t}`` and ``inv(T_t_t1)``;
  * either of them mirrored (``x -> -x``, probability ``mirror_prob``): the flow flipped left to right with
    its horizontal component negated, the intrinsics ``cx' = W - 1 - cx`` and the motion ``M T M``
    (:func:`model.mirror.mirrored_motion_from_left` with no baseline: the left camera in a mirror).
Pairs without a hint (NaN) are never drawn. The loss is :func:`model.training.objective.pose_hint_term`.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field

from model.atomic import atomic_write_text
from model.checkpoint import checkpoint_config, load_state_strict, read_checkpoint, save_checkpoint
from model.errors import InputError
from model.geometry import se3_inverse
from model.mirror import mirrored_intrinsics, mirrored_motion_from_left
from model.networks.framework import VOFramework
from model.sequence import StereoSequence
from model.training.config import TrainConfig
from model.training.data import FrameStore, cached_array
from model.training.objective import pose_errors, pose_hint_term
from model.training.weight_average import WeightAverage

FLOWS_VERSION = 1
"""Bumped whenever the cached flows of a sequence would change; part of their cache file's name."""


class DistillationConfig(BaseModel):
    """Settings of a pose distillation run (saved in its checkpoints' ``info``).

    Attributes:
        steps: optimiser steps.
        batch_size: pairs per step.
        lr: Adam's learning rate, halved ``halvings`` times at even intervals.
        halvings: how many times the learning rate halves over the run.
        rotation_m_per_rad: the hint term's rotation weight, metres per radian.
        mirror_prob: the share of mirrored samples.
        weight_average: decay of the moving average of the weights written to ``average.ckpt``.
        seed: seeds the sampler and torch.
        log_every: steps between rows of ``distil_log.jsonl``.
    """

    model_config = ConfigDict(extra="forbid")

    steps: int = Field(4000, ge=1)
    batch_size: int = Field(32, ge=1)
    lr: float = Field(1e-4, gt=0.0)
    halvings: int = Field(3, ge=0)
    rotation_m_per_rad: float = Field(100.0, gt=0.0)
    mirror_prob: float = Field(0.5, ge=0.0, le=1.0)
    weight_average: float = Field(0.999, ge=0.0, lt=1.0)
    seed: int = 0
    log_every: int = Field(100, ge=1)


def pair_flows(ifg: torch.nn.Module, store: FrameStore, batch_size: int = 16) -> np.ndarray:
    """The IFG's flows of every consecutive pair of ``store``'s left frames, both ways.

    Returns:
        ``(n-1,2,2,H,W)`` float16 pixels: ``[k,0]`` is ``F_{t->t+1}`` and ``[k,1]`` is ``F_{t+1->t}`` of
        pair ``k``; read from (and written to) the store's cache when it has one.
    """
    path = None
    if store.cache_prefix is not None:
        path = store.cache_prefix.with_name(f"{store.cache_prefix.name}-{_ifg_key(ifg)}-flows-v{FLOWS_VERSION}.npy")
    lefts = store.frames[:, 0]
    n = len(store)

    def compute() -> np.ndarray:
        out = np.empty((n - 1, 2, 2) + lefts.shape[1:3], dtype=np.float16)
        for start in range(0, n - 1, batch_size):
            stop = min(start + batch_size, n - 1)
            a = torch.from_numpy(np.array(lefts[start:stop])).permute(0, 3, 1, 2).float() / 255.0
            b = torch.from_numpy(np.array(lefts[start + 1:stop + 1])).permute(0, 3, 1, 2).float() / 255.0
            with torch.no_grad():
                out[start:stop, 0] = ifg(a, b).numpy()
                out[start:stop, 1] = ifg(b, a).numpy()
        return out

    flows = cached_array(path, compute)
    if flows.shape != (n - 1, 2, 2) + lefts.shape[1:3]:
        raise InputError(f"sequence {store.name!r}: cached flows {path} hold {flows.shape[0]} pairs for {n} frames",
                         code="bad_cache")
    return flows


def _ifg_key(ifg: torch.nn.Module) -> str:
    """A file-name-safe description of a weightless IFG (DIS): its preset, upsampling and passes."""
    return f"{type(ifg).__name__}-{getattr(ifg, 'preset', '')}-u{getattr(ifg, 'upsample', 1)}-p{getattr(ifg, 'passes', 1)}"


@dataclass
class DistillationPairs:
    """Every hinted pair of some frame stores, with its two flows, as tensors on the CPU.

    Attributes:
        flows: ``(P,2,2,H,W)`` float16 pixels, ``[p,0]`` forward and ``[p,1]`` backward (see :func:`pair_flows`).
        K: ``(P,3,3)`` float64 intrinsics at the flows' size, pixels.
        T_hint: ``(P,4,4)`` float64 hinted ``T_t_t1``, metres.
        T_gt: ``(P,4,4)`` float64 ground-truth ``T_t_t1`` (NaN where a store has none), for the log only.
    """

    flows: torch.Tensor
    K: np.ndarray
    T_hint: np.ndarray
    T_gt: np.ndarray

    def __len__(self) -> int:
        return len(self.flows)

    @classmethod
    def from_stores(cls, stores: Sequence[FrameStore], flows: Sequence[np.ndarray]) -> "DistillationPairs":
        """The hinted pairs of ``stores`` (each with ``pose_hints``) and their :func:`pair_flows` output."""
        kept_flows, Ks, hints, truths = [], [], [], []
        for store, store_flows in zip(stores, flows):
            if store.pose_hints is None:
                raise ValueError(f"frame store {store.name!r} has no pose hints")
            hinted = np.isfinite(store.pose_hints).reshape(len(store.pose_hints), -1).all(axis=1)
            kept_flows.append(torch.from_numpy(np.asarray(store_flows)[hinted]))
            Ks.append(np.repeat(store.calibration.K[None], hinted.sum(), axis=0))
            hints.append(np.asarray(store.pose_hints)[hinted])
            T_gt = store.T_gt if store.T_gt is not None else np.full((len(store) - 1, 4, 4), np.nan)
            truths.append(np.asarray(T_gt)[hinted])
        return cls(torch.cat(kept_flows), np.concatenate(Ks), np.concatenate(hints), np.concatenate(truths))

    def samples(self, picks: np.ndarray, backward: np.ndarray, mirrored: np.ndarray
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The network inputs and targets of pairs ``picks (B,)`` in the forms ``backward``/``mirrored`` (bool
        ``(B,)``): flows ``(B,2,H,W)`` float32 pixels, ``K (B,3,3)`` and hinted ``T (B,4,4)`` float32."""
        flow = self.flows[torch.from_numpy(picks), torch.from_numpy(backward.astype(np.int64))].float()
        K = self.K[picks].copy()
        T = self.T_hint[picks].copy()
        T[backward] = se3_inverse(T[backward])
        width = flow.shape[-1]
        if mirrored.any():
            m = torch.from_numpy(mirrored)
            flipped = flow[m].flip(-1)
            flipped[:, 0] = -flipped[:, 0]
            flow[m] = flipped
            for i in np.flatnonzero(mirrored):
                K[i] = mirrored_intrinsics(K[i], width)
            T[mirrored] = mirrored_motion_from_left(T[mirrored], 0.0)
        return flow, torch.from_numpy(K).float(), torch.from_numpy(T).float()


@dataclass
class DistillationResult:
    """Where :func:`distil_pose` wrote its checkpoints and log, and its last logged row."""

    last: Path
    average: Path
    log: Path
    last_row: dict


def distil_pose(net: VOFramework, train_config: TrainConfig, pairs: DistillationPairs, out_dir: str | Path,
                config: DistillationConfig = DistillationConfig(), monitor: DistillationPairs | None = None,
                info: dict | None = None, on_step: Callable[[int, int], None] | None = None) -> DistillationResult:
    """Fit ``net``'s F2FPE encoder and pose estimator to ``pairs``' hints (everything else is left as it is).

    Writes ``last.ckpt`` (the iterate) and ``average.ckpt`` (the moving average of the weights) to ``out_dir``
    with ``train_config`` as their config, ``config`` in their ``info`` and the distillation's step count as
    their step (``info["start_step"]``, when given, holds the framework's training steps), and one ``distil_log.jsonl`` row
    every ``config.log_every`` steps: the training term, and on ``monitor`` (pairs of drives kept out, forward
    and unmirrored; the iterate's weights) the mean hint error and, where known, the ground-truth error; with
    a monitor, a first row (step 0) scores the starting weights.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    pose_net = net.pose_net
    trained = [*pose_net.encoder.parameters(), *pose_net.pose_estimator.parameters()]
    for p in net.parameters():
        p.requires_grad_(False)
    for p in trained:
        p.requires_grad_(True)
    optimizer = torch.optim.Adam(trained, lr=config.lr)
    average = WeightAverage(net, config.weight_average)
    log_path = out / "distil_log.jsonl"
    log_path.unlink(missing_ok=True)
    atomic_write_text(out / "distil_config.json", config.model_dump_json(indent=2))
    interval = config.steps / (config.halvings + 1)
    row: dict = {}
    if monitor is not None:  # the starting point
        row = {"step": 0, "lr": config.lr, **monitor_errors(net, monitor, config.rotation_m_per_rad)}
        _append_row(log_path, row)
    t_last = time.perf_counter()
    net.train()
    for step in range(config.steps):
        lr = config.lr * 0.5 ** int(step / interval)
        for group in optimizer.param_groups:
            group["lr"] = lr
        picks = rng.integers(0, len(pairs), size=config.batch_size)
        backward = rng.random(config.batch_size) < 0.5
        mirrored = rng.random(config.batch_size) < config.mirror_prob
        flow, K, T_hint = pairs.samples(picks, backward, mirrored)
        pose = pose_net.pose_from_flow(flow, K)
        loss = pose_hint_term(pose, T_hint, config.rotation_m_per_rad)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        average.update()
        done = step + 1
        if done % config.log_every == 0 or done == config.steps:
            now = time.perf_counter()
            row = {"step": done, "lr": lr, "pose_hints": loss.item(),
                   "steps_per_s": config.log_every / max(now - t_last, 1e-9)}
            if monitor is not None:
                row.update(monitor_errors(net, monitor, config.rotation_m_per_rad))
                net.train()
            _append_row(log_path, row)
            t_last = time.perf_counter()
        if on_step is not None:
            on_step(done, config.steps)
    run_info = dict(info or {}, distillation=config.model_dump(mode="json"))
    save_checkpoint(out / "last.ckpt", net, train_config, config.steps, info=run_info)
    save_checkpoint(out / "average.ckpt", net, train_config, config.steps, weights=average.state,
                    info=dict(run_info, weight_average_updates=average.updates))
    return DistillationResult(out / "last.ckpt", out / "average.ckpt", log_path, row)


def _append_row(path: Path, row: dict) -> None:
    """Append ``row`` to the JSON-lines log at ``path``."""
    with open(path, "a") as fh:
        fh.write(json.dumps(row) + "\n")


@torch.no_grad()
def monitor_errors(net: VOFramework, pairs: DistillationPairs, rotation_m_per_rad: float,
                   batch_size: int = 128) -> dict[str, float]:
    """``net``'s forward poses on ``pairs`` (unmirrored): the hint term, and the mean translation (m) and
    rotation (deg) error against the hints and, where every pair has one, against the ground truth."""
    net.eval()
    poses = []
    everything = np.arange(len(pairs))
    no = np.zeros(len(pairs), dtype=bool)
    for start in range(0, len(pairs), batch_size):
        rows = everything[start:start + batch_size]
        flow, K, _ = pairs.samples(rows, no[rows], no[rows])
        poses.append(net.pose_net.pose_from_flow(flow, K))
    pose = torch.cat(poses)
    errors = {"monitor_pose_hints": float(pose_hint_term(pose, torch.from_numpy(pairs.T_hint).float(),
                                                         rotation_m_per_rad))}
    for name, T_ref in (("hint", pairs.T_hint), ("truth", pairs.T_gt)):
        if not np.isfinite(T_ref).all():
            continue
        measured = pose_errors(pose[None], torch.from_numpy(T_ref)[None])
        errors[f"monitor_{name}_translation_m"] = measured["translation_error_m"]
        errors[f"monitor_{name}_rotation_deg"] = measured["rotation_error_deg"]
    return errors


def distillation_pairs(ifg: torch.nn.Module, sequences: Sequence[StereoSequence], height: int, width: int,
                       cache_dir: str | Path | None = None,
                       progress: Callable[[str, int, int], None] | None = None) -> DistillationPairs:
    """The hinted pairs of ``sequences`` at ``height x width``: frames, pose hints (the classical estimator's
    pass) and the IFG's flows, each read from (or written to) ``cache_dir`` when given. ``progress(what,
    done, total)`` hears of every sequence."""
    stores, flows = [], []
    for k, sequence in enumerate(sequences):
        store = FrameStore.from_sequence(sequence, height, width, cache_dir, with_pose_hints=True)
        stores.append(store)
        flows.append(pair_flows(ifg, store))
        if progress is not None:
            progress("sequences", k + 1, len(sequences))
    return DistillationPairs.from_stores(stores, flows)


def distil_checkpoint(checkpoint: str | Path, sequences: Sequence[StereoSequence], out_dir: str | Path,
                      config: DistillationConfig = DistillationConfig(),
                      monitor_sequences: Sequence[StereoSequence] = (), cache_dir: str | Path | None = None,
                      progress: Callable[[str, int, int], None] | None = None) -> DistillationResult:
    """:func:`distil_pose` from a trained checkpoint (its DepthNet, IFG, FFG and TAPE carried over) on
    ``sequences``, watched on ``monitor_sequences``; the checkpoint must use a weightless IFG (DIS), whose
    flows do not change while the encoder learns.

    A start that was itself distilled continues the chain: ``info["start_step"]`` keeps the framework's
    training steps, and ``info["earlier_distillations"]`` lists the settings of every distillation before this
    one, first to last."""
    payload = read_checkpoint(checkpoint)
    train_config = checkpoint_config(payload, checkpoint)
    model_cfg = train_config.model
    if model_cfg.ifg.kind != "dis" or not model_cfg.uses_ifg:
        raise InputError(f"{checkpoint}: pose distillation caches the IFG's flows and needs the DIS IFG, "
                         f"this model has ablation {model_cfg.ablation!r} with IFG {model_cfg.ifg.kind!r}",
                         code="bad_checkpoint")
    net = VOFramework(model_cfg)
    load_state_strict(net, payload["state_dict"], str(checkpoint))
    ifg = net.pose_net.ifg
    h, w = model_cfg.height, model_cfg.width
    pairs = distillation_pairs(ifg, sequences, h, w, cache_dir, progress)
    monitor = distillation_pairs(ifg, monitor_sequences, h, w, cache_dir) if monitor_sequences else None
    info = {"start": str(checkpoint), "start_step": int(payload.get("step", 0)),
            "sequences": [s.name for s in sequences], "monitor_sequences": [s.name for s in monitor_sequences]}
    start_info = payload.get("info") or {}
    if "distillation" in start_info:
        info["start_step"] = int(start_info.get("start_step", 0))
        info["earlier_distillations"] = [*start_info.get("earlier_distillations", []), start_info["distillation"]]
    on_step = None if progress is None else (lambda done, total: progress("steps", done, total))
    return distil_pose(net, train_config, pairs, out_dir, config, monitor, info, on_step)
