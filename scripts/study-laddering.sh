#!/usr/bin/env bash
# The laddering-labels study (docs/results/2026-12-22-laddering.md): every shipped RNR-DP
# under --init ladder, ladder-matched and noise, lock-step, in process, the same seeds,
# then the table and the PNG.  Hours on 2 cores (the camera Door runs dominate).
#   bash scripts/study-laddering.sh                    # every task
#   TASKS="relocate door" bash scripts/study-laddering.sh
# A result already in $OUT is kept (re-running resumes).
set -euo pipefail
cd "$(dirname "$0")/.."
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1} MUJOCO_GL=${MUJOCO_GL:-egl}
OUT=${OUT:-runs/laddering}
CKPTS=${CKPTS:-checkpoints}
TASKS=${TASKS:-"relocate door stackcube rollball door-rgb"}
mkdir -p "$OUT"
run() {  # task episodes seed init
  local out="$OUT/$1-$4-s$3.json"
  [ -s "$out" ] && return 0
  echo "[laddering] $1 --init $4, seeds $3.. ($2 episodes)"
  .venv/bin/rnrdp-client eval --ckpt "$CKPTS/$1-rnrdp" --init "$4" --episodes "$2" --seed "$3" --no-progress \
    --json "$out" | tail -n 1
}
for task in $TASKS; do
  for init in ladder ladder-matched noise; do
    case $task in
      relocate) run relocate 400 1000 "$init" ;;
      # 50 at a time: an in-process run holds one MuJoCo renderer per episode
      door-rgb) run door-rgb 50 1000 "$init"; run door-rgb 50 1050 "$init" ;;
      *) run "$task" 100 1000 "$init" ;;
    esac
  done
done
.venv/bin/python bench/init_study.py "$OUT" --png "$OUT/laddering.png"
