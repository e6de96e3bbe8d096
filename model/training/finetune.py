"""Fine-tuning: adapting a trained model to a new stereo rig and domain, self-supervised.

The seed paper pre-trains on KITTI and fine-tunes "on a few data (almost 20 %) of Malaga to adjust the scale
factor". :func:`finetune` does that on any :class:`~model.sequence.StereoSequence`:

* **frames**: :func:`select_snippets` picks ``fraction`` of each sequence (default 20 %) as evenly spread
  snippets of consecutive frames; only those frames are kept (resized to the network input), each snippet in
  its own :class:`~model.training.data.FrameStore`, so no training window spans two snippets. A streaming
  source is still decoded up to the last selected frame (frames in between are skipped, not kept); a source
  of unknown length is counted in one extra pass first.
* **geometry**: every store carries the sequence's own calibration scaled to the network input -- the new
  rig's intrinsics and stereo baseline. The stereo losses then fix metric depth for that rig, and the pose
  synthesis with that depth fixes the scale of the pose networks' translations.
* **stages**: first ``depth_fraction`` of the steps (default 2/3) train DepthNet alone with the stereo losses
  (the ``depth`` stage of :func:`~model.training.objective.framework_losses`), so its metric depth is that of
  the new rig; then the rest train the pose network (and TAPE when the checkpoint has one) on the full
  objective (stereo, pose, flow, TAPE and pose-consistency terms; the checkpoint's own
  :class:`~model.training.config.LossConfig` but for :data:`FINETUNE_LOSS_OVERRIDES`) with DepthNet frozen
  (eval mode, no gradients). The pose syntheses then teach the pose network translations at the scale the
  adapted depth fixes. ``l_pc`` is at full weight from the first pose step (both estimators are trained
  already). ``depth_fraction = 0`` trains all parts together from the first step instead.
* **no rigid-flow term**: the term beyond the paper (``LossConfig.rigid_flow``) is off while fine-tuning.
  It ties the translation to the IFG's flow, and DIS, the ``cpu`` preset's IFG, reads large flows short on
  the malaga-like rig (0.88 of the true flow above 10 px at 96x320, 0.95 on kitti-like drives: the near
  road and cars, the pixels that fix the translation).
* **learning rate**: Adam (the checkpoint's betas and weight decay, fresh moments); each stage starts at the
  checkpoint's base rate ``optim.lr`` and halves at its middle (:class:`StagedSchedule` with 2 periods). The
  base rate is what each training stage starts from; fine-tuning is a short warm restart, and halving it at
  mid-stage lets the second half settle instead of ending at the rate that moved the weights most.
* **weight averaging**: each stage keeps an exponential moving average of the weights it trains
  (:class:`~model.training.weight_average.WeightAverage`, decay :data:`WEIGHT_AVERAGE_DECAY`) and ends by
  loading it: DepthNet enters the pose stage with its averaged weights, and the checkpoint holds the pose
  network's. On 120 frames the iterates wander: in an ad-hoc run (DepthNet alone, 400 steps, the rate halved
  every 100) the last iterate's depth at 10-20 m read 0.94-1.02 of the truth from one 50-step check to the
  next, the average 0.97-1.00.
* **bounds**: ``should_cancel`` is checked before every step (and every frame while reading), raising
  :class:`~model.errors.CancelledError` through :func:`model.estimator.check_cancel`; ``time_limit_s`` (from
  the start of the call, reading included) ends training early, which the returned info says
  (``stopped_by = "time_limit"``).

Measured with ``tgvo bench finetune --seeds 1 --frames 600 --size 384x512`` (the kitti-like default model on
a malaga-like drive; scale error before +5.3 %). The kitti-trained DepthNet reads that rig's depth at about
half the truth (0.45-0.53 at 0-20 m). All parts together with the rigid-flow term for 200 steps, the
earlier recipe: scale error -19.3 %, DepthNet then at 0.88-0.97 of the true depth, so the pose terms had
pulled the pose network towards the depth's scale while it adapted. The two stages with the term: -4.8 %
(300 + 200 steps) and -14.5 % (400 + 200) as DepthNet's last iterate wandered; with weight averaging
-9.1 % with DepthNet at 0.96-0.99, the pose about 6 % shorter than the depth; without the term -2.0 %
(t_err 25.0 -> 13.1 %). The term on the rotation only (translation detached) gave -1.7 % and 14.2 %, no
better, so it is simply off. On seed 2 (before +8.2 %, t_err 27.3 %) the recipe gives -10.7 % and 11.2 %:
DepthNet reads 0.98-1.00 of the true depth, but the pose network's steps above 0.7 m/frame are 0.89-0.90 of
the truth on the fine-tuning frames themselves (0.97 below), and neither the rigid-flow term restricted to
short flows (``LossConfig.rigid_flow_max_px`` = 8: -9.5 %) nor one translation factor fitted afterwards by the
pose-synthesis loss (1.02) removes that. A longer pose stage (400 + 500 steps) gives -7.8 % on seed 2 but
-3.3 % on seed 1 (-2.0 % with 200), so the default stays at 200 pose steps; the IFG and the FFG read flows of
10-20 px at 96x320 at 0.86-0.87 of their length on that rig and flows above 20 px at about half
(``scripts/flow_length_bias.py``).

The service's fine-tuning job then infers with step-length refinement by default
(:mod:`model.pose_refinement`, which uses the adapted DepthNet's metric depth): with it the same bench gives
-2.6 / -1.7 % scale error and 12.7 / 8.7 % t_err on seeds 1 / 2 (F2FPE alone -1.0 / -10.8 % and 14.1 / 11.4 %;
the recipe's code is the one measured above, and this run's seed-1 F2FPE-alone figures differ from the earlier
session's -2.0 % / 13.1 % by about a percent: reruns on one machine repeat, across sessions they need not).

The result, ``out_dir/finetuned.ckpt``, has the source's architecture config, so
:class:`model.inference.LearnedEstimator` and :func:`model.checkpoint.load_framework` read it like any
checkpoint; its ``info["finetune"]`` block records the source checkpoint (file name and SHA-256), the
frames and snippets used, the steps done, the time taken and why training stopped.
"""

from __future__ import annotations

import hashlib
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from model.checkpoint import (CheckpointMismatchError, checkpoint_config, load_state_strict, read_checkpoint,
                              save_checkpoint)
from model.errors import InputError
from model.estimator import CancelFn, check_cancel
from model.networks.framework import VOFramework
from model.sequence import StereoSequence
from model.training.config import TrainConfig
from model.training.data import FrameStore, WindowSampler, relative_ground_truth, resize_rgb
from model.training.objective import pose_errors
from model.training.schedule import StagedSchedule
from model.training.trainer import optimisation_step, resolve_device, seed_everything
from model.training.weight_average import WeightAverage

FINETUNED_NAME = "finetuned.ckpt"
"""File name of the adapted checkpoint in ``out_dir``."""

DEFAULT_FRACTION = 0.2
DEFAULT_SNIPPET_FRAMES = 10
"""Frames per snippet (before the fraction's remainder is shared out): 8 windows of 3 frames each."""

DEFAULT_STEPS = 600
"""400 DepthNet steps and 200 pose steps at the default ``depth_fraction`` (about 15 min on 2 CPU cores at the
``cpu`` preset's input size)."""

DEFAULT_DEPTH_FRACTION = 2.0 / 3.0
"""Share of the steps that adapt DepthNet alone (stereo losses) before the pose stage (module docstring)."""

LR_HALVINGS = 2
"""Each fine-tuning stage's rate halves once, at its middle (``StagedSchedule`` with 2 periods)."""

FINETUNE_LOSS_OVERRIDES = {"rigid_flow": 0.0, "stereo_hints": 0.0, "pose_depth_from_hints": False,
                           "pose_hinted_pixels_only": False, "pose_hints": 0.0}
"""Changes to the checkpoint's :class:`~model.training.config.LossConfig` while fine-tuning (module docstring);
the saved checkpoint keeps the source's config, and ``info["loss_overrides"]`` records these."""

WEIGHT_AVERAGE_DECAY = 0.98
"""Each stage ends with the exponential moving average of its weights (about the last 50 steps), not the last
iterate (see the module docstring)."""

LOSS_SPAN = 10
"""``loss_first`` / ``loss_last`` average the total loss over this many first / last steps (fewer if short)."""

StepProgress = Callable[[int, int], None]
"""``progress(steps_done, steps_total)``, called once before the first step and after every step."""


@dataclass(frozen=True)
class FinetuneOptions:
    """What to fine-tune for; :func:`finetune` accepts any object with these attributes (e.g. the service's
    ``FinetuneParams``).

    Attributes:
        fraction: share of each sequence's frames used, in (0, 1].
        steps: optimiser steps, >= 1.
        time_limit_s: stop training once this many seconds have passed since the call began (None: no limit).
        depth_fraction: share of the steps in the DepthNet-only stage, in [0, 1) (the pose stage always gets
            at least one step when ``steps > 1``).
    """

    fraction: float = DEFAULT_FRACTION
    steps: int = DEFAULT_STEPS
    time_limit_s: float | None = None
    depth_fraction: float = DEFAULT_DEPTH_FRACTION


def check_options(options: Any) -> FinetuneOptions:
    """Validate a duck-typed ``options`` (``fraction``, ``steps``, ``time_limit_s``, optional ``depth_fraction``);
    InputError names the bad one."""
    try:
        fraction = float(options.fraction)
        steps = options.steps
        limit = getattr(options, "time_limit_s", None)
        depth_fraction = float(getattr(options, "depth_fraction", DEFAULT_DEPTH_FRACTION))  # absent: default
    except (AttributeError, TypeError, ValueError) as exc:
        raise InputError(f"fine-tuning options need fraction, steps and time_limit_s ({exc})",
                         code="bad_option") from None
    if not (math.isfinite(fraction) and 0.0 < fraction <= 1.0):
        raise InputError(f"fine-tuning fraction must be in (0, 1], got {options.fraction!r}", code="bad_option")
    if isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or steps < 1:
        raise InputError(f"fine-tuning steps must be an integer >= 1, got {steps!r}", code="bad_option")
    if limit is not None and not (isinstance(limit, (int, float)) and not isinstance(limit, bool) and limit > 0):
        raise InputError(f"fine-tuning time_limit_s must be a number of seconds > 0 or None, got {limit!r}",
                         code="bad_option")
    if not (math.isfinite(depth_fraction) and 0.0 <= depth_fraction < 1.0):
        raise InputError(f"fine-tuning depth_fraction must be in [0, 1), got {options.depth_fraction!r}",
                         code="bad_option")
    return FinetuneOptions(fraction, int(steps), None if limit is None else float(limit), depth_fraction)


def select_snippets(n_frames: int, fraction: float = DEFAULT_FRACTION, snippet_frames: int = DEFAULT_SNIPPET_FRAMES,
                    min_frames: int = 3) -> list[range]:
    """The frame positions fine-tuning uses: evenly spread snippets of consecutive frames.

    The budget is ``ceil(fraction * n_frames)`` frames, at least ``min_frames`` (one training window). It is
    split into ``k = max(1, budget // snippet_frames)`` snippets whose lengths differ by at most one (so each
    has at least ``snippet_frames`` frames when ``k > 1``, and the whole budget when ``k == 1``). The
    ``n_frames - budget`` frames left out are shared as evenly as integers allow among the ``k + 1`` gaps
    before, between and after the snippets. Snippets that touch (``fraction`` close to 1) are merged, so
    ``fraction = 1`` gives the one range ``range(0, n_frames)``.

    Args:
        n_frames: frames in the sequence (positions ``0 .. n_frames-1`` in iteration order).
        fraction: share of the frames to use, in (0, 1].
        snippet_frames: nominal frames per snippet, at least ``min_frames``.
        min_frames: the training window; no snippet is shorter.

    Returns:
        increasing, disjoint ``range``\\ s of positions, their lengths summing to the budget.

    Raises:
        InputError: ``fraction`` outside (0, 1], ``snippet_frames < min_frames``, or fewer than ``min_frames``
            frames in the sequence.
    """
    if not (math.isfinite(fraction) and 0.0 < fraction <= 1.0):
        raise InputError(f"fine-tuning fraction must be in (0, 1], got {fraction!r}", code="bad_option")
    if min_frames < 1 or snippet_frames < min_frames:
        raise InputError(f"a snippet needs at least one training window: snippet_frames {snippet_frames} < "
                         f"window {min_frames}", code="bad_option")
    if n_frames < min_frames:
        raise InputError(f"fine-tuning needs at least {min_frames} frames (one training window); the sequence has "
                         f"{n_frames}", code="too_few_frames")
    budget = min(n_frames, max(min_frames, math.ceil(fraction * n_frames - 1e-9)))
    k = max(1, budget // snippet_frames)
    lengths = [budget // k + (1 if i < budget % k else 0) for i in range(k)]
    free = n_frames - budget
    snippets: list[range] = []
    used = 0
    for i, length in enumerate(lengths):
        start = used + ((i + 1) * free) // (k + 1)
        if snippets and snippets[-1].stop == start:
            snippets[-1] = range(snippets[-1].start, start + length)
        else:
            snippets.append(range(start, start + length))
        used += length
    return snippets


def file_sha256(path: str | Path) -> str:
    """Hex SHA-256 of a file, read in 1 MiB blocks."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _sequence_length(sequence: StereoSequence, should_cancel: CancelFn | None) -> int:
    """``sequence.length``, or the frame count of one pass when the source does not know it."""
    if sequence.length is not None:
        return int(sequence.length)
    count = 0
    for _ in sequence:
        check_cancel(should_cancel)
        count += 1
    return count


def read_snippets(sequence: StereoSequence, snippets: Sequence[range], height: int, width: int,
                  min_frames: int, should_cancel: CancelFn | None = None) -> list[tuple[range, FrameStore]]:
    """One :class:`FrameStore` per snippet: its frames resized to ``height x width``, the sequence's calibration
    scaled to that size, the ground-truth motions when the sequence has them.

    Reads the sequence once, up to the last selected position. A snippet the source ended inside (it yielded
    fewer frames than its length said) is cut to the frames read if it still has ``min_frames`` of them, and
    dropped otherwise. Returns ``(positions read, store)`` per kept snippet.
    """
    owner = {position: k for k, snippet in enumerate(snippets) for position in snippet}
    last = max(s.stop for s in snippets)
    pairs: list[list[np.ndarray]] = [[] for _ in snippets]
    indices: list[list[int]] = [[] for _ in snippets]
    for position, frame in enumerate(sequence):
        if position >= last:
            break
        check_cancel(should_cancel)
        k = owner.get(position)
        if k is not None:
            pairs[k].append(np.stack([resize_rgb(frame.left, width, height), resize_rgb(frame.right, width, height)]))
            indices[k].append(int(frame.index))
    calibration = sequence.calibration.scaled_to(width, height)
    stores = []
    for snippet, frames, idx in zip(snippets, pairs, indices):
        if len(frames) < min_frames:
            continue
        read = range(snippet.start, snippet.start + len(frames))
        idx_arr = np.asarray(idx, dtype=np.int64)
        stores.append((read, FrameStore(f"{sequence.name}[{read.start}:{read.stop}]", np.stack(frames), calibration,
                                        idx_arr, relative_ground_truth(sequence, idx_arr))))
    return stores


def _load_all_parts(checkpoint: Path) -> tuple[VOFramework, TrainConfig, dict[str, Any]]:
    """The whole framework the checkpoint's config describes (DepthNet, pose network, TAPE when configured)."""
    payload = read_checkpoint(checkpoint)
    config = checkpoint_config(payload, checkpoint)
    net = VOFramework(config.model)
    try:
        load_state_strict(net, payload["state_dict"], str(Path(checkpoint).name))
    except CheckpointMismatchError as exc:
        raise CheckpointMismatchError(f"fine-tuning needs every part of the model (DepthNet, pose network"
                                      f"{', TAPE' if config.model.tape else ''}): {exc}") from None
    return net, config, payload


def _mean(values: Sequence[float]) -> float | None:
    return float(np.mean(values)) if values else None


def finetune(checkpoint: str | Path, sequences: StereoSequence | Sequence[StereoSequence], options: Any, *,
             out_dir: str | Path, device: str = "auto", progress: StepProgress | None = None,
             should_cancel: CancelFn | None = None, seed: int = 0,
             snippet_frames: int = DEFAULT_SNIPPET_FRAMES) -> tuple[Path, dict[str, Any]]:
    """Fine-tune ``checkpoint`` self-supervised on ``options.fraction`` of ``sequences`` (module docstring).

    Args:
        checkpoint: a trained ``.ckpt`` (all parts: DepthNet, pose network, TAPE when its config has one).
        sequences: one sequence or several (each contributes its own ``fraction``, with its own calibration).
        options: anything with ``fraction``, ``steps`` and ``time_limit_s`` (see :class:`FinetuneOptions`).
        out_dir: where ``finetuned.ckpt`` is written (created).
        device: ``auto``, ``cpu``, ``cuda``...; bf16 autocast on CUDA when the checkpoint's config says ``amp``.
        progress: ``progress(done, total)`` steps; see :data:`StepProgress`.
        should_cancel: polled every frame while reading and before every step; True raises CancelledError.
        seed: seeds Python, numpy, torch and the window sampler.
        snippet_frames: nominal snippet length (see :func:`select_snippets`).

    Returns:
        ``(path of finetuned.ckpt, info)``; ``info`` has ``steps``, ``steps_done``, ``stopped_by`` (``steps``
        or ``time_limit``), ``frames_used``, ``snippets`` (per snippet: sequence name, positions
        ``[start, stop)``, source frame indices ``[first, last]``), ``seconds`` (the whole call),
        ``read_seconds``, ``seconds_per_100_steps`` (training steps only; None without steps), ``depth_steps``
        (planned for the DepthNet stage) and ``depth_steps_done``, ``loss_first`` / ``loss_last`` (mean total
        loss over the first / last :data:`LOSS_SPAN` steps of the pose stage; None without pose steps),
        ``depth_loss_first`` / ``depth_loss_last`` (the same for the DepthNet stage's stereo loss), ``lr``,
        ``source_checkpoint`` (file name), ``source_sha256``, ``sequences`` (names), ``device``, ``seed`` and,
        when the data has ground truth, ``translation_error_m_first`` / ``_last`` (pose network, per pair).

    Raises:
        InputError: unusable options, checkpoint or sequences (too short for one training window).
        CancelledError: ``should_cancel()`` returned True (nothing is written).
    """
    started = time.monotonic()
    opts = check_options(options)
    seqs = [sequences] if isinstance(sequences, StereoSequence) else list(sequences)
    if not seqs:
        raise InputError("fine-tuning needs at least one sequence", code="no_data")
    checkpoint = Path(checkpoint)
    net, config, payload = _load_all_parts(checkpoint)
    source_sha256 = file_sha256(checkpoint)
    window = config.data.window
    train_config = config.model_copy(update={"loss": config.loss.model_copy(update=FINETUNE_LOSS_OVERRIDES)})
    seed_everything(seed)
    torch_device = resolve_device(device)
    height, width = config.model.height, config.model.width

    stores: list[FrameStore] = []
    snippet_rows: list[dict[str, Any]] = []
    for seq in seqs:
        snippets = select_snippets(_sequence_length(seq, should_cancel), opts.fraction, snippet_frames, window)
        for read, store in read_snippets(seq, snippets, height, width, window, should_cancel):
            stores.append(store)
            snippet_rows.append({"sequence": seq.name, "positions": [read.start, read.stop],
                                 "frame_indices": [int(store.frame_indices[0]), int(store.frame_indices[-1])]})
    if not stores:
        raise InputError("no fine-tuning snippet could be read: the sequences ended before their stated length",
                         code="too_few_frames")
    sampler = WindowSampler(stores, config.data, seed=seed)
    read_seconds = time.monotonic() - started

    net = net.to(torch_device).train()
    params = [p for p in net.parameters() if p.requires_grad]
    optimizer = torch.optim.Adam(params, lr=config.optim.lr, betas=config.optim.betas,
                                 weight_decay=config.optim.weight_decay)
    schedule = StagedSchedule.from_fraction(opts.steps, opts.depth_fraction, config.optim.lr, LR_HALVINGS)
    use_amp = config.amp and torch_device.type == "cuda"
    losses: dict[str, list[float]] = {"depth": [], "full": []}
    t_errors: list[float] = []
    stopped_by = "steps"
    if progress is not None:
        progress(0, opts.steps)
    train_started = time.monotonic()
    average = WeightAverage(net.depth_net if schedule.depth_steps else net, WEIGHT_AVERAGE_DECAY)
    for step in range(opts.steps):
        check_cancel(should_cancel)
        if opts.time_limit_s is not None and time.monotonic() - started >= opts.time_limit_s:
            stopped_by = "time_limit"
            break
        for group in optimizer.param_groups:
            group["lr"] = schedule.learning_rate(step)
        stage = schedule.stage(step)
        if step == schedule.depth_steps and step > 0:  # the pose stage: DepthNet keeps its averaged weights
            average.apply()
            net.depth_net.requires_grad_(False)
            net.depth_net.eval()
            average = WeightAverage(nn.ModuleList([m for m in (net.pose_net, net.tape) if m is not None]),
                                    WEIGHT_AVERAGE_DECAY)
        batch = sampler.sample(config.data.batch_size).to(torch_device)
        out = optimisation_step(net, batch, train_config, stage, 1.0, optimizer, params, use_amp)
        average.update()
        losses[stage].append(out.terms["total"])
        if out.poses is not None and batch.T_gt is not None:
            t_errors.append(pose_errors(out.poses.cpu(), batch.T_gt.cpu())["translation_error_m"])
        if progress is not None:
            progress(step + 1, opts.steps)
    average.apply()
    net.depth_net.requires_grad_(True)
    train_seconds = time.monotonic() - train_started
    steps_done = len(losses["depth"]) + len(losses["full"])

    def first_last(values: list[float]) -> tuple[float | None, float | None]:
        span = max(1, min(LOSS_SPAN, len(values) // 2))
        return _mean(values[:span]), _mean(values[-span:])

    loss_first, loss_last = first_last(losses["full"])
    depth_loss_first, depth_loss_last = first_last(losses["depth"])
    info: dict[str, Any] = {
        "steps": opts.steps,
        "steps_done": steps_done,
        "stopped_by": stopped_by,
        "time_limit_s": opts.time_limit_s,
        "fraction": opts.fraction,
        "frames_used": int(sum(len(s) for s in stores)),
        "snippets": snippet_rows,
        "read_seconds": read_seconds,
        "seconds_per_100_steps": 100.0 * train_seconds / steps_done if steps_done else None,
        "depth_steps": schedule.depth_steps,
        "depth_steps_done": len(losses["depth"]),
        "loss_first": loss_first,
        "loss_last": loss_last,
        "depth_loss_first": depth_loss_first,
        "depth_loss_last": depth_loss_last,
        "lr": config.optim.lr,
        "loss_overrides": dict(FINETUNE_LOSS_OVERRIDES),
        "lr_schedule": f"each stage at {config.optim.lr:g}, halved at its middle",
        "source_checkpoint": checkpoint.name,
        "source_sha256": source_sha256,
        "sequences": [s.name for s in seqs],
        "device": str(torch_device),
        "seed": seed,
    }
    if t_errors:
        info["translation_error_m_first"], info["translation_error_m_last"] = first_last(t_errors)
    check_cancel(should_cancel)
    out_path = Path(out_dir) / FINETUNED_NAME
    info["seconds"] = time.monotonic() - started
    save_checkpoint(out_path, net, config, step=int(payload.get("step", 0)) + steps_done,
                    info={"finetune": info, "source_info": payload.get("info") or {}})
    return out_path, info
