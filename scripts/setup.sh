#!/usr/bin/env bash
# Create .venv (if needed) and install fourdvla with the given extras: torch==2.13.0 first, then
# the project with a loose torch range so pip keeps that build. Set FOURDVLA_TORCH_INDEX to take
# torch from another index (https://download.pytorch.org/whl/cpu for the CPU-only build: PyPI's
# Linux wheel is the CUDA one; this project's machines find a CPU wheel locally).
# System packages, from apt when missing: python3-venv (Debian ships venv apart) and, with the
# sim extra, the EGL and OSMesa libraries for headless rendering.
# Usage: scripts/setup.sh [extras]   e.g. scripts/setup.sh dev,sim
set -euo pipefail
cd "$(dirname "$0")/.."
extras="${1:-}"

missing=()
python3 -c "import ensurepip" 2>/dev/null || missing+=(python3-venv)
if [[ ",$extras," == *",sim,"* || ",$extras," == *",all,"* ]]; then
  # ldconfig lives in /sbin, off a normal user's PATH; read its list once (grep -q on a pipe
  # could make it fail with SIGPIPE under pipefail).
  libs="$(PATH="$PATH:/sbin:/usr/sbin" ldconfig -p)"
  grep -q "libEGL.so.1" <<<"$libs" || missing+=(libegl1 libgl1)
  grep -q "libOSMesa.so" <<<"$libs" || missing+=(libosmesa6)
fi
if [ ${#missing[@]} -gt 0 ]; then
  sudo=""
  if [ "$(id -u)" -ne 0 ]; then
    command -v sudo >/dev/null || { echo "need root or sudo to install ${missing[*]}" >&2; exit 1; }
    sudo="sudo"
  fi
  echo "installing ${missing[*]} with apt"
  $sudo apt-get update -qq && $sudo apt-get install -y -qq "${missing[@]}" >/dev/null
fi

python3 -m venv .venv
.venv/bin/python -m pip install --quiet --upgrade pip
.venv/bin/python -m pip install --quiet ${FOURDVLA_TORCH_INDEX:+--index-url "$FOURDVLA_TORCH_INDEX"} \
  "torch==2.13.0"
if [ -n "$extras" ]; then
  .venv/bin/python -m pip install --quiet -e ".[${extras}]"
else
  .venv/bin/python -m pip install --quiet -e .
fi
