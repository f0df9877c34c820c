#!/usr/bin/env bash
# One command regenerates the paper-style results page, docs/paper-tables.md and its
# PNG: lock-step evaluations of every shipped checkpoint with every sampler the paper compares
# (DP-DDPM, DP-DDIM-1/2/4/8; SDP and CP where a task ships them; RNR-DP), the ablation study,
# then the tables with 95% CIs beside the paper's numbers (bench/paper_tables.py).
#   bash scripts/results.sh                                   # everything: many hours on 2 cores
#   TASKS="relocate hammer" MS2_TASKS= ABLATIONS= bash scripts/results.sh    # a part of it
#   RENDER_ONLY=1 bash scripts/results.sh                     # the page from the recorded cells
# Cells already evaluated under $OUT are kept, so re-running resumes.  Each run folds what it
# measured into docs/paper-tables.json (committed), which the page is built from.
set -euo pipefail
cd "$(dirname "$0")/.."
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1} MUJOCO_GL=${MUJOCO_GL:-egl}
EPISODES=${EPISODES:-100}
OUT=${OUT:-runs/results}
CKPTS=${CKPTS:-checkpoints}
TASKS=${TASKS-"relocate door hammer pen rollball pusht stackcube door-rgb"}  # in process (.venv)
MS2_TASKS=${MS2_TASKS-"stackcube-v0 turnfaucet pushchair"}       # served, client in .venv-ms2
ABLATIONS=${ABLATIONS-"Relocate"}                                # scripts/study-ablations.sh, TASK=each
ABLATION_ITERS=${ABLATION_ITERS:-4000}
MEASURED=${MEASURED:-docs/paper-tables.json}
PAGE=${PAGE:-docs/paper-tables.md}  # and its PNG beside it
SAMPLERS=${SAMPLERS:-"ddpm ddim1 ddim2 ddim4 ddim8"}  # DP's (and SDP's ddpm / ddim8 where named here)

cell() {  # task method spec [eval options...]: one in-process lock-step evaluation
  local task=$1 method=$2 spec=$3; shift 3
  case $task in  # the camera tasks in blocks of 50 seeds: an in-process run holds a renderer per episode
    *-rgb) one "$task" "$method@1000" "$spec" 1000 50 "$@"; one "$task" "$method@1050" "$spec" 1050 50 "$@" ;;
    *) one "$task" "$method" "$spec" 1000 "$EPISODES" "$@" ;;
  esac
}
one() {  # task name spec seed episodes [eval options...]
  local task=$1 name=$2 spec=$3 seed=$4 n=$5; shift 5
  local js="$OUT/$task/$name.json"
  [ -s "$js" ] && return 0
  mkdir -p "$OUT/$task"
  echo "[results] $task $name ($n episodes from seed $seed)"
  .venv/bin/rnrdp-client eval --ckpt "$spec" --episodes "$n" --seed "$seed" --no-progress --json "$js" "$@" \
    > "$OUT/$task/$name.log" 2>&1 || { echo "[results] $task $name failed: see $OUT/$task/$name.log"; rm -f "$js"; }
  [ -s "$js" ] && tail -n 1 "$OUT/$task/$name.log"
  return 0
}

if [ -z "${RENDER_ONLY:-}" ]; then
  for task in $TASKS; do
    [ -e "$CKPTS/$task-rnrdp" ] || { echo "[results] $task: no $CKPTS/$task-rnrdp, skipped"; continue; }
    init=(); [ "$task" = door-rgb ] && init=(--init ladder-matched)  # how it ships (docs/results/2026-12-22-laddering.md)
    cell "$task" rnrdp "$CKPTS/$task-rnrdp" "${init[@]}"
    for s in $SAMPLERS; do
      # the camera policies: DDIM-8 and DDPM only (a camera step renders in 100-300 ms)
      case $task in *-rgb) [ "$s" = ddim8 ] || [ "$s" = ddpm ] || continue ;; esac
      cell "$task" "dp-$s" "$CKPTS/$task-dp:$s"
    done
    if [ -e "$CKPTS/$task-sdp" ]; then
      for s in ddpm ddim8; do
        if [[ " $SAMPLERS " == *" $s "* ]]; then cell "$task" "sdp-$s" "$CKPTS/$task-sdp:$s"; fi
      done
    fi
    if [ -e "$CKPTS/$task-edm" ]; then cell "$task" edm "$CKPTS/$task-edm:heun80"; fi
    if [ -e "$CKPTS/$task-cp" ]; then cell "$task" cp-cm1 "$CKPTS/$task-cp:cm1"; cell "$task" cp-cm8 "$CKPTS/$task-cp:cm8"; fi
  done
  if [ -n "$MS2_TASKS" ]; then
    if [ -x .venv-ms2/bin/rnrdp-client ]; then
      TASKS="$MS2_TASKS" MODES=sync DP_SAMPLERS=${SAMPLERS// /,} EPISODES=$EPISODES OUT="$OUT/served" CKPTS=$CKPTS \
        bash scripts/eval-shipped.sh
    else
      echo "[results] $MS2_TASKS: no .venv-ms2 (bash scripts/setup-ms2.sh), skipped"
    fi
  fi
  for task in $ABLATIONS; do
    t=$(echo "$task" | tr '[:upper:]' '[:lower:]')
    TASK=$task ITERS=$ABLATION_ITERS EPISODES=$EPISODES OUT="$OUT/ablate/$t-$ABLATION_ITERS" bash scripts/study-ablations.sh
  done
  .venv/bin/python bench/paper_tables.py collect "$OUT" --into "$MEASURED"
fi
.venv/bin/python bench/paper_tables.py render "$MEASURED" --out "$PAGE" --png "${PAGE%.md}.png"
