#!/usr/bin/env bash
# The tests: set up .venv with every extra (sim, train, serve, dev), lint, then run the default
# test selection (pytest options pass through).
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh all
.venv/bin/ruff check .
.venv/bin/python -m pytest "$@"
