#!/usr/bin/env bash
# Creates .venv-openpi/: a throwaway interpreter holding openpi's own client
# (openpi-client==0.1.2 from the package index), which tests/server/test_openpi_ws.py drives
# against a real `rnrdp-serve --openpi-ws`.  Kept apart from .venv so that the suite
# talks to the server through the client package exactly as a robot installs it.
#
# Idempotent: when .venv-openpi/ exists and imports the client at that version, nothing is
# done.  Usage: scripts/setup-openpi.sh   (PYTHON=python3.x picks the interpreter)
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
VENV="$(pwd)/.venv-openpi"
VERSION=0.1.2
log() { printf '[setup-openpi] %s\n' "$*" >&2; }

ok() {
  [ -x "$VENV/bin/python" ] && "$VENV/bin/python" - "$VERSION" <<'PY' 2>/dev/null
import sys
from importlib.metadata import version

import openpi_client.websocket_client_policy  # noqa: F401 - the import is the check

sys.exit(0 if version("openpi-client") == sys.argv[1] else 1)
PY
}

if ok; then
  log "$VENV has openpi-client $VERSION"
  exit 0
fi
if [ -e "$VENV" ]; then
  log "$VENV does not import openpi-client $VERSION: making it again"
  rm -rf "$VENV"
fi
"$PY" -m venv "$VENV"
# typing-extensions: websocket_client_policy imports it, but 0.1.2 does not declare it
"$VENV/bin/python" -m pip install -q --disable-pip-version-check "openpi-client==$VERSION" typing-extensions
if ! ok; then
  log "ERROR: openpi-client $VERSION installed into $VENV but does not import"
  exit 1
fi
log "made $VENV (openpi-client $VERSION)"
