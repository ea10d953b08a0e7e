#!/usr/bin/env bash
# The full spatial experiments in the background, resumable: chaos, then MV-Bench (they share
# the recordings in outputs/experiments/spatial). Each finished run's JSON is committed as it
# lands (only the results folders), so an interrupted experiment continues in a later session.
set -uo pipefail
cd "$(dirname "$0")/.."
commit_results() {
  local folders=()
  for folder in benchmarks/results/chaos benchmarks/results/mvbench; do
    [ -d "$folder" ] && folders+=("$folder")  # a missing path would fail the whole command
  done
  [ ${#folders[@]} -gt 0 ] || return 0
  git add "${folders[@]}" &&
    git commit -q -m "results: spatial experiments, runs so far" -- "${folders[@]}" || true
}
( while sleep 300; do commit_results; done ) &
committer=$!
trap 'kill $committer 2>/dev/null' EXIT
.venv/bin/fourdvla experiment chaos --workers 2 && .venv/bin/fourdvla experiment mvbench --workers 2
status=$?
commit_results
exit $status
