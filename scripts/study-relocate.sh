#!/usr/bin/env bash
# The paper's ablations at CPU scale, on Relocate (issue 11): each variant trained at the same
# budget from the same demos, then scored on 100 in-process episodes (seeds from 1000).
# The base is the shipped recipe (sample prediction: at a CPU budget epsilon prediction does
# not learn the observation conditioning, see docs/results/2026-12-15-relocate-study.md), and each row changes one setting:
#   f in {32, 56, 84}; epsilon vs sample prediction; mixture vs linear-only vs random-only
#   noise-level schedules; laddering vs pure-noise start (the f = 56 checkpoint, no retraining).
# Two lanes in parallel, one thread each.  Re-running skips what is already done.
#   ITERS=3000 EPISODES=100 bash scripts/study-relocate.sh
# then: .venv/bin/python bench/study_table.py runs/study/ablate --png docs/ablations.png
set -euo pipefail
cd "$(dirname "$0")/.."
ITERS=${ITERS:-1500}
EPISODES=${EPISODES:-100}
DATA=${DATA:-data/adroit/rnrdp/relocate/observed-v0}
OUT=${OUT:-runs/study/ablate}
mkdir -p "$OUT"
export OMP_NUM_THREADS=1
COMMON="--data $DATA --task Relocate --policy rnrdp --iters $ITERS --batch-size 64 --lr 5e-4 --down-dims 32,64,128
        --full-res-skip --device cpu --ckpt-every 500 --no-progress --precision auto"
# name | overrides
JOBS="f56|-f 56 --prediction-type sample
f32|-f 32 --prediction-type sample
f84|-f 84 --prediction-type sample
epsilon|-f 56 --prediction-type epsilon
linear|-f 56 --prediction-type sample --schedule linear
random|-f 56 --prediction-type sample --schedule random"

one() {  # name overrides...
  local name=$1; shift
  local ck="$OUT/$name.pt"
  if [ ! -f "$OUT/$name.done" ]; then
    local resume=(); [ -f "$ck.resume" ] && resume=(--resume)
    .venv/bin/rnrdp-train $COMMON "$@" --out "$ck" "${resume[@]}" > "$OUT/$name.train.log" 2>&1 \
      || { echo "[study] $name: training failed, see $OUT/$name.train.log"; return 1; }
    touch "$OUT/$name.done"
  fi
  [ -f "$OUT/$name.json" ] || .venv/bin/rnrdp-client --ckpt "$ck" --episodes "$EPISODES" --seed 1000 --no-progress \
    --json "$OUT/$name.json" > "$OUT/$name.eval.log" 2>&1
  echo "[study] $name: $(tail -n 1 "$OUT/$name.eval.log")"
}
export -f one
export COMMON OUT EPISODES
echo "$JOBS" | tr '|' ' ' | xargs -P 2 -L 1 bash -c 'one "$@"' _
# laddering vs pure-noise start, on the f = 56 network
[ -f "$OUT/f56-noise-init.json" ] || .venv/bin/rnrdp-client --ckpt "$OUT/f56.pt" --init noise --episodes "$EPISODES" \
  --seed 1000 --no-progress --json "$OUT/f56-noise-init.json" > "$OUT/f56-noise-init.eval.log" 2>&1
echo "[study] f56 --init noise: $(tail -n 1 "$OUT/f56-noise-init.eval.log")"
