"""The trainer: staged self-supervised training of the framework, with logs, checkpoints and resume.

``Trainer(config, sequences, out_dir).run()`` trains for ``config.steps`` steps:

* data: any :class:`~model.sequence.StereoSequence` (KITTI layouts and logs via
  :func:`model.data.open_sequence`, synthetic ones via :mod:`model.synthetic`), resized once into
  :class:`~model.training.data.FrameStore`\\ s;
* schedule: :class:`~model.training.schedule.StagedSchedule` (DepthNet first, then everything; the rate
  halves every fifth of a stage; ``l_pc`` ramps up over ``pc_warmup_fraction`` of stage 2);
* ablations: ``config.model.ablation`` / ``config.model.tape`` / ``config.loss.pose_consistency``;
* device: CPU, or CUDA with bf16 autocast (``config.amp``); every random source is seeded;
* outputs in ``out_dir``: ``config.json``, ``last.ckpt`` (every ``checkpoint_every`` steps and at the end,
  with optimiser and RNG state), ``average.ckpt`` beside it when ``config.weight_average`` is set (the
  moving average of the weights, a checkpoint like any other) and ``train_log.jsonl`` (one JSON object per
  logged step: step, stage, lr, every loss term, pose errors against ground truth when the data has it,
  throughput).
* resume: ``run(resume=path)`` continues from a checkpoint's step with its config, optimiser and RNG state.
"""

from __future__ import annotations

import json
import random
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from model.atomic import atomic_write_text
from model.checkpoint import checkpoint_config, load_state_strict, read_checkpoint, save_checkpoint
from model.errors import InputError
from model.networks.framework import VOFramework
from model.sequence import StereoSequence
from model.training.config import TrainConfig
from model.training.data import FrameStore, WindowSampler
from model.training.objective import framework_losses, pose_errors
from model.training.schedule import StagedSchedule
from model.training.weight_average import WeightAverage

CHECKPOINT_NAME = "last.ckpt"
AVERAGE_NAME = "average.ckpt"
CONFIG_NAME = "config.json"
LOG_NAME = "train_log.jsonl"


def resolve_device(device: str = "auto") -> torch.device:
    """``auto`` -> CUDA when available, else CPU; otherwise the named device."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


def seed_everything(seed: int) -> None:
    """Seed Python's, numpy's and torch's (CPU and CUDA) global generators."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def optimisation_step(net: VOFramework, batch, config: TrainConfig, stage: str, pc_factor: float,
                      optimizer: torch.optim.Optimizer, params: list[torch.nn.Parameter], use_amp: bool):
    """One optimiser step on ``batch``: the losses of ``stage`` (bf16 autocast when ``use_amp``), backward,
    gradient clipping at ``config.optim.grad_clip`` (:func:`clip_gradients`), update. Returns the
    :class:`ObjectiveOutput`, its terms with each network's gradient norm before clipping
    (``grad_norm_depth_net`` ...)."""
    device_type = batch.left.device.type
    with torch.autocast(device_type=device_type, dtype=torch.bfloat16, enabled=use_amp):
        out = framework_losses(net, batch, config.loss, stage, pc_factor)
    optimizer.zero_grad(set_to_none=True)
    out.total.backward()
    if config.optim.grad_clip:
        norms = clip_gradients(net, params, config.optim.grad_clip, config.optim.grad_clip_per_network)
        out.terms.update({f"grad_norm_{name}": norm for name, norm in norms.items()})
    optimizer.step()
    return out


def clip_gradients(net: VOFramework, params: list[torch.nn.Parameter], max_norm: float,
                   per_network: bool) -> dict[str, float]:
    """Scale the gradients of ``params`` so that their L2 norm is at most ``max_norm``: of all of them
    together, or (``per_network``) of each top-level network of ``net`` on its own.

    Returns each network's gradient norm before clipping, keyed by its name (``depth_net``, ``pose_net``,
    ``tape``), for the networks that have a gradient among ``params``.
    """
    wanted = {id(p) for p in params}
    groups = {name: [p for p in network.parameters() if id(p) in wanted and p.grad is not None]
              for name, network in net.named_children()}
    groups = {name: group for name, group in groups.items() if group}
    norms = {name: torch.nn.utils.get_total_norm([p.grad for p in group]) for name, group in groups.items()}
    if per_network:
        for name, group in groups.items():
            torch.nn.utils.clip_grads_with_norm_(group, max_norm, norms[name])
    else:
        # Its own norm over ``params``, not one built from ``norms``: that would round differently from the
        # runs that made the shipped checkpoint, which clipped exactly this way.
        torch.nn.utils.clip_grad_norm_(params, max_norm)
    return {name: float(norm) for name, norm in norms.items()}


@dataclass
class TrainResult:
    """Where a run left its outputs and how it ended."""

    checkpoint: Path
    log: Path
    steps: int
    last_terms: dict[str, float] = field(default_factory=dict)


class Trainer:
    """Trains a :class:`VOFramework` on stereo sequences.

    Args:
        config: the run's configuration (replaced by the checkpoint's own when resuming).
        sequences: training sequences (with or without ground truth; it is only logged).
        out_dir: where ``config.json``, ``last.ckpt`` and ``train_log.jsonl`` go.
        device: ``auto``, ``cpu``, ``cuda``, ``cuda:1`` ...
        cache_dir: where frame stores are memory-mapped (``None``: in memory).
        on_step: called after each step with ``(step + 1, total_steps, terms)`` (progress bars).
    """

    def __init__(self, config: TrainConfig, sequences: Sequence[StereoSequence], out_dir: str | Path,
                 device: str = "auto", cache_dir: str | Path | None = None,
                 on_step: Callable[[int, int, dict[str, float]], None] | None = None) -> None:
        self.config = config
        self.sequences = list(sequences)
        self.out_dir = Path(out_dir)
        self.device = resolve_device(device)
        self.cache_dir = cache_dir
        self.on_step = on_step

    @property
    def checkpoint_path(self) -> Path:
        return self.out_dir / CHECKPOINT_NAME

    def run(self, resume: str | Path | None = None, steps: int | None = None) -> TrainResult:
        """Train until ``steps`` (default ``config.steps``) total steps; ``resume`` continues a checkpoint."""
        payload = None
        if resume is not None:
            payload = read_checkpoint(resume)
            self.config = checkpoint_config(payload, resume)
        if steps is not None:
            self.config = self.config.model_copy(update={"steps": int(steps)})
        cfg = self.config
        seed_everything(cfg.seed)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        atomic_write_text(self.out_dir / CONFIG_NAME, cfg.to_json())

        stores = [FrameStore.from_sequence(seq, cfg.model.height, cfg.model.width, self.cache_dir,
                                           with_hints=cfg.loss.stereo_hints > 0.0 or cfg.loss.pose_depth_from_hints,
                                           with_pose_hints=cfg.loss.pose_hints > 0.0)
                  for seq in self.sequences]
        sampler = WindowSampler(stores, cfg.data, seed=cfg.seed)
        net = VOFramework(cfg.model).to(self.device)
        params = [p for p in net.parameters() if p.requires_grad]
        optimizer = torch.optim.Adam(params, lr=cfg.optim.lr, betas=cfg.optim.betas,
                                     weight_decay=cfg.optim.weight_decay)
        average = WeightAverage(net, cfg.weight_average) if cfg.weight_average is not None else None
        start = 0
        if payload is not None:
            load_state_strict(net, payload["state_dict"], str(resume))
            if average is not None:
                if "weight_average" not in payload:
                    raise InputError(f"{resume}: the config asks for a weight average and the checkpoint has none",
                                     code="bad_checkpoint")
                average.load_state_dict(payload["weight_average"])
            if payload.get("optimizer"):
                optimizer.load_state_dict(payload["optimizer"])
            start = int(payload["step"])
            self._restore_rng(payload.get("rng"), sampler)
        schedule = StagedSchedule.from_fraction(cfg.steps, cfg.depth_fraction, cfg.optim.lr, cfg.optim.halvings,
                                                cfg.pc_warmup_fraction)
        use_amp = cfg.amp and self.device.type == "cuda"
        log_path = self.out_dir / LOG_NAME
        net.train()
        terms: dict[str, float] = {}
        t_last, steps_since_log = time.perf_counter(), 0
        for step in range(start, cfg.steps):
            stage = schedule.stage(step)
            lr = schedule.learning_rate(step)
            pc_factor = schedule.pose_consistency_factor(step)
            for group in optimizer.param_groups:
                group["lr"] = lr
            batch = sampler.sample(cfg.data.batch_size).to(self.device)
            out = optimisation_step(net, batch, cfg, stage, pc_factor, optimizer, params, use_amp)
            if average is not None:
                average.update()
            terms = dict(out.terms)
            if out.poses is not None and batch.T_gt is not None:
                terms.update(pose_errors(out.poses.cpu(), batch.T_gt.cpu()))
            steps_since_log += 1
            done = step + 1
            if done % cfg.log_every == 0 or done == cfg.steps:
                now = time.perf_counter()
                record = {"step": done, "stage": stage, "lr": lr, "pc_factor": pc_factor, **terms,
                          "steps_per_s": steps_since_log / max(now - t_last, 1e-9)}
                with open(log_path, "a") as fh:
                    fh.write(json.dumps(record) + "\n")
                t_last, steps_since_log = now, 0
            if done % cfg.checkpoint_every == 0 or done == cfg.steps:
                self._save(net, optimizer, sampler, done, average)
            if self.on_step:
                self.on_step(done, cfg.steps, terms)
        if start >= cfg.steps and not self.checkpoint_path.exists():
            self._save(net, optimizer, sampler, start, average)
        return TrainResult(self.checkpoint_path, log_path, max(start, cfg.steps), terms)

    def _save(self, net: VOFramework, optimizer: torch.optim.Optimizer, sampler: WindowSampler, step: int,
              average: WeightAverage | None) -> None:
        rng = {"torch": torch.get_rng_state(), "numpy_sampler": sampler.rng.bit_generator.state,
               "python": list(random.getstate()[1])}
        if torch.cuda.is_available():
            rng["cuda"] = torch.cuda.get_rng_state_all()
        info = {"device": str(self.device), "sequences": [s.name for s in self.sequences]}
        extra = None
        if average is not None:
            extra = {"weight_average": average.state_dict()}
            save_checkpoint(self.out_dir / AVERAGE_NAME, net, self.config, step, weights=average.state,
                            info=dict(info, weight_average_updates=average.updates))
        save_checkpoint(self.checkpoint_path, net, self.config, step, optimizer.state_dict(), rng, info=info,
                        extra=extra)

    @staticmethod
    def _restore_rng(rng: dict | None, sampler: WindowSampler) -> None:
        if not rng:
            return
        torch.set_rng_state(rng["torch"])
        sampler.rng.bit_generator.state = rng["numpy_sampler"]
        if "cuda" in rng and torch.cuda.is_available():
            torch.cuda.set_rng_state_all(rng["cuda"])
        random.setstate((3, tuple(rng["python"]), None))
