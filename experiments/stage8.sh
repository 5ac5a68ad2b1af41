#!/usr/bin/env bash
# Stage 8 (2026-12-20), measured and not shipped (runtime/assets/bundle/TRAINING.md stage 8):
# on top of the shipped stage-7 checkpoints (`diffren train recover`, or scripts/recipe/05_stage_7.sh's /work/ckpt_final9)
# and stage 7's data and cache (scripts/recipe/05_stage_7.sh step 1: 985 synth-v2 clips, seed 2000, and their
# guided G-buffer cache; E2E recomputes the det. latents from the cached frames):
#   1. A, B side by side, one core each: the det. UNet grown by a zero-initialised patch stem on the
#      frames space-to-depth (--pixel-cond, train/unet.py grow_pixel_stem: both start exactly at the
#      shipped model); A: UNet lr 3e-5, stem 3e-4; B: UNet 6e-5, stem 1e-3;
#   2. C (from A) and X (from stage 7) side by side: roughness and metallic by MSE alone (--scalar-l1 0);
#   3. A exported, for the deployed held-out eval (`diffren eval DATA/eval --bundle WORK/bundle_v10`).
# Every run's end-of-run report is on the tuning split (nothing trained on it); experiments/fit_gap.py scores
# the checkpoints on training, held-out and tuning clips. Every step resumes where it stopped.
#   DATA=/work/data CKPT=/work/ckpt_final9 WORK=/work bash experiments/stage8.sh
set -euo pipefail
DATA=${DATA:-/work/data}; CKPT=${CKPT:-/work/ckpt_final9}; WORK=${WORK:-/work}
E2E="diffren train inverse-e2e --cache $WORK/ggcache --bundle runtime/assets/bundle --eval-cache $WORK/ggcache_tune
  --angle --threads 1 --ckpt-every 250 --no-progress"

[ -e "$CKPT/inverse_det.json" ] || diffren train recover --out "$CKPT"
[ -e "$WORK/ggcache_tune/cache.json" ] || diffren train guided-gbuffer-cache --data "$DATA/tune" \
  --bundle runtime/assets/bundle --cache "$WORK/ggcache_tune" --no-progress
# 1.
$E2E --ckpt "$CKPT" --out "$WORK/ckpt_pxA" --steps 5000 --seed 43 --lr-unet 3e-5 --lr-decoder 2e-4 --lr-pixel 3e-4 \
  --pixel-cond --scalar-l2 1.0 &
$E2E --ckpt "$CKPT" --out "$WORK/ckpt_pxB" --steps 5000 --seed 44 --lr-unet 6e-5 --lr-decoder 2e-4 --lr-pixel 1e-3 \
  --pixel-cond --scalar-l2 1.0 &
wait
# 2.
rm -rf "$WORK/ckpt_r2init" && cp -r "$CKPT" "$WORK/ckpt_r2init"
cp "$WORK/ckpt_pxA"/{inverse_det,guided_gbuffer_decoder}.{json,safetensors} "$WORK/ckpt_r2init/"
$E2E --ckpt "$WORK/ckpt_r2init" --out "$WORK/ckpt_pxC" --steps 2500 --seed 45 --lr-unet 2e-5 --lr-decoder 1e-4 \
  --lr-pixel 1e-4 --warmup 50 --pixel-cond --scalar-l2 2.0 --scalar-l1 0 &
$E2E --ckpt "$CKPT" --out "$WORK/ckpt_mse7" --steps 2500 --seed 46 --lr-unet 2e-5 --lr-decoder 1e-4 --warmup 50 \
  --scalar-l2 2.0 --scalar-l1 0 &
wait
# 3.
diffren export --ckpt "$WORK/ckpt_r2init" --out "$WORK/bundle_v10" --storage fp16w --precision int8 \
  --calib "$DATA/train2/clip_00000" "$DATA/train2/clip_00001" "$DATA/train2/clip_00002" "$DATA/train2/clip_00003"
diffren eval "$DATA/eval" --out "$WORK/eval_v10" --max-clips 8 --bundle "$WORK/bundle_v10"
python experiments/fit_gap.py --ckpt "$CKPT" --ckpt "$WORK/ckpt_pxA" --ckpt "$WORK/ckpt_pxB" --joint-ckpt "$CKPT" \
  --train-cache "$WORK/ggcache" --train-clips 0:400:25 --cache "held-out=$WORK/ggcache_eval" \
  --cache "tuning=$WORK/ggcache_tune" --bundle runtime/assets/bundle --out results/stage9/fit_gap.md
