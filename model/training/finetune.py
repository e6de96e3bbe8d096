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
* **objective**: the full stage of :func:`~model.training.objective.framework_losses` (stereo, pose, flow,
  TAPE and pose-consistency terms; the checkpoint's own :class:`~model.training.config.LossConfig`), all parts
  trainable (DepthNet, pose network, TAPE when the checkpoint has one). ``l_pc`` is at full weight from the
  first step: both estimators are trained already, so the warm-up of a cold start is not needed.
* **learning rate**: Adam (the checkpoint's betas and weight decay, fresh moments) at the checkpoint's base
  rate ``optim.lr`` for the first half of the steps and half of it for the second half. The base rate is
  what each training stage starts from; fine-tuning is a short warm restart of the last stage, and halving
  it at mid-run lets the second half settle instead of ending at the rate that moved the weights most.
* **bounds**: ``should_cancel`` is checked before every step (and every frame while reading), raising
  :class:`~model.errors.CancelledError` through :func:`model.estimator.check_cancel`; ``time_limit_s`` (from
  the start of the call, reading included) ends training early, which the returned info says
  (``stopped_by = "time_limit"``).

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

FINETUNED_NAME = "finetuned.ckpt"
"""File name of the adapted checkpoint in ``out_dir``."""

DEFAULT_FRACTION = 0.2
DEFAULT_SNIPPET_FRAMES = 10
"""Frames per snippet (before the fraction's remainder is shared out): 8 windows of 3 frames each."""

LR_HALVINGS = 2
"""The fine-tuning rate halves once, at mid-run (``StagedSchedule`` with 2 periods)."""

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
    """

    fraction: float = DEFAULT_FRACTION
    steps: int = 200
    time_limit_s: float | None = None


def check_options(options: Any) -> FinetuneOptions:
    """Validate a duck-typed ``options`` (``fraction``, ``steps``, ``time_limit_s``); InputError names the bad one."""
    try:
        fraction = float(options.fraction)
        steps = options.steps
        limit = getattr(options, "time_limit_s", None)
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
    return FinetuneOptions(fraction, int(steps), None if limit is None else float(limit))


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
        ``read_seconds``, ``seconds_per_100_steps`` (training steps only; None without steps), ``loss_first`` /
        ``loss_last`` (mean total loss over the first / last :data:`LOSS_SPAN` steps), ``lr``,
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
    schedule = StagedSchedule(total_steps=opts.steps, depth_steps=0, lr=config.optim.lr, halvings=LR_HALVINGS)
    use_amp = config.amp and torch_device.type == "cuda"
    losses: list[float] = []
    t_errors: list[float] = []
    stopped_by = "steps"
    if progress is not None:
        progress(0, opts.steps)
    train_started = time.monotonic()
    for step in range(opts.steps):
        check_cancel(should_cancel)
        if opts.time_limit_s is not None and time.monotonic() - started >= opts.time_limit_s:
            stopped_by = "time_limit"
            break
        for group in optimizer.param_groups:
            group["lr"] = schedule.learning_rate(step)
        batch = sampler.sample(config.data.batch_size).to(torch_device)
        out = optimisation_step(net, batch, config, "full", 1.0, optimizer, params, use_amp)
        losses.append(out.terms["total"])
        if out.poses is not None and batch.T_gt is not None:
            t_errors.append(pose_errors(out.poses.cpu(), batch.T_gt.cpu())["translation_error_m"])
        if progress is not None:
            progress(step + 1, opts.steps)
    train_seconds = time.monotonic() - train_started
    steps_done = len(losses)
    span = max(1, min(LOSS_SPAN, steps_done // 2))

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
        "loss_first": _mean(losses[:span]),
        "loss_last": _mean(losses[-span:]),
        "lr": config.optim.lr,
        "lr_schedule": f"{config.optim.lr:g} for steps 0..{math.ceil(opts.steps / LR_HALVINGS) - 1}, then halved",
        "source_checkpoint": checkpoint.name,
        "source_sha256": source_sha256,
        "sequences": [s.name for s in seqs],
        "device": str(torch_device),
        "seed": seed,
    }
    if t_errors:
        info["translation_error_m_first"] = _mean(t_errors[:span])
        info["translation_error_m_last"] = _mean(t_errors[-span:])
    check_cancel(should_cancel)
    out_path = Path(out_dir) / FINETUNED_NAME
    info["seconds"] = time.monotonic() - started
    save_checkpoint(out_path, net, config, step=int(payload.get("step", 0)) + steps_done,
                    info={"finetune": info, "source_info": payload.get("info") or {}})
    return out_path, info
