#!/usr/bin/env bash
# Every experiment in the background, resumable, one seed at a time, so a cut-off session leaves
# whole seeds: the history-budget options, all seeds (issue 18; its mbs runs are the history
# experiment's, so they serve both), the history experiment's seeds 1-2 (the arms its claims
# rest on) and its seed 0 (every arm), then the spatial experiments' seeds (chaos with the 3d
# models' test-time ablation, then MV-Bench; they share the recordings in
# outputs/experiments/spatial), and the chaos experiment trained 3x longer (chaos-long,
# registered after the frame-tracking diagnostic; its runs train in folders of their own) last.
# The spatial experiments' seed 2 runs MV-Bench first: its in-view gap is the candidate for the
# demo, and needs its third seed before the demo can rest on it.
# Finished runs are skipped. Each finished run's JSON is committed as it lands (only the results folders), so an
# interrupted experiment continues in a later session.
set -uo pipefail
cd "$(dirname "$0")/.."
RESULTS=(benchmarks/results/history benchmarks/results/history-budget benchmarks/results/chaos
  benchmarks/results/mvbench benchmarks/results/chaos-long)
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
experiment() { .venv/bin/fourdvla experiment "$@" --workers 2 --ablate; }
status=0
{
  experiment history-budget &&
    experiment history --seeds 1,2 &&
    experiment history --seeds 0 &&
    for seed in 0 1; do
      experiment chaos --seeds "$seed" && experiment mvbench --seeds "$seed" || exit $?
    done &&
    experiment mvbench --seeds 2 && experiment chaos --seeds 2 &&
    experiment chaos-long --seeds 0 && experiment chaos-long --seeds 1,2
} || status=$?
commit_results
exit $status
