#!/usr/bin/env bash
# Usage: scripts/test.sh [--fast] [pytest args...]
#
# With no flag (what CI runs, .ci/run): sets everything up (system Vulkan driver, .venv,
# .venv-demos, .venv-ms2 with its Vulkan layer, nginx) and runs every tier of the suite;
# tests/sim_clients/ms2/ drive .venv-ms2 in subprocesses.
#
# --fast: the unit tier (pytest -m unit, see tests/conftest.py) on the main environment only,
# in under 2 minutes on 2 cores.  scripts/setup.sh runs only when .venv is missing or
# pyproject.toml / client/pyproject.toml / scripts/setup.sh changed since it last ran (its
# editable reinstall alone takes most of a minute even when nothing changed).
#
# Extra arguments go to pytest after the script's own (a later -m replaces --fast's).
set -euo pipefail
cd "$(dirname "$0")/.."

fast=0
if [ "${1:-}" = "--fast" ]; then
  fast=1
  shift
fi

# What the main environment was last set up from; written after a successful setup.sh.
STAMP=.venv/.rnrdp-setup.sha256
setup_inputs() { cat pyproject.toml client/pyproject.toml scripts/setup.sh 2>/dev/null | sha256sum | cut -d' ' -f1; }
setup_main() {
  if [ "$fast" = 1 ] && [ -x .venv/bin/python ] && [ "$(cat "$STAMP" 2>/dev/null)" = "$(setup_inputs)" ]; then
    echo "[test] .venv is set up from this pyproject.toml and setup.sh: not running scripts/setup.sh"
    return 0
  fi
  bash scripts/setup.sh
  setup_inputs > "$STAMP"
}

# The machine has 2 cores; torch's default of one thread per core oversubscribes them as soon
# as a test runs a server and a client side by side.
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
# MuJoCo fixes its GL backend at first import; Adroit camera tests render headless through EGL.
export MUJOCO_GL=${MUJOCO_GL:-egl}

if [ "$fast" = 1 ]; then
  setup_main
  # a unit test takes seconds: one that hangs fails in two minutes instead of the suite's ten
  exec .venv/bin/python -m pytest -q -ra -m unit --timeout 120 "$@"
fi

setup_main
bash scripts/setup-demos.sh
bash scripts/setup-ms2.sh
# tests/server/test_openpi_ws.py drives the real openpi-client package from its own venv
bash scripts/setup-openpi.sh
# tests/deploy/test_http_routing.py runs deploy/nginx-rnrdp.conf in a real nginx (its own
# prefix and loopback port); the package's own service is kept from starting (policy-rc.d).
if ! command -v nginx >/dev/null && [ ! -x /usr/sbin/nginx ] && [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
  rc=/usr/sbin/policy-rc.d; had_rc=0; [ -e "$rc" ] && had_rc=1
  [ "$had_rc" = 1 ] || { printf '#!/bin/sh\nexit 101\n' > "$rc"; chmod +x "$rc"; }
  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq nginx-light >/dev/null \
    && echo "[test] installed nginx-light" || echo "[test] could not install nginx-light: the nginx test will be skipped"
  [ "$had_rc" = 1 ] || rm -f "$rc"
fi
exec .venv/bin/python -m pytest -q -ra "$@"
