#!/usr/bin/env bash
# Reproduces the shipped checkpoints in checkpoints/ on a 2-core CPU (two lanes in parallel,
# one thread each).  Demos first:
#   rnrdp-demos adroit --env Relocate --n 100 --seed 0 --out data/adroit
#   rnrdp-demos maniskill --env StackCube --n 300 --seed 0 --out data/stackcube
# Settings (reduced from the paper to fit a CPU budget; recorded in each checkpoint):
#   UNet down dims 32-64-128, step embedding 64, RNR-DP f = 32, DP T_p = 16 / T_a = 8,
#   batch 64, lr 5e-4 (500 warm-up steps, cosine), EMA, ITERS iterations.
#   Relocate (30-dim actions) also uses sample prediction and the full-resolution UNet skip:
#   with epsilon prediction this small model's loss stalled at 0.51 after 6000 iterations.
# Pass --resume to continue interrupted runs.
set -euo pipefail
cd "$(dirname "$0")/.."
ITERS=${ITERS:-6000}
RELOCATE=${RELOCATE:-data/adroit/rnrdp/relocate/observed-v0}
STACKCUBE=${STACKCUBE:-data/stackcube/trajectory.state.pd_ee_delta_pos.physx_cpu.h5}
COMMON=(--iters "$ITERS" --batch-size 64 --lr 5e-4 --down-dims 32,64,128 --device cpu --ckpt-every 500 --no-progress "$@")
export OMP_NUM_THREADS=1
mkdir -p checkpoints/logs
train() {  # name data task policy [extra...]
  local name=$1 data=$2 task=$3 policy=$4; shift 4
  .venv/bin/rnrdp-train --data "$data" --task "$task" --policy "$policy" --out "checkpoints/$name.pt" \
    "${COMMON[@]}" "$@" > "checkpoints/logs/$name.log" 2>&1
  echo "[train-shipped] $name done: $(tail -n 1 "checkpoints/logs/$name.log")"
}
WIDE=(--prediction-type sample --full-res-skip --iters "${RELOCATE_ITERS:-4000}")
LANE=${LANE:-all}
if [ "$LANE" = all ] || [ "$LANE" = stackcube ]; then
  ( train stackcube-rnrdp "$STACKCUBE" StackCube rnrdp --buffer-size 32 ) &
  ( train stackcube-dp "$STACKCUBE" StackCube dp ) &
  wait
fi
if [ "$LANE" = all ] || [ "$LANE" = relocate ]; then
  ( train relocate-rnrdp "$RELOCATE" Relocate rnrdp --buffer-size 32 "${WIDE[@]}" ) &
  ( train relocate-dp "$RELOCATE" Relocate dp "${WIDE[@]}" ) &
  wait
fi
