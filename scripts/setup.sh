#!/usr/bin/env bash
# Sets up everything rnrdp needs on a fresh Debian bookworm machine:
#   - Mesa 25 lavapipe (ManiSkill3 needs a Vulkan device even for state obs),
#   - Mesa EGL and OSMesa (MuJoCo's offscreen renderer for Adroit camera frames, MUJOCO_GL=egl|osmesa),
#   - .venv/ with torch==2.13.0 (CPU wheel) first, then the project and its extras.
# Idempotent: a second run only checks.  Usage: scripts/setup.sh [--no-system]
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$(pwd)
PY=${PYTHON:-python3}
log() { printf '[setup] %s\n' "$*" >&2; }

install_lavapipe() {
  # Bookworm's own Mesa 22 lacks VK_KHR_external_semaphore_fd; SAPIEN needs the 25.x backport.
  if dpkg-query -W -f='${Version}' mesa-vulkan-drivers 2>/dev/null | grep -qE '^(2[5-9]|[3-9][0-9])\.'; then
    log "mesa-vulkan-drivers $(dpkg-query -W -f='${Version}' mesa-vulkan-drivers) already installed"
    return 0
  fi
  if [ "$(id -u)" != 0 ] || ! command -v apt-get >/dev/null; then
    log "not root or no apt-get: skipping Mesa lavapipe (ManiSkill tests will be skipped)"
    return 0
  fi
  local src=/etc/apt/sources.list.d/debian.sources
  local bp=/etc/apt/sources.list.d/bookworm-backports.sources
  if [ ! -f "$bp" ]; then
    # Reuse the mirror the machine is already configured with.
    local uri
    uri=$(awk '/^URIs:/{print $2; exit}' "$src")
    cat > "$bp" <<SRC
Types: deb
URIs: $uri
Suites: bookworm-backports
Components: main
Signed-By: /usr/share/keyrings/debian-archive-keyring.gpg
SRC
    log "added $bp"
  fi
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq -t bookworm-backports \
    mesa-vulkan-drivers libvulkan1 vulkan-tools >/dev/null
  log "installed mesa-vulkan-drivers $(dpkg-query -W -f='${Version}' mesa-vulkan-drivers)"
}

install_gl() {
  # MuJoCo renders Adroit camera frames offscreen through EGL (default) or OSMesa.
  local pkgs="libegl1 libegl-mesa0 libgl1-mesa-dri libosmesa6"
  # shellcheck disable=SC2086
  if [ "$(dpkg-query -W -f='${Status}\n' $pkgs 2>/dev/null | grep -c 'install ok installed')" = 4 ]; then
    log "EGL / OSMesa already installed"
    return 0
  fi
  if [ "$(id -u)" != 0 ] || ! command -v apt-get >/dev/null; then
    log "not root or no apt-get: skipping EGL / OSMesa (Adroit camera tests will fail to render)"
    return 0
  fi
  apt-get update -qq
  # shellcheck disable=SC2086
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $pkgs >/dev/null
  log "installed $pkgs"
}

make_venv() {
  local venv=$1; shift
  if [ ! -x "$venv/bin/python" ]; then
    log "creating $venv"
    "$PY" -m venv "$venv"
    "$venv/bin/pip" install -q --upgrade pip
  fi
  # torch first: a bare torch requirement would pull a multi-GB CUDA build.
  if ! "$venv/bin/python" -c 'import torch, sys; sys.exit(torch.__version__.split("+")[0] != "2.13.0")' 2>/dev/null; then
    log "installing torch==2.13.0 into $venv"
    "$venv/bin/pip" install -q torch==2.13.0
  fi
}

[ "${1:-}" = "--no-system" ] || install_lavapipe
[ "${1:-}" = "--no-system" ] || install_gl
make_venv "$ROOT/.venv"
log "installing rnrdp[dev] into .venv"
"$ROOT/.venv/bin/pip" install -q -e "$ROOT[dev]"
log "done: $("$ROOT/.venv/bin/python" -c 'import torch, numpy; print("torch", torch.__version__, "numpy", numpy.__version__)')"
