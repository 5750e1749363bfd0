#!/usr/bin/env bash
# The CVSI ablation at one matched budget (same config, steps, data stream, seed and validation
# pairs; only the switches differ), as reported in regtool/weights/MODEL_CARD.md:
#
#   examples/train_ablation.sh VARIANT [OUT_ROOT] [extra `regtool train` overrides]
#
#   B0         CVSI, RAGC, IVSP off (the projection's LayerNorm on)
#   B1         + CVSI (shared blocks, LayerScale gates at 0)
#   B2         + RAGC (targets in the reference's GRF orientation)
#   B3         + IVSP (foreground tokens, squared error, no gradient into the projection): full
#   B3_sep     B3 with one CVSI block stack per direction
#   B3_paper   B3 with the paper's linear IVSP form (still foreground-only and detached)
#   B3_l01     B3 with lambda_IVSP = 0.1 (a tenth of the IVSP weight)
#   B2_sep     B2 with one CVSI block stack per direction (no IVSP)
#   B3_sep_l01 B3_sep with lambda_IVSP = 0.1
#
# Each run goes to OUT_ROOT/VARIANT (default runs/ablation) through examples/train_default.sh
# (background, resumable). Budget: STEPS (default 1500) with one torch thread, so two variants
# can run side by side on 2 cores; pre-render the view caches first
# (examples/prerender_view_caches.py --cache cache/views).
set -euo pipefail
cd "$(dirname "$0")/.."
VARIANT="$1"; ROOT="${2:-runs/ablation}"
shift; shift || true
STEPS="${STEPS:-1500}"
case "$VARIANT" in
  B0)       SW=(model.use_cvsi=false model.use_ragc=false model.use_ivsp=false) ;;
  B1)       SW=(model.use_cvsi=true model.use_ragc=false model.use_ivsp=false) ;;
  B2)       SW=(model.use_cvsi=true model.use_ragc=true model.use_ivsp=false) ;;
  B3)       SW=(model.use_cvsi=true model.use_ragc=true model.use_ivsp=true) ;;
  B3_sep)   SW=(model.use_cvsi=true model.use_ragc=true model.use_ivsp=true model.cvsi_shared=false) ;;
  B3_paper) SW=(model.use_cvsi=true model.use_ragc=true model.use_ivsp=true model.ivsp_form=paper) ;;
  B3_l01)   SW=(model.use_cvsi=true model.use_ragc=true model.use_ivsp=true model.lambda_ivsp=0.1) ;;
  B2_sep)   SW=(model.use_cvsi=true model.use_ragc=true model.use_ivsp=false model.cvsi_shared=false) ;;
  B3_sep_l01) SW=(model.use_cvsi=true model.use_ragc=true model.use_ivsp=true model.cvsi_shared=false model.lambda_ivsp=0.1) ;;
  *) echo "unknown variant $VARIANT (B0 B1 B2 B3 B3_sep B3_paper B3_l01 B2_sep B3_sep_l01)"; exit 2 ;;
esac
OMP_NUM_THREADS=1 examples/train_default.sh "$ROOT/$VARIANT" "${SW[@]}" max_steps="$STEPS" val_every=500 \
  num_threads=1 diag_every=50 name="$VARIANT" data.view_cache_dir=cache/views "$@"
