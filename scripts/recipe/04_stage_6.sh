#!/usr/bin/env bash
# Stage 6 (session 7), on top of the stage-4 checkpoints ($CKPT4, `diffren train recover`) and the
# stage-5 ones ($CKPT5: stage 4 + the E2E-tuned det. UNet and guided G-buffer decoder of
# scripts/stage5_e2e.sh):
#   1. 2,000 synth-v2 training clips (seed 2000; the first 800 are stage 5's);
#   2. the inverse E2E fine-tune continued with roughness and metallic *anchored* to the stage-4
#      chain (train/e2e_inverse.py --anchor) — measured, not shipped (TRAINING.md, stage 6);
#   3. the forward guided decoder fine-tuned (--init, stage 4's) on a guided cache whose new clips
#      have their radiance hints at the tiers' qualities (12x24 / 48x24 by clip parity; the stage-4
#      entries keep their 12x12 hints). In session 7 the cache was stopped at 1,434 clips (446 at
#      12x12, 651 at 12x24, 337 at 48x24) to leave time for training;
#   4. export: the stage-4 checkpoints with the new guided decoder.
# Every step resumes where it stopped.
#   DATA=/work/data CKPT4=/work/ckpt_final4 CKPT5=/work/ckpt_final5 WORK=/work bash scripts/stage6.sh
set -euo pipefail
DATA=${DATA:-/work/data}; CKPT4=${CKPT4:-/work/ckpt_final4}; CKPT5=${CKPT5:-/work/ckpt_final5}; WORK=${WORK:-/work}
E2E_STEPS=${E2E_STEPS:-1000}; GD_STEPS=${GD_STEPS:-4000}

# 1. data: clips 800–1999 (two shards in parallel)
for s in 0 1; do
  diffren synth --out "$DATA/train2" --clips 2000 --seed 2000 --kind mixed --res 128 --frames 8 --spp 32 --threads 1 --shard $s/2 &
done
wait
# 2. inverse: the anchored E2E continuation (800 clips of the stage-5 guided G-buffer cache)
diffren train inverse-e2e --cache "$WORK/ggcache" --bundle "$WORK/bundle_cache" --ckpt "$CKPT5" --anchor "$CKPT4" \
  --out "$WORK/ckpt_e2e3" --eval-cache "$WORK/ggcache_eval" --steps "$E2E_STEPS" --seed 37 --lr-unet 2e-5 \
  --lr-decoder 1e-4 --warmup 50 --scalar-l2 1.0 --threads 1 --ckpt-every 250 --no-progress
# 3. forward: the guided cache (two shards), then the decoder fine-tuned from stage 4's
for s in 0 1; do
  diffren train guided-cache --data "$DATA/train2" --bundle "$WORK/bundle_cache" --cache "$WORK/gcache" \
    --hint-qualities 12x24,48x24 --shard $s/2 --no-progress &
done
wait
diffren train guided-decoder --cache "$WORK/gcache" --eval-cache "$WORK/gcache_eval" --init "$CKPT4" \
  --out "$WORK/ckpt_gd6" --steps "$GD_STEPS" --lr 3e-4 --threads 1 --ckpt-every 250 --no-progress
# 4. export: the stage-4 checkpoints with the new guided decoder (fp16w storage, int8 with 7-bit weights)
rm -rf "$WORK/ckpt_final6" && cp -r "$CKPT4" "$WORK/ckpt_final6"
cp "$WORK"/ckpt_gd6/guided_decoder.{json,safetensors} "$WORK/ckpt_final6/"
diffren export --ckpt "$WORK/ckpt_final6" --out "$WORK/bundle_v6" --storage fp16w --precision int8 \
  --calib "$DATA/train2/clip_00000" "$DATA/train2/clip_00001" "$DATA/train2/clip_00002" "$DATA/train2/clip_00003"
