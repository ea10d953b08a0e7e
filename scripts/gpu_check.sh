#!/usr/bin/env bash
# The GPU check, on one GPU in under 10 minutes: step latency of the InternVL2.5-1B and -4B
# architectures (single frame and MBS cached; for the 1B the heads too), a short training
# throughput of the 1B under libero-finetune (bf16, with and without gradient checkpointing),
# and a short LIBERO evaluation on the device through the library (a tiny random-init
# checkpoint, simulator workers on the CPU, one batched model on the GPU). Each stage writes its
# JSON and log under the output folder and has its own time limit, so one that fails or hangs
# costs only its share; gpu_check.json sums them up (status, seconds, the machine).
#
#   scripts/gpu_check.sh                          # cuda, benchmarks/results/gpu/
#   scripts/gpu_check.sh --device cpu --quick     # a dry run: tiny models, a few steps
#   DEVICE=cuda:1 OUT=/tmp/gpu PYTHON=python3 scripts/gpu_check.sh
#   scripts/gpu_check.sh --print                  # the stages' commands, one a line; runs none
#
# Exits 1 when a stage failed or ran out of time (its log says why), 2 for a bad option.
set -uo pipefail
cd "$(dirname "$0")/.."
DEVICE=${DEVICE:-cuda}
QUICK=${QUICK:-0}
PRINT=0
OUT=${OUT:-benchmarks/results/gpu}
PYTHON=${PYTHON:-$([ -x .venv/bin/python ] && echo .venv/bin/python || echo python3)}
while [ $# -gt 0 ]; do
  case $1 in
    --device) DEVICE=$2; shift 2 ;;
    --quick) QUICK=1; shift ;;
    --out) OUT=$2; shift 2 ;;
    --print) PRINT=1; shift ;;
    -h | --help) awk 'NR > 1 && /^#/ { sub(/^# ?/, ""); print; next } NR > 1 { exit }' "$0"; exit 0 ;;
    *) echo "gpu_check.sh: unknown option $1 (--device, --quick, --out, --print, --help)" >&2; exit 2 ;;
  esac
done
[ "$PRINT" = 1 ] || mkdir -p "$OUT"
# train_throughput.py takes cpu or cuda (it runs on the process's default GPU).
TRAIN_DEVICE=${DEVICE%%:*}
if [ "$QUICK" = 1 ]; then
  # The same stages on tiny models: checks the wiring, in a minute or two on a CPU.
  SMALL=tiny LARGE=tiny
  LATENCY_1B=(--configs "single frame;MBS, cached" --warmup 2 --steps 2 --threads 1)
  LATENCY_4B=(--configs "single frame" --warmup 2 --steps 2 --threads 1)
  TRAIN=(--batch-1b 1 --warmup 1 --steps-1b 1)
  EVAL=(--workers 2 --episodes 2 --max-steps 2 --size 48)
  LIMITS=(300 300 300 300)
else
  SMALL=internvl2.5-1b LARGE=internvl2.5-4b
  # Single frame, MBS cached, and the heads: the MLP, autoregressive and diffusion heads
  # predicting one action and chunks of 8 (step_latency.py's heads group).
  HEADS="AR head;diffusion head;MLP head, chunk 8;AR head, chunk 8;diffusion head, chunk 8"
  LATENCY_1B=(--configs "single frame;MBS, cached;$HEADS" --warmup 6 --steps 15 --threads 8)
  LATENCY_4B=(--configs "single frame;MBS, cached" --warmup 6 --steps 15 --threads 8)
  TRAIN=(--batch-1b 16 --warmup 2 --steps-1b 8)
  EVAL=(--workers 8 --episodes 16 --max-steps 30 --size 128)
  # Each stage's share of the 10 minutes (seconds), in the order below: estimates from the
  # builds and steps of the CPU runs; a stage past its share is stopped and the next one runs.
  LIMITS=(180 150 160 100)
fi
STAGES=()
stage() {  # stage NAME LIMIT_S COMMAND...: run it under its limit, log and time it
  local name=$1 limit=$2 start rc
  shift 2
  if [ "$PRINT" = 1 ]; then
    printf '%q ' "$@"
    echo
    return
  fi
  echo "== $name (limit ${limit} s): $*" >&2
  start=$(date +%s)
  timeout --kill-after=10 "$limit" "$@" >"$OUT/$name.log" 2>&1
  rc=$?
  STAGES+=("$name $rc $(($(date +%s) - start))")
  [ $rc -eq 0 ] || echo "   $name failed (exit $rc); see $OUT/$name.log" >&2
}
stage step_latency_1b "${LIMITS[0]}" "$PYTHON" benchmarks/step_latency.py --preset "$SMALL" \
  --device "$DEVICE" --fast-init "${LATENCY_1B[@]}" --out "$OUT/step_latency_1b.json"
stage step_latency_4b "${LIMITS[1]}" "$PYTHON" benchmarks/step_latency.py --preset "$LARGE" \
  --device "$DEVICE" --fast-init "${LATENCY_4B[@]}" --out "$OUT/step_latency_4b.json"
stage train_throughput_1b "${LIMITS[2]}" "$PYTHON" benchmarks/train_throughput.py \
  --configs internvl2.5-1b --preset-1b "$SMALL" --processes 1 --one-thread "" \
  --device "$TRAIN_DEVICE" --batch-demo 1 "${TRAIN[@]}" --out "$OUT/train_throughput_1b.json"
stage eval_libero "${LIMITS[3]}" "$PYTHON" benchmarks/eval_throughput.py --device "$DEVICE" \
  --batched "${EVAL[@]}" --out "$OUT/eval_libero.json"
[ "$PRINT" = 1 ] && exit 0
"$PYTHON" - "$OUT" "$DEVICE" "$QUICK" "${STAGES[@]}" <<'EOF'
import json, sys
from pathlib import Path

sys.path.insert(0, "benchmarks")
import harness

out, device, quick, *stages = sys.argv[1:]
rows = []
for line in stages:
    name, rc, seconds = line.split()
    rows.append({"stage": name, "ok": rc == "0", "exit": int(rc), "seconds": int(seconds),
                 "json": f"{name}.json", "log": f"{name}.log"})
summary = {"device": device, "quick": quick == "1", "stages": rows, "machine": harness.machine()}
Path(out, "gpu_check.json").write_text(json.dumps(summary, indent=2) + "\n")
for row in rows:
    print(f"{row['stage']:<22} {'ok' if row['ok'] else 'FAILED (exit %d)' % row['exit']:<16} "
          f"{row['seconds']:>4} s")
sys.exit(0 if all(row["ok"] for row in rows) else 1)
EOF
