"""Checkpoints: network weights together with the configuration they were trained with, versioned.

A checkpoint is one ``torch.save`` file (written atomically) holding a dict::

    {"format": "tgvo-checkpoint", "format_version": 1, "config": <TrainConfig as JSON-able dict>,
     "state_dict": {...}, "step": int, "optimizer": {...} | None, "rng": {...} | None, "info": {...}}

Loading is strict: the networks are rebuilt from the stored config and every weight of every built part
must be present with the right shape, and nothing may be left over (a silently dropped key means a network
that runs with random weights). A mismatch raises :class:`CheckpointMismatchError` naming the keys.
"""

from __future__ import annotations

import io
import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import torch
from pydantic import ValidationError

from model.atomic import atomic_write_bytes
from model.errors import InputError
from model.networks.framework import VOFramework
from model.training.config import TrainConfig

FORMAT = "tgvo-checkpoint"
FORMAT_VERSION = 1
_MAX_LISTED = 8


class CheckpointMismatchError(InputError):
    """The checkpoint's weights do not fit the architecture its config (or the caller) describes."""

    def __init__(self, message: str) -> None:
        super().__init__(message, code="checkpoint_mismatch")


def save_checkpoint(path: str | os.PathLike, net: VOFramework, config: TrainConfig, step: int = 0,
                    optimizer_state: dict | None = None, rng_state: dict | None = None,
                    info: dict[str, Any] | None = None, weights: dict[str, torch.Tensor] | None = None,
                    extra: dict[str, Any] | None = None) -> None:
    """Write ``net``'s weights (or ``weights``, a state dict of ``net``'s keys, instead), ``config`` and the
    training state to ``path`` atomically; ``extra`` adds top-level entries (the trainer's weight average)."""
    weights = net.state_dict() if weights is None else weights
    payload = {
        **(extra or {}),
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "config": config.model_dump(mode="json"),
        "state_dict": {k: v.detach().cpu() for k, v in weights.items()},
        "step": int(step),
        "optimizer": optimizer_state,
        "rng": rng_state,
        "info": dict(info or {}, torch_version=str(torch.__version__)),
    }
    buffer = io.BytesIO()
    torch.save(payload, buffer)
    atomic_write_bytes(path, buffer.getvalue())


def read_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """Load and validate a checkpoint file (on the CPU); raises InputError for anything that is not one."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: checkpoint file not found", code="not_found")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 -- torch raises many types for a foreign or damaged file
        raise InputError(f"{path}: not a readable checkpoint ({type(exc).__name__}: {exc})",
                         code="bad_checkpoint") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise InputError(f"{path}: not a tgvo checkpoint (no '{FORMAT}' header)", code="bad_checkpoint")
    version = payload.get("format_version")
    if version != FORMAT_VERSION:
        raise InputError(f"{path}: checkpoint format version {version} is not supported (this tgvo reads "
                         f"version {FORMAT_VERSION})", code="bad_checkpoint")
    return payload


def checkpoint_config(payload: dict[str, Any], path: str | os.PathLike = "checkpoint") -> TrainConfig:
    """The :class:`TrainConfig` stored in a checkpoint payload."""
    try:
        return TrainConfig.model_validate(payload["config"])
    except (KeyError, ValidationError) as exc:
        raise InputError(f"{path}: the checkpoint's config is invalid: {exc}", code="bad_checkpoint") from None


def _listing(keys: Iterable[str]) -> str:
    keys = sorted(keys)
    shown = ", ".join(keys[:_MAX_LISTED])
    return shown + (f" and {len(keys) - _MAX_LISTED} more" if len(keys) > _MAX_LISTED else "")


def load_state_strict(net: VOFramework, state_dict: dict[str, torch.Tensor], source: str = "checkpoint") -> None:
    """Load ``net``'s weights from ``state_dict``. Keys of parts the caller chose not to build (``parts``) are
    ignored; everything else must match exactly (names and shapes), or CheckpointMismatchError is raised --
    also for weights of a part the config says does not exist (e.g. TAPE weights with ``tape = False``)."""
    skipped = net.skipped_prefixes
    relevant = {k: v for k, v in state_dict.items() if not (skipped and k.startswith(skipped))}
    expected = net.state_dict()
    missing = set(expected) - set(relevant)
    unexpected = set(relevant) - set(expected)
    wrong_shape = [f"{k} {tuple(relevant[k].shape)} vs {tuple(v.shape)}" for k, v in expected.items()
                   if k in relevant and tuple(relevant[k].shape) != tuple(v.shape)]
    problems = []
    if missing:
        problems.append(f"missing keys: {_listing(missing)}")
    if unexpected:
        problems.append(f"unexpected keys: {_listing(unexpected)}")
    if wrong_shape:
        problems.append(f"shape mismatches (checkpoint vs network): {_listing(wrong_shape)}")
    if problems:
        raise CheckpointMismatchError(f"{source}: weights do not fit the architecture: " + "; ".join(problems))
    net.load_state_dict(relevant, strict=True)


def load_framework(path: str | os.PathLike, parts: Iterable[str] = ("depth", "pose", "tape"),
                   device: str | torch.device = "cpu") -> tuple[VOFramework, TrainConfig, dict[str, Any]]:
    """Rebuild the framework parts ``parts`` from a checkpoint's config and load their weights strictly.

    Returns ``(net in eval mode on device, config, payload)``.
    """
    payload = read_checkpoint(path)
    config = checkpoint_config(payload, path)
    net = VOFramework(config.model, parts)
    load_state_strict(net, payload["state_dict"], str(path))
    return net.to(device).eval(), config, payload


def load_checkpoint_config(path: str | os.PathLike) -> TrainConfig:
    """The :class:`TrainConfig` a checkpoint file was trained with (reads the file, builds no network)."""
    return checkpoint_config(read_checkpoint(path), path)


def export_checkpoint(source: str | os.PathLike, destination: str | os.PathLike,
                      info: dict[str, Any] | None = None) -> dict[str, Any]:
    """Write an inference copy of a training checkpoint: the same weights, config and step, without the
    optimiser, RNG and weight-average state (a third of the size), ``info`` merged into its info block.
    Returns that block."""
    payload = read_checkpoint(source)
    config = checkpoint_config(payload, source)
    VOFramework(config.model)  # a config that no longer builds fails here, not in a user's job
    payload.pop("weight_average", None)
    exported = {**payload, "optimizer": None, "rng": None,
                "info": {**payload.get("info", {}), **(info or {}), "exported_from_step": int(payload["step"])}}
    buffer = io.BytesIO()
    torch.save(exported, buffer)
    atomic_write_bytes(destination, buffer.getvalue())
    return exported["info"]
