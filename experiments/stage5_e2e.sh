#!/usr/bin/env bash
# Stage 5 (2026-12-16), measured and not shipped: the det. inverse model fine-tuned end to end through its decoders
# (train/e2e_inverse.py; issue 12 part 2), on top of the stage-4 bundle. Everything else ships
# unchanged (re-exported from `diffren train recover`). Every step resumes where it stopped.
#   DATA=/work/data CKPT=/work/ckpt_final4 WORK=/work bash experiments/stage5_e2e.sh
# Needs scripts/recipe/03_stage_4.sh's bundle copy ($WORK/bundle_cache: the stage-4 bundle with its
# exposure references) and guided-gbuffer caches; 800 training clips here.
set -euo pipefail
DATA=${DATA:-/work/data}; CKPT=${CKPT:-/work/ckpt_final4}; WORK=${WORK:-/work}
STEPS=${STEPS:-5500}

# 1. data: 800 synth-v2 training clips (seed 2000; the first 600 are stage 4's), two shards in parallel
diffren synth --out "$DATA/train2" --clips 800 --seed 2000 --kind mixed --res 128 --frames 8 --spp 32 --threads 1 --shard 0/2 &
diffren synth --out "$DATA/train2" --clips 800 --seed 2000 --kind mixed --res 128 --frames 8 --spp 32 --threads 1 --shard 1/2 &
wait
[ -e "$CKPT/inverse_det.json" ] || diffren train recover --out "$CKPT"
# 2. the frames, coverage and target codes of every clip (the det. latents in it are not used)
diffren train guided-gbuffer-cache --data "$DATA/train2" --bundle "$WORK/bundle_cache" --cache "$WORK/ggcache"
diffren train guided-gbuffer-cache --data "$DATA/eval" --bundle "$WORK/bundle_cache" --cache "$WORK/ggcache_eval"
# 3. end to end: det. UNet (lr 3e-5) + guided G-buffer decoder (lr 2e-4) trained, joint decoder frozen,
#    windows of 8/4/2/1 frames (p = 0.5/0.2/0.15/0.15), 8 frames per step, decoder crops of 64²
diffren train inverse-e2e --cache "$WORK/ggcache" --bundle "$WORK/bundle_cache" --ckpt "$CKPT" \
  --out "$WORK/ckpt_e2e" --eval-cache "$WORK/ggcache_eval" --steps "$STEPS" --seed 31 \
  --lr-unet 3e-5 --lr-decoder 2e-4 --threads 1 --ckpt-every 250 --no-progress
# 4. the stage-4 checkpoints with the two tuned ones, exported (fp16w storage, int8 with 7-bit weights)
rm -rf "$WORK/ckpt_final5" && cp -r "$CKPT" "$WORK/ckpt_final5"
cp "$WORK"/ckpt_e2e/{inverse_det,guided_gbuffer_decoder}.{json,safetensors} "$WORK/ckpt_final5/"
diffren export --ckpt "$WORK/ckpt_final5" --out "$WORK/bundle_v5" --storage fp16w --precision int8 \
  --calib "$DATA/train2/clip_00000" "$DATA/train2/clip_00001" "$DATA/train2/clip_00002" "$DATA/train2/clip_00003"
