#!/usr/bin/env bash
# Refit the confidence of cvsi's returned pose on what the default returns, real-reference pairs
# in the mix, keeping every returned pose: regtool/weights/verifier.json's consensus scorer and
# map come from this recipe with KEEP.json = regtool/weights/verifier.json (its early_stop block
# is regtool 0.2.0's confidence, kept; rerunning the recipe on it refits the same way).
#
#   examples/refit_confidence.sh KEEP.json OUT_DIR     # writes OUT_DIR/verifier.json
#
# KEEP.json: the verifier whose selection, shared confidence and early stop are kept.
# 1. Renders (once) pairs of TRAINING objects (view pairs, challenging, real-like and
#    real-reference: the consensus scorer learns on the default's returns) and TUNING pairs of
#    validation objects (view pairs, challenging, real-like, real-reference: the choice of
#    features and L2 and the calibration), with seeds used for nothing else.
# 2. Records what the default cvsi returns on every pair, every verifier term of the returned
#    pose included (examples/collect_returns.py; KEEP.json's poses).
# 3. examples/refit_confidence.py --returns: the consensus scorer and its map refitted on those
#    returns, KEEP.json's confidence, calibration and consensus kept as the early stop's.
# Every step resumes. About 40 minutes on a free 2-core CPU (1480 pairs, two collectors at once).
set -euo pipefail
cd "$(dirname "$0")/.."
KEEP="$1"; OUT="$2"
DATA="$OUT/data"
mkdir -p "$DATA"
source examples/render_once.sh
render_once "$DATA/train_vp" 80 view-pairs train 30 500 --workers 1
render_once "$DATA/train_vp_b" 150 view-pairs train 30 5001 --workers 1
render_once "$DATA/train_ch" 80 challenging train 30 600 --workers 1
render_once "$DATA/train_ch_b" 120 challenging train 30 5002 --workers 1
render_once "$DATA/train_rl" 60 real-like train 30 800 --workers 1
render_once "$DATA/train_rl_b" 100 real-like train 30 5003 --workers 1
render_once "$DATA/train_rr" 100 real-reference train 30 910 --workers 1
render_once "$DATA/train_rr2" 80 real-reference train 30 911 --workers 1
render_once "$DATA/train_rr_b" 200 real-reference train 30 5004 --workers 1
render_once "$DATA/train_rr_c" 150 real-reference train 30 5005 --workers 1
render_once "$DATA/tune_vp" 60 view-pairs val 20 300 --workers 1
render_once "$DATA/tune_ch" 60 challenging val 20 400 --workers 1
render_once "$DATA/tune_rl" 60 real-like val 20 500 --workers 1
render_once "$DATA/tune_rr" 80 real-reference val 20 920 --workers 1
render_once "$DATA/tune_rr2" 100 real-reference val 20 921 --workers 1
TRAIN=(train_vp train_vp_b train_ch train_ch_b train_rl train_rl_b train_rr train_rr2 train_rr_b train_rr_c)
TUNE=(tune_vp tune_ch tune_rl tune_rr tune_rr2)
python examples/collect_returns.py --keep "$KEEP" --out "$OUT/returns_a.jsonl" \
  --data "$DATA"/{train_rr,train_rr_b,train_vp,train_vp_b,train_rl,tune_rr,tune_vp,tune_rl} &
A=$!
python examples/collect_returns.py --keep "$KEEP" --out "$OUT/returns_b.jsonl" \
  --data "$DATA"/{train_rr2,train_rr_c,train_ch,train_ch_b,train_rl_b,tune_rr2,tune_ch} &
wait "$A" && wait $!
python examples/refit_confidence.py --returns "$OUT"/returns_{a,b}.jsonl --verifier "$KEEP" \
  --train "${TRAIN[@]}" --tune "${TUNE[@]}" --features consensus pick no-overlap extended \
  --l2 0.3 1 3 10 30 --out "$OUT/verifier.json"
