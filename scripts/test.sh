#!/usr/bin/env bash
# Sets everything up (system Vulkan driver, .venv, .venv-demos, .venv-ms2 with its Vulkan
# layer) and runs the test suite; tests/sim_clients/ms2/ drive .venv-ms2 in subprocesses.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
bash scripts/setup-demos.sh
bash scripts/setup-ms2.sh
# tests/deploy/test_http_routing.py runs deploy/nginx-rnrdp.conf in a real nginx (its own
# prefix and loopback port); the package's own service is kept from starting (policy-rc.d).
if ! command -v nginx >/dev/null && [ ! -x /usr/sbin/nginx ] && [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
  rc=/usr/sbin/policy-rc.d; had_rc=0; [ -e "$rc" ] && had_rc=1
  [ "$had_rc" = 1 ] || { printf '#!/bin/sh\nexit 101\n' > "$rc"; chmod +x "$rc"; }
  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq nginx-light >/dev/null \
    && echo "[test] installed nginx-light" || echo "[test] could not install nginx-light: the nginx test will be skipped"
  [ "$had_rc" = 1 ] || rm -f "$rc"
fi
# The machine has 2 cores; torch's default of one thread per core oversubscribes them as soon
# as a test runs a server and a client side by side.
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
# MuJoCo fixes its GL backend at first import; Adroit camera tests render headless through EGL.
export MUJOCO_GL=${MUJOCO_GL:-egl}
exec .venv/bin/python -m pytest -q -ra "$@"
