#!/usr/bin/env bash
# Sets everything up (system Vulkan driver, .venv, .venv-demos, .venv-ms2 with its Vulkan
# layer) and runs the test suite; tests/sim_clients/ms2/ drive .venv-ms2 in subprocesses.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
bash scripts/setup-demos.sh
bash scripts/setup-ms2.sh
# The machine has 2 cores; torch's default of one thread per core oversubscribes them as soon
# as a test runs a server and a client side by side.
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
# MuJoCo fixes its GL backend at first import; Adroit camera tests render headless through EGL.
export MUJOCO_GL=${MUJOCO_GL:-egl}
exec .venv/bin/python -m pytest -q -ra "$@"
