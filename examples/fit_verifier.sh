#!/usr/bin/env bash
# Fit the pose verifier of a cvsi checkpoint, as regtool/weights/verifier.json was fitted.
#
#   examples/fit_verifier.sh WEIGHTS.pt OUT_DIR       # writes OUT_DIR/verifier.json
#
# 1. Renders (once) pairs of TRAINING objects (view pairs, challenging, mild, real-like: the
#    scorers learn on their candidates) and TUNING pairs of validation objects (view pairs,
#    challenging, real-like: choices and calibration only), with seeds used for nothing else.
# 2. Collects every candidate of cvsi with that checkpoint, pool always on
#    (examples/selection_study.py --collect-only).
# 3. Fits the selection, confidence and consensus scorers and the shared calibration
#    (examples/calibrate_auto.py), then each method's map and the consensus map on what the
#    methods return on the tuning pairs (examples/recalibrate.py).
# Every step resumes. About 40 min on a 2-core CPU.
set -euo pipefail
cd "$(dirname "$0")/.."
W="$1"; OUT="$2"
DATA="$OUT/data"
mkdir -p "$DATA"
render() {   # name pairs protocol split objects seed
  [ -f "$DATA/$1/pairs.json" ] || regtool render --out "$DATA/$1" --pairs "$2" --protocol "$3" --split "$4" \
    --objects "$5" --seed "$6"
}
render train_vp 125 view-pairs train 30 500
render train_ch 125 challenging train 30 600
render train_mild 125 mild train 30 700
render train_rl 100 real-like train 30 800
render tune_vp 60 view-pairs val 20 300
render tune_ch 60 challenging val 20 400
render tune_rl 60 real-like val 20 500
python examples/selection_study.py --collect-only --weights "$W" --cache "$OUT/candidates" \
  --data "$DATA"/{train_vp,train_ch,train_mild,train_rl,tune_vp,tune_ch,tune_rl}
python examples/calibrate_auto.py --cache "$OUT/candidates" --train train_vp train_ch train_mild train_rl \
  --tune tune_vp tune_ch tune_rl --out "$OUT/verifier_scorers.json"
python examples/recalibrate.py --data "$DATA"/{tune_vp,tune_ch,tune_rl} --cache "$OUT/recalibration" \
  --weights "$W" --verifier "$OUT/verifier_scorers.json" --out "$OUT/verifier.json"
