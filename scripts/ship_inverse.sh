#!/usr/bin/env bash
# A candidate bundle from the inverse campaign's promoted weights, measured as the shipped one was, so that the
# two can be compared before anything is copied into runtime/assets/bundle (docs/training.md, "Shipping"):
#   1. the promoted EMA weights → $OUT/ckpt, added to the shipped bundle as its pixel_inverse graph → $OUT/bundle;
#   2. the coverage threshold chosen on the two tuning splits and written into $OUT/bundle's manifest;
#   3. the held-out figures: experiments/estimator_compare.py (v3 held-out and the v2 held-out split, the same
#      seven runs as results/inverse_estimators.md), compared clip by clip with the shipped bundle's
#      (experiments/paired_compare.py → $OUT/paired.md), `diffren eval` on 8 v2 clips, the photographs and the pan;
#   4. the candidate on the tuning split (score_shipped: the figure a later step has to beat, were it shipped).
# Each step's output is kept and a step whose output is there is skipped (run it again after a stop).
#   STATE=/work/campaign/inverse DATA=/work/data bash scripts/ship_inverse.sh OUT        (~35 min on one core)
# Shipping it: copy $OUT/bundle/pixel_inverse.onnx and manifest.json into runtime/assets/bundle, the results
# into results/, and look at $OUT/photos and $OUT/demo first.
set -euo pipefail
OUT=${1:?usage: ship_inverse.sh OUT}
STATE=${STATE:-/work/campaign/inverse}; DATA=${DATA:-/work/data}; PY=${PY:-python}
mkdir -p "$OUT"
run() { echo "[ship] $*" >&2; "$@"; }
# 1.
[ -e "$OUT/ckpt/pixel_inverse.safetensors" ] || run diffren train inverse-campaign --state "$STATE" \
  --data "$DATA/v3_train_s16" --tune "$DATA/v3_tune" --export-checkpoint "$OUT/ckpt"
[ -e "$OUT/bundle/manifest.json" ] || run "$PY" -m diffren.export.add_graph --bundle runtime/assets/bundle \
  --ckpt "$OUT/ckpt" --graph pixel_inverse --out "$OUT/bundle"
# 2.
[ -e "$OUT/coverage_threshold.md" ] || run "$PY" experiments/coverage_threshold.py "$DATA/v3_tune" \
  "$DATA/tune_v2" --bundle "$OUT/bundle" --set --out "$OUT/coverage_threshold.md"
# 3.
H="$DATA/v3_heldout"; E="$DATA/eval"
[ -e "$OUT/inverse_estimators.md" ] || run "$PY" experiments/estimator_compare.py --bundle "$OUT/bundle" \
  --out "$OUT/inverse_estimators.md" --run latent:$H:estimator=latent --run pixel:$H:estimator=pixel \
  --run pixel:$H:estimator=pixel,ensemble=none --run pixel:$H:estimator=pixel,temporal=off \
  --run latent:$E:estimator=latent --run pixel:$E:estimator=pixel --run pixel:$E:estimator=pixel,ensemble=none
# the shipped bundle's runs of the same clips, and the two compared clip by clip (differences beyond 2 SE)
[ -e "$OUT/shipped_estimators.md" ] || run "$PY" experiments/estimator_compare.py --out "$OUT/shipped_estimators.md" \
  --run pixel:$H:estimator=pixel --run pixel:$E:estimator=pixel
[ -e "$OUT/paired.md" ] || run "$PY" experiments/paired_compare.py --base "$OUT/shipped_estimators.json" \
  --candidate "$OUT/inverse_estimators.json" --out "$OUT/paired.md"
[ -e "$OUT/eval/eval.md" ] || run diffren eval "$E" --out "$OUT/eval" --max-clips 8 --threads 1 --bundle "$OUT/bundle"
[ -e "$OUT/photos/photos.md" ] || run "$PY" -m diffren.runtime.eval.photos --out "$OUT/photos" --bundle "$OUT/bundle"
[ -e "$OUT/demo/decomposition.png" ] || run diffren demo --out "$OUT/demo" --bundle "$OUT/bundle"
# 4.
[ -e "$OUT/tune/shipped.json" ] || run diffren train inverse-campaign --state "$OUT/tune" \
  --data "$DATA/v3_train_s16" --tune "$DATA/v3_tune" --score-shipped "$OUT/bundle"
echo "[ship] $OUT: read $OUT/paired.md; compare $OUT/inverse_estimators.md with results/inverse_estimators.md, $OUT/eval/eval.md with" \
  "results/eval.md, $OUT/photos/photos.md with results/photos/photos.md" >&2
