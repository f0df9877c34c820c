#!/usr/bin/env bash
# The main job on the shipped default: set everything up, serve the shipped RNR-DP Relocate
# checkpoint, run a handful of real Adroit Relocate episodes against it over HTTP, print the
# report and where the plots are, and stop the server.
#   EPISODES=5 CKPT=checkpoints/relocate-rnrdp ENV=Relocate bash scripts/quickstart.sh
set -euo pipefail
cd "$(dirname "$0")/.."
EPISODES=${EPISODES:-5}
CKPT=${CKPT:-checkpoints/relocate-rnrdp}
ENV_NAME=${ENV:-Relocate}
OUT=${OUT:-runs/quickstart}

bash scripts/setup.sh
PY=.venv/bin/python
[ -e "$CKPT" ] || { echo "quickstart: $CKPT is missing (see docs/results/2026-12-15-shipped-checkpoints.md)" >&2; exit 1; }
PORT=$($PY -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
URL="http://127.0.0.1:$PORT"
mkdir -p "$OUT"
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}

.venv/bin/rnrdp-serve --ckpt "$CKPT" --http "127.0.0.1:$PORT" > "$OUT/server.log" 2>&1 &
SERVER=$!
trap 'kill "$SERVER" 2>/dev/null || true; wait "$SERVER" 2>/dev/null || true' EXIT

echo "[quickstart] waiting for $URL/healthz (server pid $SERVER, log $OUT/server.log)"
for _ in $(seq 1 120); do
  if $PY -c "import urllib.request; urllib.request.urlopen('$URL/healthz', timeout=1)" 2>/dev/null; then
    break
  fi
  kill -0 "$SERVER" 2>/dev/null || { echo "[quickstart] server exited:" >&2; cat "$OUT/server.log" >&2; exit 1; }
  sleep 0.5
done

.venv/bin/rnrdp-client --env "$ENV_NAME" --server "$URL" --episodes "$EPISODES" --seed 0 --out "$OUT"
echo "[quickstart] report and plots in $OUT/:"
ls -1 "$OUT"
