#!/usr/bin/env bash
# The recipe that produced the shipped bundle (runtime/assets/bundle), end to end, on a
# 2-core CPU. Every step resumes where it stopped; STEPS can be raised and re-run.
#   DATA=/work/data CKPT=/work/ckpt bash scripts/train_default_bundle.sh
set -euo pipefail
DATA=${DATA:-/work/data}; CKPT=${CKPT:-/work/ckpt}
VAE_STEPS=${VAE_STEPS:-3000}; INV_STEPS=${INV_STEPS:-9000}; FWD_STEPS=${FWD_STEPS:-7000}; DET_STEPS=${DET_STEPS:-2000}

# 1. data: 400 training clips (seed 1000) and the held-out eval split (seed 900000, with relit twins)
diffren synth --out "$DATA/train" --clips 400 --seed 1000 --kind mixed --res 128 --frames 8 --spp 32 --threads 1
diffren synth --out "$DATA/eval" --clips 16 --seed 900000 --kind mixed --res 128 --frames 8 --spp 64 --threads 1 --relit
# 2. VAE on all 9 image kinds (rgb, 5 G-buffers, 3 env encodings), 64-px crops
diffren train vae --data "$DATA/train" --out "$CKPT" --steps "$VAE_STEPS" --threads 1 --seed 0
# 3. latents once, then the two denoisers side by side (one core each)
diffren train latents --data "$DATA/train" --out "$CKPT" --threads 2 --workers 2
diffren train inverse --data "$DATA/train" --out "$CKPT" --steps "$INV_STEPS" --threads 1 --lr 2e-4 --seed 1 --ckpt-every 500 &
diffren train forward --data "$DATA/train" --out "$CKPT" --steps "$FWD_STEPS" --threads 1 --lr 2e-4 --seed 2 --ckpt-every 500 &
wait
# 4. the deterministic one-step inverse model (σ_det = 80, zero input), from the inverse checkpoint
diffren train inverse-det --data "$DATA/train" --out "$CKPT" --steps "$DET_STEPS" --threads 2 --lr 1e-4 --seed 3
# 5. export to the shipped bundle
diffren export --ckpt "$CKPT" --out runtime/assets/bundle
