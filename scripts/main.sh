#!/usr/bin/env bash
# The main job: set up .venv, then the demo: scripted LIBERO demonstrations with RGB-D and
# calibration from six rig views -> train the tiny 4D-VLA with and without its spatial tokens ->
# closed-loop success of both on held-out init states from every view.
# Options go to `fourdvla demo` (e.g. --quick for a smoke run, --out DIR).
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh sim,train
.venv/bin/fourdvla demo "$@"
