#!/usr/bin/env bash
# The paper's ablations (its Section 5.5 and the appendix's schedule table) at a budget where
# the shipped recipe works: each variant trained from the same demos at ITERS iterations,
# then scored lock-step in process on the same EPISODES seeds from 1000.  The base is the
# shipped state recipe (scripts/train-shipped.sh: f = 24, min-SNR, sample prediction, the
# 60/40 mixture; 70% on Relocate at 4000), and each row changes one setting:
#   schedule: linear, random, the SDP paper's 67/33 split (--p-linear 0.33), chunk-wise (8)
#   f: 16, 32, 48            prediction: epsilon, v            loss: uniform (the paper's)
#   slotdecay: slot j's loss weighted 0.9^j (not in the paper; only slot 0 is executed)
#   init (no retraining, on the base): pure noise, matched-label laddering
# plus the base at a second training seed, which sizes the seed-to-seed spread (any row
# takes -seedN: ROWS="linear-seed1 random-seed1" trains those at seed N).
#   TASK=Relocate ITERS=4000 bash scripts/study-ablations.sh     # ~1 h on 2 cores
#   TASK=Door DATA=data/adroit/rnrdp/door/observed-v0 ROWS="base linear random" bash scripts/study-ablations.sh
# Two lanes in parallel, one thread each; re-running skips what is done and resumes a run
# that was cut off.  Then the table and the PNG:
#   .venv/bin/python bench/study_table.py runs/ablate/relocate-4000 --png runs/ablate/relocate-4000/ablations.png
set -euo pipefail
cd "$(dirname "$0")/.."
TASK=${TASK:-Relocate}
task=$(echo "$TASK" | tr '[:upper:]' '[:lower:]')
ITERS=${ITERS:-4000}
EPISODES=${EPISODES:-100}
DATA=${DATA:-data/adroit/rnrdp/$task/observed-v0}
OUT=${OUT:-runs/ablate/$task-$ITERS}
LANES=${LANES:-2}
ROWS=${ROWS:-"base base-seed1 linear random p33 chunkwise f16 f32 f48 epsilon v uniform-loss"}
[ -d "$DATA" ] || [ -f "$DATA" ] || { echo "study-ablations: no demos at $DATA (rnrdp-demos adroit --env $TASK --n 100 --out data/adroit)" >&2; exit 2; }
mkdir -p "$OUT"
export OMP_NUM_THREADS=1 MUJOCO_GL=${MUJOCO_GL:-egl}
COMMON="--data $DATA --task $TASK --policy rnrdp --iters $ITERS --batch-size 64 --lr 5e-4 --down-dims 32,64,128
        --full-res-skip --device cpu --ckpt-every 500 --no-progress --precision auto"
overrides() {  # the row's change to the shipped recipe; ROW-seedN: the same at training seed N
  local base="-f 24 --loss-weight min-snr --prediction-type sample"
  case $1 in
    *-seed[0-9]*) echo "$(overrides "${1%-seed*}") --seed ${1##*-seed}" ;;
    base) echo "$base" ;;
    linear|random) echo "$base --schedule $1" ;;
    p33) echo "$base --p-linear 0.33" ;;
    chunkwise) echo "$base --schedule chunkwise --schedule-chunk 8" ;;
    f16|f32|f48) echo "${base/-f 24/-f ${1#f}}" ;;
    epsilon) echo "${base/sample/epsilon}" ;;
    v) echo "${base/sample/v_prediction}" ;;
    uniform-loss) echo "${base/min-snr/uniform}" ;;
    slotdecay) echo "$base --slot-decay 0.9" ;;  # not the paper's: slot j's loss weighted 0.9^j
    *) echo "study-ablations: unknown row $1" >&2; return 2 ;;
  esac
}
evaluate() {  # name checkpoint [client options...]
  local name=$1 ck=$2; shift 2
  [ -s "$OUT/$name.json" ] || .venv/bin/rnrdp-client eval --ckpt "$ck" --episodes "$EPISODES" --seed 1000 --no-progress \
    --json "$OUT/$name.json" "$@" > "$OUT/$name.eval.log" 2>&1
  echo "[ablate] $name: $(tail -n 1 "$OUT/$name.eval.log")"
}
one() {  # row
  local name=$1 ck="$OUT/$1.pt" ov
  ov=$(overrides "$name")
  if [ ! -f "$OUT/$name.done" ]; then
    local resume=(); [ -f "$ck.resume" ] && resume=(--resume)
    # shellcheck disable=SC2086  # COMMON and the overrides are word lists
    .venv/bin/rnrdp-train $COMMON $ov --out "$ck" "${resume[@]}" > "$OUT/$name.train.log" 2>&1 \
      || { echo "[ablate] $name: training failed, see $OUT/$name.train.log"; return 1; }
    touch "$OUT/$name.done"
  fi
  evaluate "$name" "$ck"
}
export -f one overrides evaluate
export COMMON OUT EPISODES
printf '%s\n' $ROWS | xargs -P "$LANES" -I{} bash -c 'one {}' || echo "[ablate] a row failed; the others are kept"
if [ -f "$OUT/base.done" ]; then
  evaluate base-noise-init "$OUT/base.pt" --init noise
  evaluate base-ladder-matched "$OUT/base.pt" --init ladder-matched
fi
