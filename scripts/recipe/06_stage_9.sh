#!/usr/bin/env bash
# Recipe of the shipped bundle, step 6 of 7: stage 9 (trained 2026-12-20), the det. inverse chain with the
# pixel condition, on all 2,000 synth-v2 clips. On top of step 5's checkpoints and its guided G-buffer cache
# (all 2,000 clips here; end-to-end training recomputes the det. latents from the cached frames):
#   1. the cache of any clip step 5 did not cache, and of the tuning split (seed 700000, 24 clips, never
#      trained on: the end-of-run report is on it);
#   2. the det. UNet grown by the zero-initialised patch stem (--pixel-cond), UNet lr 4e-5, stem 5e-4,
#      each training window mirrored left-right with p = ½ (--augment), 5,500 steps;
#   3. export: step 5's checkpoints with the two tuned ones, and the held-out eval of the result.
# Ships from here: inverse_unet_det (+ pixel stem) and guided_gbuffer_decoder. Stages 8, 10 and 11 were
# measured and not shipped (experiments/stage8.sh, stage10.sh, stage11.sh).
# Every step resumes where it stopped.
#   DATA=/work/data WORK=/work bash scripts/recipe/06_stage_9.sh           → $BUNDLE (default $WORK/bundle)
set -euo pipefail
DATA=${DATA:-/work/data}; WORK=${WORK:-/work}; CKPT=${CKPT:-$WORK/ckpt_final9}; PREV=${PREV:-$WORK/bundle_s7}
BUNDLE=${BUNDLE:-$WORK/bundle}; STEPS=${STEPS:-5500}

[ -e "$CKPT/inverse_det.json" ] || diffren train recover --bundle "$PREV" --out "$CKPT"
# 1.
[ -e "$DATA/tune/clip_00023" ] || diffren synth --out "$DATA/tune" --clips 24 --seed 700000 --kind mixed --spp 32
for s in 0 1; do
  diffren train guided-gbuffer-cache --data "$DATA/train2" --bundle "$PREV" --cache "$WORK/ggcache" \
    --shard $s/2 --no-progress &
done
wait
[ -e "$WORK/ggcache_tune/cache.json" ] || diffren train guided-gbuffer-cache --data "$DATA/tune" \
  --bundle "$PREV" --cache "$WORK/ggcache_tune" --no-progress
# 2.
diffren train inverse-e2e --cache "$WORK/ggcache" --bundle "$PREV" --eval-cache "$WORK/ggcache_tune" \
  --angle --threads 1 --ckpt-every 250 --no-progress --ckpt "$CKPT" --steps "$STEPS" --lr-unet 4e-5 \
  --lr-decoder 2e-4 --lr-pixel 5e-4 --pixel-cond --scalar-l2 1.0 --out "$WORK/ckpt_pxE" --seed 48 --augment
# 3.
rm -rf "$WORK/ckpt_s9" && cp -r "$CKPT" "$WORK/ckpt_s9"
cp "$WORK/ckpt_pxE"/{inverse_det,guided_gbuffer_decoder}.{json,safetensors} "$WORK/ckpt_s9/"
diffren export --ckpt "$WORK/ckpt_s9" --out "$BUNDLE" --storage fp16w --precision int8 \
  --calib "$DATA/train2/clip_00000" "$DATA/train2/clip_00001" "$DATA/train2/clip_00002" "$DATA/train2/clip_00003"
diffren eval "$DATA/eval" --out "$WORK/eval_s9" --max-clips 8 --bundle "$BUNDLE"
