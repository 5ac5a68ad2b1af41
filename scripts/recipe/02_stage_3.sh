#!/usr/bin/env bash
# Recipe of the shipped bundle, step 2 of 7: stage 3 (trained 2026-12-16, about 1 h 15 min with both cores).
# From step 1's bundle, on synth-v2 data. The checkpoints are rebuilt from the bundle's graphs
# (`diffren train recover`, exact: re-exporting them reproduces every graph), then, in the same latent
# space (the VAE is unchanged):
#   * the G-buffer decoder (new: the five buffers in one decode) is trained;
#   * the det. model and the forward model (+ env encoder) continue on 400 synth-v2 clips (seed 2000)
#     from their weights (fresh Adam, constant lr).
# Ships from here: forward_unet + env_encoder (17,000 steps), gbuffer_decoder. (A continuation of the
# sampled inverse model measured worse on the held-out split and was not shipped: the bundle keeps step 1's.)
# Two chains, one core each. Every step resumes where it stopped.
#   DATA=/work/data WORK=/work bash scripts/recipe/02_stage_3.sh           → $WORK/bundle_s3
set -euo pipefail
DATA=${DATA:-/work/data}; WORK=${WORK:-/work}; CKPT=${CKPT:-$WORK/ckpt_v2}; PREV=${PREV:-$WORK/bundle_s2}
DEC_STEPS=${DEC_STEPS:-8000}; DET_STEPS=${DET_STEPS:-9000}; FWD_STEPS=${FWD_STEPS:-17000}
LR=${LR:-5e-5}

# 1. data: 400 synth-v2 training clips (the held-out split stays seed 900000)
diffren synth --out "$DATA/train2" --clips 400 --seed 2000 --kind mixed --res 128 --frames 8 --spp 32 --threads 1 --shard 0/2 &
diffren synth --out "$DATA/train2" --clips 400 --seed 2000 --kind mixed --res 128 --frames 8 --spp 32 --threads 1 --shard 1/2 &
wait
# 2. step 1's checkpoints, and the latents of the new data (and of the eval split) under its VAE
[ -e "$CKPT/vae.json" ] || diffren train recover --bundle "$PREV" --out "$CKPT"
diffren train latents --data "$DATA/train2" --out "$CKPT" --threads 2 --workers 2
diffren train latents --data "$DATA/eval" --out "$CKPT" --threads 2
# 3. chain A: the G-buffer decoder | chain B: the det. model, then the forward model
diffren train gbuffer-decoder --data "$DATA/train2" --out "$CKPT" --steps "$DEC_STEPS" --threads 1 --seed 6 \
  --eval-data "$DATA/eval" --eval-clips 16 --no-progress &
( diffren train inverse-det --data "$DATA/train2" --out "$CKPT" --steps "$DET_STEPS" --threads 1 --lr "$LR" --seed 13 \
    --ckpt-every 500 --no-progress
  diffren train forward --data "$DATA/train2" --out "$CKPT" --steps "$FWD_STEPS" --threads 1 --lr "$LR" --seed 12 \
    --ckpt-every 500 --no-progress ) &
wait
# 4. export (fp16-stored weights, int8 variants calibrated on four training clips)
diffren export --ckpt "$CKPT" --out "$WORK/bundle_s3" --storage fp16w --precision int8 \
  --calib "$DATA/train2/clip_00000" "$DATA/train2/clip_00001" "$DATA/train2/clip_00002" "$DATA/train2/clip_00003"
