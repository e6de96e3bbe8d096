#!/usr/bin/env bash
# Trains the ablation rows of the README's accuracy table (the seed paper's Table 4) on the same drives as
# the default model, without TAPE, and exports each to an inference copy:
#
#   bash scripts/train_ablation.sh [OUT] [ABLATION...]     (OUT defaults to runs/default; ablations default
#                                                           to baseline and baseline+ifg)
#
# then: tgvo bench accuracy --json OUT.json --variant OUT/baseline.ckpt --variant OUT/baseline-ifg.ckpt
#
# Renders the drives first if scripts/train_default.sh has not. On 2 idle CPU cores each run takes ~20 min.
set -euo pipefail
OUT=${1:-runs/default}
shift || true
ABLATIONS=("$@")
[ ${#ABLATIONS[@]} -gt 0 ] || ABLATIONS=(baseline baseline+ifg)
DATA=()
for s in $(seq 1000 1009); do
  if [ ! -f "$OUT/data/kitti-like-$s/poses/00.txt" ]; then
    tgvo synth --preset kitti-like --frames 240 --seed "$s" --size 192x640 --format kitti --sequence 00 \
      --out "$OUT/data/kitti-like-$s" --workers 2
  fi
  DATA+=(--data "$OUT/data/kitti-like-$s/sequences/00")
done
for ablation in "${ABLATIONS[@]}"; do
  name=${ablation//+/-}
  tgvo train --config cpu "${DATA[@]}" --ablation "$ablation" --no-tape --out "$OUT/cpu-$name" --seed 0
  tgvo export "$OUT/cpu-$name/last.ckpt" --out "$OUT/$name.ckpt" \
    --info "data=synthetic kitti-like seeds 1000-1009, 240 frames each, rendered at 192x640" \
    --info "command=bash scripts/train_ablation.sh"
done
