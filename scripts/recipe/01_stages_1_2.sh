#!/usr/bin/env bash
# Recipe of the shipped bundle, step 1 of 7: stages 1 and 2 (trained 2026-12-13, 2-core CPU; stage 1
# about 2 h, stage 2 about 1 h 15 min with both cores). Stage 1 trains everything; stage 2 continues it
# without touching the latent space: a decoder-only VAE fine-tune (encoder frozen), the tiny VAE distilled
# into the same latent space, longer runs of the det. and forward models.
# Ships from here: vae_encoder, vae_decoder (fine-tuned), vae_*_tiny, inverse_unet (sampled).
# The data of these stages was synth generator version 1; today's `--kind mixed` renders version 2.
# Every step resumes where it stopped; STEPS can be raised and re-run.
#   DATA=/work/data WORK=/work bash scripts/recipe/01_stages_1_2.sh        → $WORK/bundle_s2
set -euo pipefail
DATA=${DATA:-/work/data}; WORK=${WORK:-/work}; CKPT=${CKPT:-$WORK/ckpt}
CKPT2=${CKPT2:-$CKPT.stage2}; DEC=${DEC:-$CKPT.decoder}; FINAL=${FINAL:-$CKPT.final}
VAE_STEPS=${VAE_STEPS:-3000}; INV_STEPS=${INV_STEPS:-9000}; FWD_STEPS=${FWD_STEPS:-7000}; DET_STEPS=${DET_STEPS:-2000}
DEC_STEPS=${DEC_STEPS:-6000}; TINY_STEPS=${TINY_STEPS:-4000}; DET2_STEPS=${DET2_STEPS:-5000}; FWD2_STEPS=${FWD2_STEPS:-11000}

# ---- stage 1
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

# ---- stage 2 (same latent space: every stage-1 latent and denoiser stays valid)
mkdir -p "$CKPT2"
for n in vae env_encoder inverse forward inverse_det; do
  for ext in safetensors json state.pt log.csv; do [ -e "$CKPT/$n.$ext" ] && cp -n "$CKPT/$n.$ext" "$CKPT2/" || true; done
done
rm -f "$CKPT2/vae.state.pt"
# 5. decoder-only VAE fine-tune (encoder frozen) | the det. model, then the tiny VAE, then the forward model
diffren train vae --data "$DATA/train" --out "$DEC" --steps "$DEC_STEPS" --threads 1 --seed 4 --lr 1e-4 --crop 64 \
  --decoder-from "$CKPT" --ckpt-every 500 --eval-data "$DATA/eval" --eval-clips 32 --eval-frames 1 &
( diffren train inverse-det --data "$DATA/train" --out "$CKPT2" --steps "$DET2_STEPS" --threads 1 --lr 1e-4 --seed 3 --ckpt-every 500
  diffren train vae-tiny --data "$DATA/train" --out "$CKPT2" --vae "$CKPT" --steps "$TINY_STEPS" --threads 1 --seed 5 \
    --eval-data "$DATA/eval" --eval-clips 32
  diffren train forward --data "$DATA/train" --out "$CKPT2" --steps "$FWD2_STEPS" --threads 1 --lr 1e-4 --seed 2 --ckpt-every 500 ) &
wait
# 6. the bundle's checkpoints: the fine-tuned VAE + stage-2 models
mkdir -p "$FINAL"
cp "$DEC"/vae.safetensors "$DEC"/vae.json "$FINAL/"
for n in env_encoder inverse forward inverse_det vae_tiny; do cp "$CKPT2/$n.safetensors" "$CKPT2/$n.json" "$FINAL/"; done
# 7. export: fp16-stored weights (fp32 compute), int8 variants calibrated on 4 training clips
diffren export --ckpt "$FINAL" --out "$WORK/bundle_s2" --storage fp16w --precision int8 \
  --calib "$DATA/train/clip_00000" "$DATA/train/clip_00001" "$DATA/train/clip_00002" "$DATA/train/clip_00003"
