#!/usr/bin/env bash
# Refit the confidence of cvsi's returned pose with real-reference pairs in the mix, keeping every
# returned pose: regtool/weights/verifier_real_reference.json comes from this recipe, with
# KEEP.json = regtool/weights/verifier.json.
#
#   examples/refit_confidence.sh KEEP.json OUT_DIR     # writes OUT_DIR/verifier.json
#
# KEEP.json: the verifier whose selection, shared confidence and early stop are kept.
# 1. Renders (once) pairs of TRAINING objects (view pairs, challenging, real-like and
#    real-reference: the consensus scorer learns on their picks) and TUNING pairs of validation
#    objects (view pairs, challenging, real-like, real-reference: the choice of features and L2
#    and the calibration), with seeds used for nothing else.
# 2. Collects every candidate of cvsi with the default weights and its verifier terms, the
#    extended terms included (examples/selection_study.py --collect-only).
# 3. examples/refit_confidence.py: the consensus scorer and its map refitted on the emulated
#    returns, KEEP.json's confidence, calibration and consensus kept as the early stop's.
# Every step resumes. About an hour on a free 2-core CPU (collecting a challenging pair's candidates
# with all four pool backends is the slow part).
set -euo pipefail
cd "$(dirname "$0")/.."
KEEP="$1"; OUT="$2"
DATA="$OUT/data"
mkdir -p "$DATA"
source examples/render_once.sh
render_once "$DATA/train_vp" 80 view-pairs train 30 500 --workers 1
render_once "$DATA/train_ch" 80 challenging train 30 600 --workers 1
render_once "$DATA/train_rl" 60 real-like train 30 800 --workers 1
render_once "$DATA/train_rr" 100 real-reference train 30 910 --workers 1
render_once "$DATA/train_rr2" 80 real-reference train 30 911 --workers 1
render_once "$DATA/tune_vp" 60 view-pairs val 20 300 --workers 1
render_once "$DATA/tune_ch" 60 challenging val 20 400 --workers 1
render_once "$DATA/tune_rl" 60 real-like val 20 500 --workers 1
render_once "$DATA/tune_rr" 80 real-reference val 20 920 --workers 1
render_once "$DATA/tune_rr2" 100 real-reference val 20 921 --workers 1
SETS=(train_vp train_ch train_rl train_rr train_rr2 tune_vp tune_ch tune_rl tune_rr tune_rr2)
python examples/selection_study.py --collect-only --cache "$OUT/candidates" --data "${SETS[@]/#/$DATA/}"
python examples/refit_confidence.py --cache "$OUT/candidates" --data-root "$DATA" --verifier "$KEEP" \
  --train train_vp train_ch train_rl train_rr train_rr2 --features consensus pick no-overlap extended \
  --tune tune_vp tune_ch tune_rl tune_rr tune_rr2 --out "$OUT/verifier.json"
