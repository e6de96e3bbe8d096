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
# 3. renders kitti-like seeds 1010-1031 as well and distils the no-TAPE run's F2FPE pose path into the
#    classical estimator's steps on seeds 1000-1029 (`tgvo distil`, model/training/pose_distillation.py),
#    watching seeds 1030-1031 in its log, for 4000 steps, then 3000 more from that run's averaged weights at
#    half the learning rate;
# 4. exports without optimiser state: the twice-distilled no-TAPE run's averaged weights, the most accurate model
#    measured (see the README's accuracy section), to model/assets/default.ckpt, and the TAPE run's averaged
#    weights to OUT/tape.ckpt, for `tgvo bench accuracy --variant OUT/tape.ckpt`.
#
# On 2 CPU cores each training run takes about 35-65 minutes (see model/assets/README.md), the distillation
# about 16-23 minutes after 14 minutes of caching frames, pose hints and flows, and its second part 7-9 minutes. A rerun on another
# CPU does not repeat the shipped weights to the digit: torch picks its CPU kernels by instruction set, and
# training amplifies their rounding differences (docs/accuracy.md, "One recipe, four runs").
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
DISTIL_DATA=("${DATA[@]}")
MONITOR=()
for s in $(seq 1010 1031); do
  if [ ! -f "$OUT/data/kitti-like-$s/poses/00.txt" ]; then
    tgvo synth --preset kitti-like --frames 240 --seed "$s" --size 192x640 --format kitti --sequence 00 \
      --out "$OUT/data/kitti-like-$s" --workers 2
  fi
  if [ "$s" -le 1029 ]; then
    DISTIL_DATA+=(--data "$OUT/data/kitti-like-$s/sequences/00")
  else
    MONITOR+=(--monitor "$OUT/data/kitti-like-$s/sequences/00")
  fi
done
tgvo distil --checkpoint "$OUT/cpu-notape/average.ckpt" "${DISTIL_DATA[@]}" "${MONITOR[@]}" \
  --out "$OUT/cpu-notape-distilled" --steps 4000 --cache "$OUT/cache"
tgvo distil --checkpoint "$OUT/cpu-notape-distilled/average.ckpt" "${DISTIL_DATA[@]}" "${MONITOR[@]}" \
  --out "$OUT/cpu-notape-distilled-more" --steps 3000 --lr 5e-5 --cache "$OUT/cache"
INFO=(--info "data=synthetic kitti-like drives, 240 frames each, rendered at 192x640: seeds 1000-1009 (training), 1000-1029 (pose distillation)"
      --info "command=bash scripts/train_default.sh")
tgvo export "$OUT/cpu-notape-distilled-more/average.ckpt" --out model/assets/default.ckpt "${INFO[@]}"
tgvo export "$OUT/cpu-tape/average.ckpt" --out "$OUT/tape.ckpt" "${INFO[@]}"
