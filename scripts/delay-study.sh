#!/usr/bin/env bash
# The delay study (docs/results/2026-12-21-delay.md): every execution mode of one task's
# shipped pair, served side by side by one rnrdp-serve and driven in real time on the real
# simulator at the task's control rate, against
#   * the server's compute delay (--axis forward: every forward FORWARD ms longer, a slower
#     machine; DP's 8-NFE chunk then takes 8x that, which async / rtc hide), and
#   * the network's delay (--axis latency: every reply LATENCY ms late at the client).
# Models: rnrdp (a relay step per act), rnrdp-pipelined, dp-sync (DDIM-8), dp-async and
# dp-rtc (DDIM-8, d automatic: measured chunk time + knob over the control period).
#   ENV=RollBall TARGET_EPISODES=100 CURVE_EPISODES=20 SESSIONS=4 bash scripts/delay-study.sh
set -euo pipefail
cd "$(dirname "$0")/.."
ENV=${ENV:-Relocate}
TASK=$(echo "$ENV" | tr '[:upper:]' '[:lower:]')
TARGET_EPISODES=${TARGET_EPISODES:-100}  # at the target delays: 0 and FORWARD_TARGET
CURVE_EPISODES=${CURVE_EPISODES:-20}     # at the other delays
SESSIONS=${SESSIONS:-4}
FORWARD_TARGET=${FORWARD_TARGET:-2}
FORWARD_CURVE=${FORWARD_CURVE:-5,10}
LATENCY_CURVE=${LATENCY_CURVE:-0,10,20}
OUT=${OUT:-docs/results/delay}
C=$PWD/checkpoints
MODELS="rnrdp=$C/$TASK-rnrdp,rnrdp-pipelined=$C/$TASK-rnrdp:pipelined,dp-sync=$C/$TASK-dp:ddim8"
MODELS="$MODELS,dp-async=$C/$TASK-dp:ddim8-async,dp-rtc=$C/$TASK-dp:ddim8-rtc"
mkdir -p "$OUT"
export OMP_NUM_THREADS=1
sweep() {  # name axis delays episodes
  echo "[delay-study] $ENV $1: --axis $2 --delays $3, $4 episodes, $(cut -d' ' -f1-3 /proc/loadavg) load"
  .venv/bin/python bench/delay_sweep.py --env "$ENV" --models "$MODELS" --axis "$2" --delays "$3" \
    --episodes "$4" --sessions "$SESSIONS" --json "$OUT/$TASK-$1.json" --png "$OUT/$TASK-$1.png" --no-progress \
    | tee "$OUT/$TASK-$1.txt"
}
sweep forward-target forward "0,$FORWARD_TARGET" "$TARGET_EPISODES"
sweep forward-curve forward "$FORWARD_CURVE" "$CURVE_EPISODES"
sweep latency latency "$LATENCY_CURVE" "$CURVE_EPISODES"
