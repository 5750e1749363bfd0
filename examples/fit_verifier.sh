#!/usr/bin/env bash
# Fit a pose verifier for a cvsi checkpoint: scorers over every verifier term, per-method maps.
#
#   examples/fit_verifier.sh WEIGHTS.pt OUT_DIR       # writes OUT_DIR/verifier.json
#   KEEP_SELECTION=V.json examples/fit_verifier.sh ...  # V's selection scorer, the rest refitted
#
# The shipped regtool/weights/verifier.json (and training_checkpoints/full_B3_sep_l01_verifier.json) come from regtool 0.2.0's
# scripts (examples/evaluate_weights.sh, then recalibrate_consensus.py, in the git history);
# Its cvsi confidence (the consensus scorer and map) is refitted on what the default
# returns, real-reference pairs in the mix, every returned pose kept (examples/refit_confidence.sh).
# This recipe's verifier for the default weights, with KEEP_SELECTION=that verifier.json, was
# measured against it on fresh pairs and real queries and not shipped (docs/design/choosing_defaults.md).
# 1. Renders (once) pairs of TRAINING objects (view pairs, challenging, mild, real-like: the
#    scorers learn on their candidates) and TUNING pairs of validation objects (view pairs,
#    challenging, real-like: choices and calibration only), with seeds used for nothing else.
# 2. Collects every candidate of cvsi with that checkpoint, pool always on
#    (examples/selection_study.py --collect-only).
# 3. Fits the selection, confidence and consensus scorers and the shared calibration
#    (examples/calibrate_auto.py); then refits the consensus scorer on cvsi's returned picks of
#    the training pairs, and each method's map and the consensus map on what the methods return
#    on the tuning pairs (examples/recalibrate.py).
# Every step resumes. About an hour on a 2-core CPU.
set -euo pipefail
cd "$(dirname "$0")/.."
W="$1"; OUT="$2"
DATA="$OUT/data"
mkdir -p "$DATA"
source examples/render_once.sh
render_once "$DATA/train_vp" 125 view-pairs train 30 500
render_once "$DATA/train_ch" 125 challenging train 30 600
render_once "$DATA/train_mild" 125 mild train 30 700
render_once "$DATA/train_rl" 100 real-like train 30 800
render_once "$DATA/tune_vp" 60 view-pairs val 20 300
render_once "$DATA/tune_ch" 60 challenging val 20 400
render_once "$DATA/tune_rl" 60 real-like val 20 500
python examples/selection_study.py --collect-only --weights "$W" --cache "$OUT/candidates" \
  --data "$DATA"/{train_vp,train_ch,train_mild,train_rl,tune_vp,tune_ch,tune_rl}
KEEP=(); [ -n "${KEEP_SELECTION:-}" ] && KEEP=(--keep-selection "$KEEP_SELECTION")
python examples/calibrate_auto.py --cache "$OUT/candidates" --train train_vp train_ch train_mild train_rl \
  --tune tune_vp tune_ch tune_rl --consensus-features both --consensus-l2 1 10 100 "${KEEP[@]}" \
  --out "$OUT/verifier_scorers.json"
python examples/recalibrate.py --data "$DATA"/{tune_vp,tune_ch,tune_rl} --cache "$OUT/recalibration" \
  --fit-consensus-on "$DATA"/{train_vp,train_ch,train_mild,train_rl} \
  --weights "$W" --verifier "$OUT/verifier_scorers.json" --out "$OUT/verifier.json"
