#!/usr/bin/env bash
# Creates .venv-demos/: the interpreter that runs ManiSkill3's motion planner.
#
# mplib==0.1.1 (the planner ManiSkill 3.0.1 uses) segfaults under numpy 2, and the
# main .venv has numpy 2, so the planner gets its own venv with numpy<2.
# `rnrdp-demos maniskill` (run from the main venv) calls .venv-demos/bin/python for
# the planning and replay steps.
#
# Idempotent: a second run only checks.  Usage: scripts/setup-demos.sh
# Needs the Mesa lavapipe Vulkan driver that scripts/setup.sh installs.
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$(pwd)
PY=${PYTHON:-python3}
VENV="$ROOT/.venv-demos"
log() { printf '[setup-demos] %s\n' "$*" >&2; }

check() {
  "$VENV/bin/python" - <<'PY' 2>/dev/null
import sys
import numpy, torch, h5py, tqdm, mplib, mani_skill  # noqa: F401
from importlib.metadata import version
ok = (
    numpy.__version__.split(".")[0] == "1"
    and torch.__version__.split("+")[0] == "2.13.0"
    and version("mani-skill") == "3.0.1"
    and version("mplib") == "0.1.1"
)
sys.exit(0 if ok else 1)
PY
}

if [ -x "$VENV/bin/python" ] && check; then
  log ".venv-demos already complete: $("$VENV/bin/python" -c 'import numpy, torch; print("numpy", numpy.__version__, "torch", torch.__version__)')"
  exit 0
fi

if [ ! -x "$VENV/bin/python" ]; then
  log "creating $VENV"
  "$PY" -m venv "$VENV"
  "$VENV/bin/pip" install -q --upgrade pip
fi

# torch first and on its own: a bare torch requirement (mani-skill has one) would
# otherwise resolve to a multi-GB CUDA build; with 2.13.0 (CPU) present it is satisfied.
if ! "$VENV/bin/python" -c 'import torch, sys; sys.exit(torch.__version__.split("+")[0] != "2.13.0")' 2>/dev/null; then
  log "installing torch==2.13.0 (CPU) into .venv-demos"
  "$VENV/bin/pip" install -q torch==2.13.0
fi

# numpy<2 is pinned in the same command so nothing in the set can lift it to 2.x.
log "installing numpy<2, mani-skill==3.0.1, mplib==0.1.1, tqdm, h5py into .venv-demos"
"$VENV/bin/pip" install -q "numpy<2" "torch==2.13.0" "mani-skill==3.0.1" "mplib==0.1.1" tqdm h5py

if ! check; then
  log "ERROR: .venv-demos is incomplete after install (see pip output above)"
  exit 1
fi
log "done: $("$VENV/bin/python" -c 'import numpy, torch; print("numpy", numpy.__version__, "torch", torch.__version__)')"
