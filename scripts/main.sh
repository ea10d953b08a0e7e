#!/usr/bin/env bash
# The main job: set up .venv, then run the policy end to end on synthetic RGB-D input.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
.venv/bin/fourdvla smoke "$@"
