#!/usr/bin/env bash
# Stage 9 (session 11): the det. inverse chain with the pixel condition, on all 2,000 synth-v2 clips.
# On top of the shipped stage-7 checkpoints (`diffren train recover`, or /work/ckpt_final9) and the
# data and guided G-buffer cache of scripts/stage7.sh steps 1–2 run with --clips 2000 (seed 2000;
# the cache made with the stage-6 bundle; E2E recomputes the det. latents from the cached frames):
#   1. D, E side by side, one core each, 5,500 steps: the det. UNet grown by the zero-initialised patch
#      stem (--pixel-cond), UNet lr 4e-5, stem 5e-4; E also mirrors (normal x negated) and reverses its
#      training windows (--augment, train/e2e_inverse.py E2EClips);
#   2. both scored on training, held-out and tuning clips (scripts/fit_gap.py, torch chain);
#   3. the chosen one (WINNER=D|E) exported and evaluated as deployed, with the mirror ensemble row.
# Every run's end-of-run report is on the tuning split. Every step resumes where it stopped.
#   DATA=/work/data CKPT=/work/ckpt_final9 WORK=/work WINNER=E bash scripts/stage9.sh
set -euo pipefail
DATA=${DATA:-/work/data}; CKPT=${CKPT:-/work/ckpt_final9}; WORK=${WORK:-/work}; WINNER=${WINNER:-E}
E2E="diffren train inverse-e2e --cache $WORK/ggcache --bundle runtime/assets/bundle --eval-cache $WORK/ggcache_tune
  --angle --threads 1 --ckpt-every 250 --no-progress --ckpt $CKPT --steps 5500 --lr-unet 4e-5 --lr-decoder 2e-4
  --lr-pixel 5e-4 --pixel-cond --scalar-l2 1.0"

[ -e "$CKPT/inverse_det.json" ] || diffren train recover --out "$CKPT"
[ -e "$WORK/ggcache_tune/cache.json" ] || diffren train guided-gbuffer-cache --data "$DATA/tune" \
  --bundle runtime/assets/bundle --cache "$WORK/ggcache_tune" --no-progress
[ -e "$WORK/ggcache_eval/cache.json" ] || diffren train guided-gbuffer-cache --data "$DATA/eval" \
  --bundle runtime/assets/bundle --cache "$WORK/ggcache_eval" --no-progress
# 1.
$E2E --out "$WORK/ckpt_pxD" --seed 47 &
$E2E --out "$WORK/ckpt_pxE" --seed 48 --augment &
wait
# 2.
python scripts/fit_gap.py --ckpt "$CKPT" --ckpt "$WORK/ckpt_pxD" --ckpt "$WORK/ckpt_pxE" --joint-ckpt "$CKPT" \
  --train-cache "$WORK/ggcache" --train-clips 0:2000:125 --cache "held-out=$WORK/ggcache_eval" \
  --cache "tuning=$WORK/ggcache_tune" --bundle runtime/assets/bundle --out results/stage10/fit_gap.md
# 3.
rm -rf "$WORK/ckpt_s9" && cp -r "$CKPT" "$WORK/ckpt_s9"
cp "$WORK/ckpt_px$WINNER"/{inverse_det,guided_gbuffer_decoder}.{json,safetensors} "$WORK/ckpt_s9/"
diffren export --ckpt "$WORK/ckpt_s9" --out "$WORK/bundle_s9" --storage fp16w --precision int8 \
  --calib "$DATA/train2/clip_00000" "$DATA/train2/clip_00001" "$DATA/train2/clip_00002" "$DATA/train2/clip_00003"
diffren eval "$DATA/eval" --out "$WORK/eval_s9" --max-clips 8 --bundle "$WORK/bundle_s9"
