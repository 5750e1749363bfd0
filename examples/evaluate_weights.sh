#!/usr/bin/env bash
# Validation of a cvsi checkpoint against the baselines, as reported in regtool/weights/MODEL_CARD.md.
#
#   examples/evaluate_weights.sh WEIGHTS.pt OUT_DIR [PAIRS]
#
# Renders (once) validation pairs of objects the training never sees, then benches on them:
# cvsi (default: learned + training-free hypothesis pool), cvsi learned only, vfm_fpfh and
# fpfh_ransac, each without and with ICP; and fits the calibration of method "auto" on the
# separate "mild" set.
set -euo pipefail
cd "$(dirname "$0")/.."
W="$1"; OUT="$2"; N="${3:-40}"
DATA="$OUT/data"
mkdir -p "$DATA"
for spec in "vp view-pairs 100" "ch challenging 200" "mild mild 300"; do
  set -- $spec
  [ -f "$DATA/$1/pairs.json" ] || regtool render --out "$DATA/$1" --pairs "$N" --protocol "$2" --split val --objects 20 --seed "$3"
done
for set_name in vp ch; do
  for refine in none icp; do
    R=(); [ "$refine" = icp ] && R=(--refine icp)
    regtool bench --data "$DATA/$set_name" --methods cvsi,vfm_fpfh,fpfh_ransac "${R[@]}" --no-progress \
      --options "{\"cvsi\": {\"weights\": \"$W\"}}" --out "$OUT/${set_name}_${refine}"
    regtool bench --data "$DATA/$set_name" --methods cvsi "${R[@]}" --no-progress \
      --options "{\"cvsi\": {\"weights\": \"$W\", \"pool\": null}}" --out "$OUT/${set_name}_${refine}_learned"
  done
done
regtool bench --data "$DATA/mild" --methods cvsi --no-progress --options "{\"cvsi\": {\"weights\": \"$W\", \"pool\": null}}" --out "$OUT/cal_cvsi"
regtool bench --data "$DATA/mild" --methods vfm_fpfh --no-progress --out "$OUT/cal_vfm"
python examples/calibrate_auto.py --cvsi "$OUT/cal_cvsi" --vfm "$OUT/cal_vfm" --out "$OUT/auto_calibration.json"
