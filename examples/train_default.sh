#!/usr/bin/env bash
# Train the default cvsi model in the background; safe to re-run: it resumes from OUT/ckpt_last.pt.
#
#   examples/train_default.sh [OUT_DIR] [extra `regtool train` arguments, e.g. max_steps=3000]
#   tail -f OUT_DIR/train.out          # progress (a tqdm line at most once a minute)
#   OUT_DIR/train_log.csv, val_log.csv, curves.png, ckpt_last.pt, ckpt_best.pt, model_final.pt
#   P=$(cat OUT_DIR/train.pid); C=$(pgrep -P "$P"); kill "$P" $C   # stop the loop, then the run;
#                                      # run the script again to continue exactly
#
# Crashes are retried (MAX_RESTARTS, default 20), each time from the last checkpoint.
# Multi-process / multi-GPU: LAUNCHER="torchrun --nproc_per_node 4" examples/train_default.sh ...
set -euo pipefail
cd "$(dirname "$0")/.."
OUT="${1:-runs/default}"
shift || true
mkdir -p "$OUT"
if [ -f "$OUT/train.pid" ] && kill -0 "$(cat "$OUT/train.pid")" 2>/dev/null; then
    echo "already running (pid $(cat "$OUT/train.pid")); tail -f $OUT/train.out"; exit 1
fi
PY="python"
[ -x .venv/bin/python ] && PY="$(pwd)/.venv/bin/python"
LAUNCHER="${LAUNCHER:-$PY}"
MAX_RESTARTS="${MAX_RESTARTS:-20}"
CONFIG="${CONFIG:-default}"
# 2-core CPU defaults: 2 torch threads for the step, 1 render worker (override with arguments)
export TQDM_MININTERVAL=60 OMP_NUM_THREADS="${OMP_NUM_THREADS:-2}"
nohup bash -c '
  out="$1"; shift; launcher="$1"; shift; max="$1"; shift; config="$1"; shift
  for attempt in $(seq 0 "$max"); do
    echo "=== $(date -Is) start (attempt $attempt) ==="
    rc=0
    $launcher -m regtool train --config "$config" --out "$out" --resume \
        data.num_workers=1 num_threads=2 "$@" || rc=$?
    if [ "$rc" -eq 0 ]; then echo "=== $(date -Is) finished ==="; exit 0; fi
    if [ "$rc" -eq 2 ]; then echo "=== $(date -Is) bad arguments (exit 2): not retrying ==="; exit 2; fi
    echo "=== $(date -Is) exited with $rc; resuming in 30 s ==="; sleep 30
  done
  exit 1' _ "$OUT" "$LAUNCHER" "$MAX_RESTARTS" "$CONFIG" "$@" >> "$OUT/train.out" 2>&1 &
echo $! > "$OUT/train.pid"
echo "training in the background (pid $!): tail -f $OUT/train.out"
