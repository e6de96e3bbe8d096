#!/usr/bin/env bash
# Recreates the packaged learned model, model/assets/default.ckpt, and the TAPE run it is compared with.
#
#   bash scripts/train_default.sh [OUT]        (OUT defaults to runs/default)
#
# 1. renders the training drives: kitti-like seeds 1000-1009 (seeds >= 1000 are reserved for training; the
#    accuracy bench holds out 1-5, 6-8 are validation drives for choosing between checkpoints, the classical VO
#    was tuned on 100-102), 240 frames each at 192x640;
# 2. trains the cpu preset with TAPE (at a tenth of the pose-consistency weight, the best TAPE setting measured),
#    and the same preset without TAPE, both with seed 1, each keeping a moving average of its weights (decay
#    0.995 per step, about the last 200 steps) in RUN/average.ckpt;
# 3. exports both runs' averaged weights without optimiser state: the no-TAPE run, the more accurate one at
#    this training length (see the README's accuracy section), to model/assets/default.ckpt, and the TAPE
#    run to OUT/tape.ckpt, for `tgvo bench accuracy --variant OUT/tape.ckpt`.
#
# On 2 CPU cores each training run takes about 35-65 minutes (see model/assets/README.md). A rerun on another
# CPU does not repeat the shipped weights to the digit: torch picks its CPU kernels by instruction set, and
# training amplifies their rounding differences (README, "One recipe, three runs").
set -euo pipefail
OUT=${1:-runs/default}
SEEDS=$(seq 1000 1009)
DATA=()
for s in $SEEDS; do
  if [ ! -f "$OUT/data/kitti-like-$s/poses/00.txt" ]; then
    tgvo synth --preset kitti-like --frames 240 --seed "$s" --size 192x640 --format kitti --sequence 00 \
      --out "$OUT/data/kitti-like-$s" --workers 2
  fi
  DATA+=(--data "$OUT/data/kitti-like-$s/sequences/00")
done
tgvo train --config cpu "${DATA[@]}" --out "$OUT/cpu-tape" --seed 1 --weight-average 0.995 --l-pc 0.1
tgvo train --config cpu "${DATA[@]}" --out "$OUT/cpu-notape" --no-tape --seed 1 --weight-average 0.995
INFO=(--info "data=synthetic kitti-like seeds 1000-1009, 240 frames each, rendered at 192x640"
      --info "command=bash scripts/train_default.sh")
tgvo export "$OUT/cpu-notape/average.ckpt" --out model/assets/default.ckpt "${INFO[@]}"
tgvo export "$OUT/cpu-tape/average.ckpt" --out "$OUT/tape.ckpt" "${INFO[@]}"
