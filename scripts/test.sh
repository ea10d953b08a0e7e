#!/usr/bin/env bash
# The tests: set up .venv with the dev tools, lint, then run the default test selection.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh dev,sim
.venv/bin/ruff check .
.venv/bin/python -m pytest "$@"
