"""Turn an inference checkpoint into one ``tgvo train --resume`` continues: training past a model's schedule.

An exported checkpoint (``tgvo train export``, the packaged ``default``) keeps the weights, the config and the
step, but no optimiser, RNG or weight-average state, and ``tgvo train --resume`` refuses to continue a run whose
config keeps an average from a checkpoint without one. This script writes a copy that it can continue:

* the weights and the step of the source, and its config with any ``--set SECTION.FIELD=VALUE`` applied (the
  resumed run trains with the checkpoint's config, not with ``tgvo train``'s options);
* a weight average that starts at those weights, counted as ``step`` updates (so it runs at the config's
  decay from the first new step);
* no optimiser state (Adam's moments start afresh) and no RNG state (the sampler restarts from the config's
  seed).

Then ``tgvo train --config cpu --data ... --out RUN --resume START --steps N`` trains steps ``step .. N-1``. The
schedule is rebuilt for ``N`` total steps, so the learning rate follows the longer schedule from ``step`` on: a
warm restart, not the run the source came from.

    python scripts/warm_start.py --checkpoint default --out START.ckpt [--set loss.rigid_flow=0.6]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from model.checkpoint import checkpoint_config, read_checkpoint
from model.training.config import TrainConfig


def warm_start_payload(payload: dict, overrides: dict[str, object]) -> dict:
    """A resumable copy of checkpoint ``payload`` with ``overrides`` (``"section.field" -> value``) in its config."""
    config = checkpoint_config(payload).model_dump(mode="json")
    for dotted, value in overrides.items():
        section, _, field = dotted.rpartition(".")
        target = config
        for key in filter(None, section.split(".")):
            target = target[key]
        if field not in target:
            raise KeyError(f"the config has no field {dotted!r}")
        target[field] = value
    config = TrainConfig.model_validate(config).model_dump(mode="json")
    weights = {k: v.clone() for k, v in payload["state_dict"].items()}
    return {
        **{k: v for k, v in payload.items() if k not in ("optimizer", "rng", "weight_average")},
        "config": config,
        "optimizer": None,
        "rng": None,
        "weight_average": {"updates": int(payload["step"]), "state": weights},
        "info": dict(payload.get("info") or {}, warm_start_overrides=overrides),
    }


def _parse_set(text: str) -> tuple[str, object]:
    key, sep, value = text.partition("=")
    if not sep:
        raise argparse.ArgumentTypeError(f"--set wants SECTION.FIELD=VALUE, got {text!r}")
    try:
        return key, json.loads(value)
    except json.JSONDecodeError:
        return key, value


def main() -> None:
    from services.worker.pipeline import default_checkpoint_resolver

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", default="default", help="a checkpoint file or 'default'")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--set", type=_parse_set, action="append", default=[], metavar="SECTION.FIELD=VALUE",
                        help="change the config (JSON values: 0.6, true, null); repeat")
    args = parser.parse_args()
    payload = warm_start_payload(read_checkpoint(default_checkpoint_resolver(args.checkpoint)), dict(args.set))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    torch.save(payload, args.out)
    print(json.dumps({"out": str(args.out), "step": payload["step"], "overrides": dict(args.set)}))


if __name__ == "__main__":
    main()
