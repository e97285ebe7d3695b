#!/usr/bin/env bash
# One-time, idempotent set-up for mpcot-rl on a fresh Debian/Ubuntu machine.
#
#   bash scripts/setup.sh            # system Vulkan driver (if needed) + .venv + package with [dev,ray]
#   EXTRAS=dev,vlm bash scripts/setup.sh
#   VENV=/path/to/venv bash scripts/setup.sh
#
# What it does, in order:
#   1. SAPIEN (ManiSkill's renderer) needs a Vulkan device even for state observations. On a machine
#      without an NVIDIA GPU it installs Mesa's software Vulkan driver (lavapipe) from Debian's
#      bookworm-backports suite, because bookworm's own 22.3 lacks a feature SAPIEN requires. The
#      backports suite reuses the mirror the machine's own apt sources already name. On a machine with
#      an NVIDIA GPU nothing of Mesa is touched: the GPU's own Vulkan ICD is used.
#   2. Creates a virtual environment (.venv by default).
#   3. Installs torch first with an exact pin (a CPU build where the machine has one on disk), so that
#      no multi-GB CUDA build is pulled in by a dependency's loose requirement.
#   4. Installs this package (editable) with the requested extras, under the pinned constraints.
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="${VENV:-$here/.venv}"
EXTRAS="${EXTRAS:-dev,ray}"
PYTHON="${PYTHON:-python3.11}"
TORCH_VERSION="2.13.0"

log() { printf '[setup] %s\n' "$*"; }

sudo_if_needed() {
  if [ "$(id -u)" -eq 0 ]; then "$@"; else sudo "$@"; fi
}

has_nvidia_gpu() {
  command -v nvidia-smi >/dev/null 2>&1 && nvidia-smi -L >/dev/null 2>&1 && return 0
  [ -e /proc/driver/nvidia/version ]
}

mesa_version_ok() {
  # SAPIEN needs lavapipe from Mesa >= 23 (descriptorBindingPartiallyBound).
  local v
  v="$(dpkg-query -W -f='${Version}' mesa-vulkan-drivers 2>/dev/null || true)"
  [ -n "$v" ] || return 1
  dpkg --compare-versions "$v" ge 23 && dpkg-query -W -f='${Status}' libvulkan1 2>/dev/null | grep -q "ok installed"
}

install_vulkan() {
  if has_nvidia_gpu; then
    log "NVIDIA GPU found: using its own Vulkan driver, leaving Mesa alone."
    if ! dpkg-query -W -f='${Status}' libvulkan1 2>/dev/null | grep -q "ok installed"; then
      log "installing the Vulkan loader (libvulkan1) only"
      sudo_if_needed apt-get update -qq && sudo_if_needed apt-get install -y -qq libvulkan1
    fi
    return 0
  fi
  if mesa_version_ok; then
    log "software Vulkan driver already suitable ($(dpkg-query -W -f='${Version}' mesa-vulkan-drivers))."
    return 0
  fi
  if ! command -v apt-get >/dev/null 2>&1; then
    log "WARNING: no apt-get; install a Vulkan driver (Mesa >= 23 lavapipe) yourself for SAPIEN."
    return 0
  fi
  local codename=""
  codename="$(. /etc/os-release && echo "${VERSION_CODENAME:-}")"
  if [ "$codename" = "bookworm" ]; then
    local src=/etc/apt/sources.list.d/debian.sources uri=""
    if [ -f "$src" ]; then
      # The first URIs line names the machine's Debian mirror (the security suite comes later).
      uri="$(awk '/^URIs:/ {print $2; exit}' "$src")"
    elif [ -f /etc/apt/sources.list ]; then
      uri="$(awk '$1=="deb" && $3 ~ /^bookworm$/ {print $2; exit}' /etc/apt/sources.list)"
    fi
    if [ -z "$uri" ]; then
      log "ERROR: could not read the Debian mirror from the apt sources."; exit 1
    fi
    local bp=/etc/apt/sources.list.d/backports.sources
    if [ ! -f "$bp" ]; then
      log "enabling bookworm-backports from the machine's mirror"
      printf 'Types: deb\nURIs: %s\nSuites: bookworm-backports\nComponents: main\nSigned-By: /usr/share/keyrings/debian-archive-keyring.gpg\n' \
        "$uri" | sudo_if_needed tee "$bp" >/dev/null
    fi
    sudo_if_needed apt-get update -qq
    log "installing mesa-vulkan-drivers from bookworm-backports"
    DEBIAN_FRONTEND=noninteractive sudo_if_needed apt-get install -y -qq -t bookworm-backports \
      mesa-vulkan-drivers libvulkan1
  else
    # Newer Debian/Ubuntu releases ship a recent enough Mesa in their main suite.
    sudo_if_needed apt-get update -qq
    DEBIAN_FRONTEND=noninteractive sudo_if_needed apt-get install -y -qq mesa-vulkan-drivers libvulkan1
  fi
}

install_vulkan

if [ ! -x "$VENV/bin/python" ]; then
  log "creating virtual environment at $VENV"
  "$PYTHON" -m venv "$VENV"
fi
pip=("$VENV/bin/python" -m pip)
"${pip[@]}" install -q --upgrade pip setuptools wheel
if ! "$VENV/bin/python" -c "import torch, sys; sys.exit(torch.__version__.split('+')[0] != '$TORCH_VERSION')" 2>/dev/null; then
  log "installing torch==$TORCH_VERSION first"
  # TORCH_INDEX_URL lets a user point pip at PyTorch's CPU-only wheel index on a machine without a
  # GPU (PyPI's Linux wheel bundles CUDA); left empty, pip uses its configured indexes and wheel dirs.
  if [ -n "${TORCH_INDEX_URL:-}" ]; then
    "${pip[@]}" install -q "torch==$TORCH_VERSION" --index-url "$TORCH_INDEX_URL"
  else
    "${pip[@]}" install -q "torch==$TORCH_VERSION"
  fi
fi
log "installing mpcot-rl[$EXTRAS]"
"${pip[@]}" install -q -c "$here/constraints.txt" -e "$here[$EXTRAS]"
"$VENV/bin/python" -c "import mpcot_rl, torch; print('[setup] mpcot_rl', mpcot_rl.__version__, 'torch', torch.__version__)"
# LIBERO (optional extra, ~45 s and ~1.5 GB): on by default so that CI runs the LIBERO tests;
# MPCOT_LIBERO=0 skips it (the LIBERO tests then skip, naming this script).
if [ "${MPCOT_LIBERO:-1}" = "1" ]; then
  log "installing the optional LIBERO extra (MPCOT_LIBERO=0 skips it)"
  VENV="$VENV" bash "$here/scripts/setup_libero.sh" \
    || log "LIBERO set-up failed (see above): the LIBERO tests will be skipped"
fi
log "done. Activate with: source $VENV/bin/activate"
