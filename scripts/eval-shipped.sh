#!/usr/bin/env bash
# Measures the shipped checkpoints with rnrdp-client: for each task, RNR-DP, DP-DDPM and
# DP-DDIM-8 (one DP checkpoint served with two samplers), SDP with the same samplers and CP
# one-step and 8-step where a task ships <task>-sdp / <task>-cp, EPISODES episodes with fixed seeds,
# in lock-step and in --realtime mode, then prints the table docs/results/2026-12-15-shipped-checkpoints.md shows.
#   TASKS="stackcube relocate door" EPISODES=100 SESSIONS=4 MODES="sync realtime" bash scripts/eval-shipped.sh
#   CKPTS=runs/door12k TASKS=door MODES=realtime OUT=runs/eval-door12k bash scripts/eval-shipped.sh   (a candidate pair)
# TASKS may also name hammer and pen (Adroit), rollball and pusht (ManiSkill3 RollBall-v1, PushT-v1) and the ManiSkill2 tasks stackcube-v0, turnfaucet, pushchair (client from .venv-ms2).
# (lock-step outcomes equal the in-process ones: rnrdp-client --ckpt, much faster for DP-DDPM)
set -euo pipefail
cd "$(dirname "$0")/.."
TASKS=${TASKS:-"stackcube relocate door"}
EPISODES=${EPISODES:-100}
SESSIONS=${SESSIONS:-4}
MODES=${MODES:-"sync realtime"}
DP_SAMPLERS=${DP_SAMPLERS:-ddim8,ddpm}  # DP_SAMPLERS=ddim8 skips the slow 100-NFE DDPM runs
OUT=${OUT:-runs/eval}
CKPTS=${CKPTS:-checkpoints}  # where <task>-rnrdp and <task>-dp are (a candidate pair before it ships)
PY=.venv/bin/python
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
mkdir -p "$OUT"

for task in $TASKS; do
  CLIENT=.venv/bin/rnrdp-client
  case $task in
    stackcube) ENV_NAME=StackCube ;;
    relocate) ENV_NAME=Relocate ;;
    door) ENV_NAME=Door ;;
    hammer) ENV_NAME=Hammer ;;
    pen) ENV_NAME=Pen ;;
    rollball) ENV_NAME=RollBall ;;
    pusht) ENV_NAME=PushT ;;
    # ManiSkill2 tasks: the client from .venv-ms2 (scripts/setup-ms2.sh); the server stays in .venv.
    # TurnFaucet / PushChair use $MS2_ASSET_DIR's models (stand-in assets where no real ones are).
    stackcube-v0) ENV_NAME=StackCube-v0; CLIENT=.venv-ms2/bin/rnrdp-client ;;
    turnfaucet) ENV_NAME=TurnFaucet; CLIENT=.venv-ms2/bin/rnrdp-client ;;
    pushchair) ENV_NAME=PushChair; CLIENT=.venv-ms2/bin/rnrdp-client ;;
    *) echo "unknown task $task" >&2; exit 2 ;;
  esac
  PORT=$($PY -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
  SDP=(); SDP_MODELS=""
  if [ -e "$CKPTS/$task-sdp" ]; then  # Streaming Diffusion Policy, where a task ships one: the same samplers
    SDP=(--ckpt "$CKPTS/$task-sdp"); SDP_MODELS=$(printf " $task-sdp-%s" ${DP_SAMPLERS//,/ })
  fi
  if [ -e "$CKPTS/$task-cp" ]; then  # Consistency Policy: one step and the 8-step chain
    SDP+=(--ckpt "$CKPTS/$task-cp"); SDP_MODELS+=" $task-cp-cm1 $task-cp-cm8"
  fi
  .venv/bin/rnrdp-serve --ckpt "$CKPTS/$task-rnrdp" --ckpt "$CKPTS/$task-dp" "${SDP[@]}" \
    --dp-samplers "$DP_SAMPLERS" --http "127.0.0.1:$PORT" > "$OUT/$task-server.log" 2>&1 &
  SERVER=$!
  trap 'kill "$SERVER" 2>/dev/null || true' EXIT
  for _ in $(seq 1 120); do
    grep -q "rnrdp-serve ready" "$OUT/$task-server.log" 2>/dev/null && break
    kill -0 "$SERVER" 2>/dev/null || { cat "$OUT/$task-server.log" >&2; exit 1; }
    sleep 0.5
  done
  for model in "$task-rnrdp" $(printf " $task-dp-%s" ${DP_SAMPLERS//,/ }) $SDP_MODELS; do
    for mode in $MODES; do
      flag=(); [ "$mode" = realtime ] && flag=(--realtime)
      echo "[eval] $model $mode"
      "$CLIENT" --env "$ENV_NAME" --server "http://127.0.0.1:$PORT" --model "$model" \
        --episodes "$EPISODES" --seed 1000 --sessions "$SESSIONS" "${flag[@]}" --no-progress \
        --out "$OUT/$model-$mode" > "$OUT/$model-$mode.log" 2>&1 || echo "[eval] $model $mode failed: see $OUT/$model-$mode.log"
    done
  done
  kill "$SERVER"; wait "$SERVER" 2>/dev/null || true
  trap - EXIT
done
$PY bench/results_table.py "$OUT"
