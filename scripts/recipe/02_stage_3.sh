#!/usr/bin/env bash
# Stage 3 (session 4): continue the shipped bundle on synth-v2 data, from the bundle itself.
# The machine that trained stages 1-2 kept nothing, so the checkpoints are rebuilt from the
# shipped graphs (`diffren train recover`, exact: re-exporting them reproduces every graph),
# then, in the same latent space (the VAE is unchanged):
#   * the G-buffer decoder (new: the five buffers in one decode) is trained;
#   * the det. model, the forward model (+ env encoder) and the inverse model continue on
#     400 synth-v2 clips (seed 2000) from their shipped weights (fresh Adam, constant lr).
# Two chains, one core each. Every step resumes where it stopped.
#   DATA=/work/data CKPT=/work/ckpt_v2 bash scripts/finetune_v2.sh
set -euo pipefail
DATA=${DATA:-/work/data}; CKPT=${CKPT:-/work/ckpt_v2}
DEC_STEPS=${DEC_STEPS:-8000}; DET_STEPS=${DET_STEPS:-9000}; FWD_STEPS=${FWD_STEPS:-17000}; INV_STEPS=${INV_STEPS:-14000}
LR=${LR:-5e-5}

# 1. data: 400 synth-v2 training clips (the held-out split stays seed 900000)
diffren synth --out "$DATA/train2" --clips 400 --seed 2000 --kind mixed --res 128 --frames 8 --spp 32 --threads 1 --shard 0/2 &
diffren synth --out "$DATA/train2" --clips 400 --seed 2000 --kind mixed --res 128 --frames 8 --spp 32 --threads 1 --shard 1/2 &
wait
# 2. the shipped bundle's checkpoints, and the latents of the new data (and of the eval split) under its VAE
[ -e "$CKPT/vae.json" ] || diffren train recover --out "$CKPT"
diffren train latents --data "$DATA/train2" --out "$CKPT" --threads 2 --workers 2
diffren train latents --data "$DATA/eval" --out "$CKPT" --threads 2
# 3. chain A: the G-buffer decoder, then the inverse model | chain B: the det. model, then the forward model
( diffren train gbuffer-decoder --data "$DATA/train2" --out "$CKPT" --steps "$DEC_STEPS" --threads 1 --seed 6 \
    --eval-data "$DATA/eval" --eval-clips 16 --no-progress
  diffren train inverse --data "$DATA/train2" --out "$CKPT" --steps "$INV_STEPS" --threads 1 --lr "$LR" --seed 11 \
    --ckpt-every 500 --no-progress ) &
( diffren train inverse-det --data "$DATA/train2" --out "$CKPT" --steps "$DET_STEPS" --threads 1 --lr "$LR" --seed 13 \
    --ckpt-every 500 --no-progress
  diffren train forward --data "$DATA/train2" --out "$CKPT" --steps "$FWD_STEPS" --threads 1 --lr "$LR" --seed 12 \
    --ckpt-every 500 --no-progress ) &
wait
# 4. export (fp16-stored weights, int8 variants calibrated on four training clips)
diffren export --ckpt "$CKPT" --out "$DATA/bundle_v2" --storage fp16w --precision int8 \
  --calib "$DATA/train2/clip_00000" "$DATA/train2/clip_00001" "$DATA/train2/clip_00002" "$DATA/train2/clip_00003"
