#!/usr/bin/env bash
# The full spatial experiments in the background, resumable, one seed at a time: for each seed,
# chaos with the 3d models' test-time ablation, then MV-Bench (they share the recordings in
# outputs/experiments/spatial), so a cut-off session leaves whole seeds of both experiments.
# Each finished run's JSON is committed as it lands (only the results folders), so an
# interrupted experiment continues in a later session.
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
status=0
for seed in 0 1 2; do
  .venv/bin/fourdvla experiment chaos --workers 2 --ablate --seeds "$seed" &&
    .venv/bin/fourdvla experiment mvbench --workers 2 --ablate --seeds "$seed" || { status=$?; break; }
done
commit_results
exit $status
