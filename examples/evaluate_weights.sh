#!/usr/bin/env bash
# Validation of a cvsi checkpoint against the baselines, as reported in regtool/weights/MODEL_CARD.md.
#
#   examples/evaluate_weights.sh WEIGHTS.pt OUT_DIR [PAIRS]
#
# Renders (once) validation pairs of objects the training never sees (view-pairs, challenging, and
# separate "mild" and challenging sets for choosing checkpoints), then benches on them, each
# without and with ICP: the baselines; cvsi (default: learned + training-free hypothesis pool);
# cvsi learned only. Finally fits the weights' verifier (examples/fit_verifier.sh) and benches
# auto with it on the view-pairs and challenging sets.
# Every step resumes.
set -euo pipefail
cd "$(dirname "$0")/.."
W="$1"; OUT="$2"; N="${3:-40}"
DATA="$OUT/data"
mkdir -p "$DATA"
for spec in "vp view-pairs 100" "ch challenging 200" "mild mild 300" "tune_ch challenging 400"; do
  set -- $spec
  [ -f "$DATA/$1/pairs.json" ] || regtool render --out "$DATA/$1" --pairs "$N" --protocol "$2" --split val --objects 20 --seed "$3"
done
bench() { regtool bench --no-progress "$@"; }
for s in vp ch; do
  bench --data "$DATA/$s" --methods vfm_fpfh,fpfh_ransac,fpfh_fgr,ppf,ppf_icp --out "$OUT/${s}_baselines"
  bench --data "$DATA/$s" --methods vfm_fpfh,fpfh_ransac --refine icp --out "$OUT/${s}_baselines_icp"
  for refine in none icp; do
    R=(); [ "$refine" = icp ] && R=(--refine icp)
    bench --data "$DATA/$s" --methods cvsi "${R[@]}" --options "{\"cvsi\": {\"weights\": \"$W\"}}" \
      --out "$OUT/${s}_cvsi_${refine}"
    bench --data "$DATA/$s" --methods cvsi "${R[@]}" --options "{\"cvsi\": {\"weights\": \"$W\", \"pool\": null}}" \
      --out "$OUT/${s}_cvsi_learned_${refine}"
  done
done
# the verifier of these weights: scorers learned on training-object pairs, calibrated on tuning pairs
examples/fit_verifier.sh "$W" "$OUT/verifier"
for s in vp ch; do
  bench --data "$DATA/$s" --methods auto \
    --options "{\"auto\": {\"weights\": \"$W\", \"calibration\": \"$OUT/verifier/verifier.json\"}}" --out "$OUT/${s}_auto"
done
