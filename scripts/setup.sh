#!/usr/bin/env bash
# Create .venv (if needed) and install fourdvla with the given extras: torch first, from the
# CPU wheel pinned below, then the project with a loose torch range so pip keeps that build.
# With the sim extra, also the system libraries for headless rendering (EGL, and OSMesa as the
# fallback), from apt when they are missing.
# Usage: scripts/setup.sh [extras]   e.g. scripts/setup.sh dev,sim
set -euo pipefail
cd "$(dirname "$0")/.."
extras="${1:-}"

if [[ ",$extras," == *",sim,"* || ",$extras," == *",all,"* ]]; then
  missing=()
  ldconfig -p | grep -q "libEGL.so.1" || missing+=(libegl1 libgl1)
  ldconfig -p | grep -q "libOSMesa.so" || missing+=(libosmesa6)
  if [ ${#missing[@]} -gt 0 ]; then
    sudo=""
    [ "$(id -u)" -eq 0 ] || sudo="sudo"
    echo "installing ${missing[*]} for headless rendering"
    $sudo apt-get update -qq && $sudo apt-get install -y -qq "${missing[@]}" >/dev/null
  fi
fi

python3 -m venv .venv
.venv/bin/python -m pip install --quiet --upgrade pip
.venv/bin/python -m pip install --quiet "torch==2.13.0"
if [ -n "$extras" ]; then
  .venv/bin/python -m pip install --quiet -e ".[${extras}]"
else
  .venv/bin/python -m pip install --quiet -e .
fi
