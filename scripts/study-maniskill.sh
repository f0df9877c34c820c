#!/usr/bin/env bash
# The ManiSkill RNR-DP settings studies (docs/results/2026-12-15-rnrdp-settings.md):
# for each task, a recipe and iteration budget with one thing changed, each scored lock-step
# over HTTP (4 sessions, seeds from 1000) on the demos the checkpoints are trained on.
# ManiSkill2 (.venv-ms2 client): the shipped recipe with epsilon prediction at f = 32 or sample
# prediction at f = 56.  ManiSkill3 StackCube (.venv client): the shipped Adroit recipe (sample,
# f = 24, min-SNR loss) against stackcube-rnrdp's prediction and f (epsilon, f = 32; the
# recipe's min-SNR loss) and the same at f = 56, and DP with the Adroit recipe (sample).  Demos:
#   .venv-ms2/bin/rnrdp-demos ms2-assets --out data
#   .venv-ms2/bin/rnrdp-demos ms2 --env StackCube-v0 --n 300 --out data/stackcube-v0   (TurnFaucet, PushChair: --n 100)
#   .venv/bin/rnrdp-demos maniskill --env StackCube --n 300 --out data/stackcube
#   bash scripts/study-maniskill.sh              # OUT=runs/study-maniskill; VARIANTS="tf-eps-f32 ..." for a subset
# Interrupted trainings resume on the next call.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-runs/study-maniskill}
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1} MS2_ASSET_DIR=${MS2_ASSET_DIR:-data}
mkdir -p "$OUT"
SC3=data/stackcube/trajectory.state.pd_ee_delta_pos.physx_cpu.h5
# name task policy data iterations episodes flags
ALL="tf-eps-f32|TurnFaucet|rnrdp|data/turnfaucet/trajectory.h5|1500|100|--prediction-type epsilon --buffer-size 32
tf-f56|TurnFaucet|rnrdp|data/turnfaucet/trajectory.h5|1500|100|--prediction-type sample --buffer-size 56
sc2-eps-f32|StackCube-v0|rnrdp|data/stackcube-v0/trajectory.h5|2000|100|--prediction-type epsilon --buffer-size 32
sc2-f56|StackCube-v0|rnrdp|data/stackcube-v0/trajectory.h5|2000|100|--prediction-type sample --buffer-size 56
pc-eps-f32|PushChair|rnrdp|data/pushchair/trajectory.h5|1500|50|--prediction-type epsilon --buffer-size 32
pc-f56|PushChair|rnrdp|data/pushchair/trajectory.h5|1500|50|--prediction-type sample --buffer-size 56
sc3-f24|StackCube|rnrdp|$SC3|6000|100|--prediction-type sample --buffer-size 24 --loss-weight min-snr
sc3-eps-f32|StackCube|rnrdp|$SC3|6000|100|--prediction-type epsilon --buffer-size 32
sc3-eps-f56|StackCube|rnrdp|$SC3|6000|100|--prediction-type epsilon --buffer-size 56
sc3-dp|StackCube|dp|$SC3|6000|100|--prediction-type sample"
VARIANTS=${VARIANTS:-$(cut -d'|' -f1 <<< "$ALL" | tr '\n' ' ')}
while IFS='|' read -r name task policy data iters eps flags; do
  [[ " $VARIANTS " == *" $name "* ]] || continue
  case $task in StackCube-v0|TurnFaucet|PushChair) client=.venv-ms2/bin/rnrdp-client ;; *) client=.venv/bin/rnrdp-client ;; esac
  ck=$OUT/$name.pt
  if [ ! -f "$ck.done" ]; then
    resume=(); [ -f "$ck" ] && resume=(--resume)
    # shellcheck disable=SC2086
    .venv/bin/rnrdp-train --data "$data" --task "$task" --policy "$policy" --out "$ck" --iters "$iters" \
      --batch-size 64 --lr 5e-4 --down-dims 32,64,128 --full-res-skip --precision auto --device cpu \
      --ckpt-every 500 --no-progress $flags "${resume[@]}" > "$OUT/train-$name.log" 2>&1
    touch "$ck.done"
  fi
  spec=$name=$ck; [ "$policy" = dp ] && spec=$spec:ddim8
  port=$(.venv/bin/python -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
  .venv/bin/rnrdp-serve --ckpt "$spec" --http "127.0.0.1:$port" > "$OUT/serve-$name.log" 2>&1 &
  srv=$!
  for _ in $(seq 1 600); do grep -q "rnrdp-serve ready" "$OUT/serve-$name.log" && break; sleep 0.5; done
  "$client" --env "$task" --server "http://127.0.0.1:$port" --model "$name" --episodes "$eps" \
    --seed 1000 --sessions 4 --no-progress --out "$OUT/eval-$name" > "$OUT/eval-$name.log" 2>&1 || true
  kill "$srv"; wait "$srv" 2>/dev/null || true
  echo "[study-maniskill] $name: $(grep -i 'success (95% CI)' "$OUT/eval-$name.log" || echo "eval failed: see $OUT/eval-$name.log")"
done <<< "$ALL"
