#!/usr/bin/env bash
# Creates .venv-ms2/: the interpreter for the ManiSkill2 tasks (StackCube-v0, TurnFaucet,
# PushChair), with the Vulkan layer sapien 2 needs on Mesa lavapipe.
#
#   - system (root + apt-get): a Vulkan driver (Mesa lavapipe), the loader, vulkan-tools,
#     gcc and libvulkan-dev (headers for the layer);
#   - .venv-ms2/ with rnrdp[maniskill2] (mani-skill2==0.5.3, sapien 2.2.2; numpy+msgpack
#     client, no torch: nothing in the extra needs it);
#   - deploy/vk-layer/ built into .venv-ms2/share/rnrdp/vk-layer/ (rnrdp_sim turns it on
#     for ManiSkill2 processes only; ManiSkill3's setup in scripts/setup.sh is untouched);
#   - a check that a sapien 2 renderer can be created.
#
# Idempotent: a second run only checks.  Usage: scripts/setup-ms2.sh [--no-system]
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$(pwd)
PY=${PYTHON:-python3}
VENV="$ROOT/.venv-ms2"
LAYER_SRC="$ROOT/deploy/vk-layer"
LAYER_DIR="$VENV/share/rnrdp/vk-layer"
log() { printf '[setup-ms2] %s\n' "$*" >&2; }
T0=$(date +%s)

install_system() {
  local need=()
  for pkg in mesa-vulkan-drivers libvulkan1 libvulkan-dev vulkan-tools gcc libc6-dev; do
    dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q 'install ok installed' || need+=("$pkg")
  done
  if [ ${#need[@]} -eq 0 ]; then
    log "system packages present (mesa-vulkan-drivers $(dpkg-query -W -f='${Version}' mesa-vulkan-drivers))"
    return 0
  fi
  if [ "$(id -u)" != 0 ] || ! command -v apt-get >/dev/null; then
    log "ERROR: missing ${need[*]} and not root (or no apt-get): install them, or rerun as root"
    exit 1
  fi
  log "installing ${need[*]}"
  apt-get update -qq
  # An installed Mesa is kept as it is.  The one tested is Mesa 25 from bookworm-backports,
  # which scripts/setup.sh (run first by scripts/test.sh) sets up; take it from there when
  # that suite is configured.
  local target=()
  if apt-cache policy 2>/dev/null | grep -q 'bookworm-backports'; then target=(-t bookworm-backports); fi
  [ ${#target[@]} -gt 0 ] || log "note: no bookworm-backports suite; installing the default Mesa (Mesa 25 is the tested one: run scripts/setup.sh first)"
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${target[@]}" "${need[@]}" >/dev/null
}

venv_ok() {
  "$VENV/bin/python" - <<'PY' 2>/dev/null
import sys
from importlib.metadata import version
import numpy, sapien.core, mani_skill2, rnrdp_client, rnrdp_sim  # noqa: F401
ok = version("mani-skill2") == "0.5.3" and version("sapien") == "2.2.2"
# the editable install must point at this checkout, not another one
import pathlib; ok = ok and pathlib.Path(rnrdp_sim.__file__).resolve().parents[2] == pathlib.Path.cwd().resolve()
sys.exit(0 if ok else 1)
PY
}

make_venv() {
  if [ -x "$VENV/bin/python" ] && venv_ok; then
    log ".venv-ms2 already has mani-skill2 $("$VENV/bin/python" -c 'from importlib.metadata import version as v; print(v("mani-skill2"), "sapien", v("sapien"))')"
    return 0
  fi
  if [ ! -x "$VENV/bin/python" ]; then
    log "creating $VENV"
    "$PY" -m venv "$VENV"
    "$VENV/bin/pip" install -q --upgrade pip
  fi
  log "installing rnrdp[maniskill2] into .venv-ms2"
  "$VENV/bin/pip" install -q -e "$ROOT[maniskill2]"
  if ! venv_ok; then
    log "ERROR: .venv-ms2 is incomplete after install (see pip output above)"
    exit 1
  fi
}

build_layer() {
  local so="$LAYER_DIR/librnrdp_fake_ext.so" manifest="$LAYER_DIR/rnrdp_fake_ext.json"
  mkdir -p "$LAYER_DIR"
  if [ -f "$so" ] && [ "$so" -nt "$LAYER_SRC/rnrdp_fake_ext.c" ] && [ -f "$manifest" ] \
     && [ "$manifest" -nt "$LAYER_SRC/rnrdp_fake_ext.json.in" ]; then
    log "Vulkan layer already built ($so)"
    return 0
  fi
  log "building the Vulkan layer into $LAYER_DIR"
  gcc -shared -fPIC -O2 -Wall -Wextra -fvisibility=hidden -o "$so.tmp" "$LAYER_SRC/rnrdp_fake_ext.c" -lpthread
  mv "$so.tmp" "$so"
  sed "s#@LIBRARY@#$so#" "$LAYER_SRC/rnrdp_fake_ext.json.in" > "$manifest"
}

[ "${1:-}" = "--no-system" ] || install_system
make_venv
build_layer
# -m runs from the repo root: its rnrdp_sim is this checkout's (editable install).
if ! msg=$("$VENV/bin/python" -m rnrdp_sim.ms2_vulkan 2>&1 | grep -v -e GLFW -e 'Continue without'); then
  log "ERROR: $msg"
  exit 1
fi
log "$msg"
log "done in $(( $(date +%s) - T0 )) s"
