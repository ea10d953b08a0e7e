#!/usr/bin/env bash
# The full spatial experiments in the background, resumable: chaos, then MV-Bench (they share
# the recordings in outputs/experiments/spatial). Each finished run's JSON is committed as it
# lands (only the results folders), so an interrupted experiment continues in a later session.
set -uo pipefail
cd "$(dirname "$0")/.."
commit_results() {
  git add benchmarks/results/chaos benchmarks/results/mvbench 2>/dev/null
  git commit -q -m "results: spatial experiments, runs so far" -- benchmarks/results/chaos \
    benchmarks/results/mvbench 2>/dev/null || true
}
( while sleep 300; do commit_results; done ) &
committer=$!
trap 'kill $committer 2>/dev/null' EXIT
.venv/bin/fourdvla experiment chaos --workers 2 && .venv/bin/fourdvla experiment mvbench --workers 2
status=$?
commit_results
exit $status
