#!/usr/bin/env bash
# Recipe of the shipped bundle, step 7 of 8: the full-resolution inverse network (pixel_inverse, the default
# estimator), trained by the resumable campaign (train/inverse_campaign.py, docs/training.md) on one core.
#   1. the splits: v3 tuning (seed 710000, 40 clips, with path-traced relit twins: the campaign scores and
#      promotes on it), v3 held-out (seed 910000, 24 clips: reported, never chosen on) and 96 clips of the earlier
#      generator mixed into 40 % of the training windows (seed 2000);
#   2. the campaign: it renders its own v3 training clips (dataset seed 3000, 16 more every 250 steps), trains
#      windows of 4 frames of 2 clips under bfloat16 autocast where the CPU gains from it, weighs object pixels 3×
#      in the normals' loss, scores the EMA weights on the tuning split every 2000 steps and promotes them when
#      object-pixel normals improve and neither relighting nor albedo drops by more than its standard error.
#      Run it again (it resumes) until the learning curve flattens (runtime/assets/bundle/TRAINING.md says which
#      step shipped and how the campaign went; steps 28000–32000 were a branch that became the main line);
#   3. export the promoted weights, add them to step 6's bundle, choose the coverage threshold on the two tuning
#      splits (written into the new bundle's manifest by --set), report held-out.
#   DATA=/work/data WORK=/work HOURS=2 bash scripts/recipe/07_inverse_campaign.sh     → $BUNDLE (default $WORK/bundle)
set -euo pipefail
DATA=${DATA:-/work/data}; WORK=${WORK:-/work}; PREV=${PREV:-$WORK/bundle}; BUNDLE=${BUNDLE:-$WORK/bundle_s7}
STATE=${STATE:-$WORK/campaign/inverse}; HOURS=${HOURS:-2}
# 1.
[ -e "$DATA/v3_tune/clip_00039.relit" ] || diffren synth --out "$DATA/v3_tune" --clips 40 --seed 710000 --kind v3 --relit
[ -e "$DATA/v3_heldout/clip_00023.relit" ] || diffren synth --out "$DATA/v3_heldout" --clips 24 --seed 910000 --kind v3 --relit
[ -e "$DATA/tune_v2/clip_00023" ] || diffren synth --out "$DATA/tune_v2" --clips 24 --seed 700000 --kind mixed --res 128 \
  --frames 8 --spp 64
[ -e "$DATA/train_v2/clip_00095" ] || diffren synth --out "$DATA/train_v2" --clips 96 --seed 2000 --kind mixed --res 128 \
  --frames 8 --spp 32
# 2. (taskset -c 0 keeps it on one core; run again to go on)
taskset -c 0 diffren train inverse-campaign --state "$STATE" --data "$DATA/v3_train_s16" --tune "$DATA/v3_tune" \
  --extra-data "$DATA/train_v2" --extra-share 0.4 --object-normal-weight 2 --min-clips 1000 --hours "$HOURS" \
  --threads 1 \
  --curve-md results/inverse_campaign/curve.md
# 3.
diffren train inverse-campaign --state "$STATE" --data "$DATA/v3_train_s16" --tune "$DATA/v3_tune" \
  --export-checkpoint "$WORK/ckpt_pixel_inverse"
python -m diffren.export.add_graph --bundle "$PREV" --ckpt "$WORK/ckpt_pixel_inverse" --graph pixel_inverse --out "$BUNDLE"
python experiments/coverage_threshold.py "$DATA/v3_tune" "$DATA/tune_v2" --bundle "$BUNDLE" --set \
  --out "$WORK/coverage_threshold.md"
python experiments/estimator_compare.py --bundle "$BUNDLE" --out "$WORK/inverse_estimators.md" \
  --run pixel:"$DATA/v3_heldout":estimator=pixel
