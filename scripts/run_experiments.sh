#!/usr/bin/env bash
# The experiments still to run, in the background, resumable, one seed at a time so a cut-off
# run leaves whole seeds: MV-Bench's seeds 3 and 4 (registered after seeds 0-2), the history
# experiment's proprioceptive arm (its first run crashed in every episode), then the
# pretraining experiment and the two-level chaos-long.
# Finished runs are skipped. Each finished run's files are committed as they land (only the
# results folders), so an interrupted experiment continues on a later run, on any machine.
set -uo pipefail
cd "$(dirname "$0")/.."
RESULTS=(results/mvbench results/history results/pretrain results/chaos-long)
commit_results() {
  local folders=()
  for folder in "${RESULTS[@]}"; do
    [ -d "$folder" ] && folders+=("$folder")  # a missing path would fail the whole command
  done
  [ ${#folders[@]} -gt 0 ] || return 0
  git add "${folders[@]}" &&
    git commit -q -m "results: experiments, runs so far" -- "${folders[@]}" || true
}
( while sleep 300; do commit_results; done ) &
committer=$!
trap 'kill $committer 2>/dev/null' EXIT
experiment() { .venv/bin/fourdvla experiment "$@" --workers 2; }
status=0
{
  experiment mvbench --seeds 3 && experiment mvbench --seeds 4 &&
    experiment history --seeds 0
} || status=$?
commit_results
exit $status
