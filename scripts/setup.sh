#!/usr/bin/env bash
# One-shot, idempotent setup for torchrl_oes.
#
#   bash scripts/setup.sh            # creates .venv at the repo root and installs everything
#
# What it does, in order (each step is skipped when already satisfied):
#   1. creates .venv (python3 -m venv) at the repository root; on Debian/Ubuntu without a working
#      `venv` module it installs python3-venv first, and a half-made .venv is made again;
#   2. installs the project with its `dev` extra into it. torch is pinned to 2.13.0: on a machine
#      without an NVIDIA GPU the PyTorch CPU index is added (download.pytorch.org/whl/cpu), so the
#      pin takes the CPU wheel (no multi-GB CUDA download; a local wheel directory of pip's config
#      is used first); with an NVIDIA GPU the same pin takes PyPI's CUDA build. Override with
#      TORCH_SPEC="torch==X". The system libraries OpenCV needs (mani_skill imports cv2: libGL,
#      GLib) are installed with apt when missing.
#      Every other package is held to the version the README's results were measured with
#      (scripts/constraints.txt); TORCHRL_OES_CONSTRAINTS=none installs the newest allowed instead.
#   3. checks that SAPIEN can open a Vulkan device (it needs one even for state observations).
#      If not, on Debian 12 it installs Mesa 25 lavapipe (CPU Vulkan) from bookworm-backports;
#      on other Debian/Ubuntu systems it installs libvulkan1 + mesa-vulkan-drivers. Then checks again.
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
PY="${PYTHON:-python3}"
VENV="$ROOT/.venv"
TORCH_SPEC="${TORCH_SPEC:-torch==2.13.0}"
CONSTRAINTS="${TORCHRL_OES_CONSTRAINTS:-$ROOT/scripts/constraints.txt}"

log() { printf '[setup] %s\n' "$*"; }

as_root() {
  if [ "$(id -u)" = 0 ]; then "$@"; elif command -v sudo >/dev/null; then sudo "$@"; else
    log "need root to run: $*  (re-run as root or install it yourself)"; return 1; fi
}

apt_install() {  # Debian/Ubuntu packages, one apt-get update per run
  command -v apt-get >/dev/null || { log "no apt-get: install $* yourself"; return 1; }
  if [ -z "${APT_UPDATED:-}" ]; then as_root apt-get update -qq || return 1; APT_UPDATED=1; fi
  as_root env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "$@" >/dev/null
}

# ---------------------------------------------------------------- 1. virtual environment
if [ -x "$VENV/bin/python" ] && ! "$VENV/bin/python" -m pip --version >/dev/null 2>&1; then
  # a venv without pip: give it one; one that cannot have it and was never installed into
  # (a python3 -m venv that failed halfway, before python3-venv was there) is made again
  if ! "$VENV/bin/python" -m ensurepip --upgrade >/dev/null 2>&1 && [ ! -f "$VENV/.torchrl_oes-installed" ]; then
    log "$VENV has no pip and was never set up: making it again"
    rm -rf "$VENV"
  fi
fi
if [ ! -x "$VENV/bin/python" ]; then
  if ! "$PY" -c "import ensurepip, venv" >/dev/null 2>&1; then
    log "$PY cannot make a venv with pip (Debian splits it out): installing python3-venv"
    apt_install python3-venv
  fi
  log "creating $VENV"
  "$PY" -m venv "$VENV"
fi
VPY="$VENV/bin/python"

# mani_skill imports cv2 (opencv-python), which links the system libGL and GLib: installed with
# apt when cv2 cannot be imported and the ld cache lacks them
opencv_libs() {
  "$VPY" -c "import cv2" >/dev/null 2>&1 && return 0
  local missing_libs=() libs LDCONFIG
  LDCONFIG="$(command -v ldconfig || echo /sbin/ldconfig)"
  if [ -x "$LDCONFIG" ]; then
    libs="$("$LDCONFIG" -p 2>/dev/null || true)"
    grep -q "libGL.so.1 " <<<"$libs" || missing_libs+=(libgl1)
    grep -q "libglib-2.0.so.0 " <<<"$libs" || missing_libs+=(libglib2.0-0)
  fi
  if [ "${#missing_libs[@]}" -gt 0 ]; then
    log "installing ${missing_libs[*]} (OpenCV's system libraries)"
    apt_install "${missing_libs[@]}" || log "could not install ${missing_libs[*]}: the import check below says what is missing"
  fi
}

# ---------------------------------------------------------------- 2. python packages
stamp="$VENV/.torchrl_oes-installed"
if [ "$CONSTRAINTS" = none ]; then pins=(); else pins=(-c "$CONSTRAINTS"); fi
want="$(cat pyproject.toml "${pins[@]:1}" | sha1sum | cut -c1-16)-$TORCH_SPEC"
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  log "installing python packages (torch spec: $TORCH_SPEC, constraints: $CONSTRAINTS)"
  pipq() {  # pip install, its noise filtered out; returns pip's own exit status
    local rc=0
    "$VPY" -m pip install --quiet --disable-pip-version-check "$@" > "$VENV/pip.log" 2>&1 || rc=$?
    grep -v -e "^WARNING: Location" -e "BuildBackendWarning" "$VENV/pip.log" || true
    return "$rc"
  }
  pipq --upgrade pip || log "could not upgrade pip; going on with the venv's own"
  # torch first and pinned, so nothing later pulls a different (CUDA) build on a CPU machine.
  torch_index=()
  if ! command -v nvidia-smi >/dev/null 2>&1; then
    cpu_index=https://download.pytorch.org/whl/cpu
    # the probe trusts pip's own CA bundle (a minimal image may lack the system's ca-certificates)
    if "$VPY" -c "
import ssl, urllib.request
try:
    from pip._vendor import certifi
    ctx = ssl.create_default_context(cafile=certifi.where())
except Exception:
    ctx = ssl.create_default_context()
urllib.request.urlopen('$cpu_index/torch/', timeout=10, context=ctx)" >/dev/null 2>&1; then
      torch_index=(--extra-index-url "$cpu_index")
    else  # e.g. a machine that reaches only its own package mirrors (whose torch may already be the CPU build)
      log "no NVIDIA GPU, and the PyTorch CPU index is not reachable: torch comes from pip's configured indexes"
    fi
  fi
  pipq "$TORCH_SPEC" "${torch_index[@]}" || { log "torch ($TORCH_SPEC) failed to install (see above)"; exit 1; }
  pipq -e ".[dev]" "$TORCH_SPEC" "${pins[@]}" || { log "python packages failed to install (see above)"; exit 1; }
  opencv_libs
  "$VPY" -c "import torch, torchrl, tensordict, mani_skill, sapien, hydra, pytest" \
    || { log "python packages failed to install (see above)"; exit 1; }
  echo "$want" > "$stamp"
else
  log "python packages up to date"
fi

# ---------------------------------------------------------------- 3. Vulkan for SAPIEN
vulkan_ok() {
  "$VPY" - <<'PYEOF' >/dev/null 2>&1
import sapien
sapien.render.RenderSystem()  # raises when no usable Vulkan device exists
PYEOF
}

if vulkan_ok; then
  log "SAPIEN found a usable Vulkan device"
else
  log "SAPIEN found no usable Vulkan device; installing a CPU Vulkan driver (Mesa lavapipe)"
  if ! command -v apt-get >/dev/null; then
    log "not a Debian/Ubuntu system: install a Vulkan loader and driver (libvulkan1 + mesa or NVIDIA) yourself"; exit 1
  fi
  codename="$(. /etc/os-release && echo "${VERSION_CODENAME:-}")"
  distro="$(. /etc/os-release && echo "${ID:-}")"
  if [ "$distro" = debian ] && [ "$codename" = bookworm ]; then
    # Debian 12's own Mesa 22 lavapipe is rejected by SAPIEN; Mesa 25 from backports works.
    list=/etc/apt/sources.list.d/bookworm-backports.list
    if ! grep -rqsE "^[^#]*bookworm-backports" /etc/apt/sources.list /etc/apt/sources.list.d/; then
      echo "deb http://deb.debian.org/debian bookworm-backports main" | as_root tee "$list" >/dev/null
    fi
    APT_UPDATED=  # the new suite's lists
    apt_install -t bookworm-backports mesa-vulkan-drivers libvulkan1
  else
    apt_install mesa-vulkan-drivers libvulkan1
  fi
  if vulkan_ok; then log "Vulkan OK"; else
    log "SAPIEN still cannot open a Vulkan device; see README 'Troubleshooting'"; exit 1; fi
fi
log "done: activate with 'source .venv/bin/activate'"
