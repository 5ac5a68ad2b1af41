#!/usr/bin/env bash
# Recipe of the shipped bundle, step 4 of 7: stage 6 (trained 2026-12-16), on top of step 3's checkpoints:
#   1. 2,000 synth-v2 training clips (seed 2000; the first 600 are step 3's);
#   2. the forward guided decoder fine-tuned (--init, step 3's) on a guided cache whose new clips have
#      their radiance hints at the quality tiers' settings (12x24 / 48x24 by clip parity; step 3's
#      entries keep their 12x12 hints). The shipped decoder's cache was stopped at 1,434 clips (446 at
#      12x12, 651 at 12x24, 337 at 48x24);
#   3. export: step 3's checkpoints with the new guided decoder.
# Ships from here: guided_decoder (the shipped one). (Stage 5, an end-to-end inverse fine-tune, was
# measured and not shipped: experiments/stage5_e2e.sh.)
# Every step resumes where it stopped.
#   DATA=/work/data WORK=/work bash scripts/recipe/04_stage_6.sh           → $WORK/bundle_s6
set -euo pipefail
DATA=${DATA:-/work/data}; WORK=${WORK:-/work}; CKPT4=${CKPT4:-$WORK/ckpt_final4}
GD_STEPS=${GD_STEPS:-4000}

# 1. data: clips 600–1999 (two shards in parallel)
for s in 0 1; do
  diffren synth --out "$DATA/train2" --clips 2000 --seed 2000 --kind mixed --res 128 --frames 8 --spp 32 --threads 1 --shard $s/2 &
done
wait
# 2. forward: the guided cache (two shards), then the decoder fine-tuned from step 3's
for s in 0 1; do
  diffren train guided-cache --data "$DATA/train2" --bundle "$WORK/bundle_cache" --cache "$WORK/gcache" \
    --hint-qualities 12x24,48x24 --shard $s/2 --no-progress &
done
wait
diffren train guided-decoder --cache "$WORK/gcache" --eval-cache "$WORK/gcache_eval" --init "$CKPT4" \
  --out "$WORK/ckpt_gd6" --steps "$GD_STEPS" --lr 3e-4 --threads 1 --ckpt-every 250 --no-progress
# 3. export: step 3's checkpoints with the new guided decoder (fp16w storage, int8 with 7-bit weights)
rm -rf "$WORK/ckpt_final6" && cp -r "$CKPT4" "$WORK/ckpt_final6"
cp "$WORK"/ckpt_gd6/guided_decoder.{json,safetensors} "$WORK/ckpt_final6/"
diffren export --ckpt "$WORK/ckpt_final6" --out "$WORK/bundle_s6" --storage fp16w --precision int8 \
  --calib "$DATA/train2/clip_00000" "$DATA/train2/clip_00001" "$DATA/train2/clip_00002" "$DATA/train2/clip_00003"
