#!/usr/bin/env bash
# The long denoiser training on a CUDA machine (issue 11 part 5): the forward model (+ env
# encoder) and the det. inverse model continue from the shipped bundle's weights, with
# DistributedDataParallel over NGPU GPUs, bf16 autocast and window lengths of 1-8 frames
# (so the per-frame "image" variant keeps up with the video model).
#
# Usage (from the repository root, in an env with a CUDA build of torch 2.13 and
# `pip install -e '.[train]'`):
#     NGPU=8 DATA=/data CKPT=/data/ckpt_cuda bash scripts/train_cuda.sh
# Knobs (environment): NGPU (GPUs = processes, default 1), CLIPS (training clips, 2000),
# FWD_MORE / DET_MORE (steps to add to the recovered checkpoints, 40000 / 20000), BATCH
# (clips × 8 frames per GPU per step, 8), LR (5e-5), MIX (window lengths:weights),
# THREADS (CPU threads per rank and for the data steps), PRECISION (bf16 | fp32).
#
# Resumable: every step skips or continues what is already there. The clip renderer and
# the caches are resumable; the checkpoints resume from CKPT/<name>.state.pt (Adam, every
# rank's RNG streams), and each model's final step is fixed at its first run in
# CKPT/<name>.target, so a rerun after an interruption continues to the same point.
# Checkpoints are written by rank 0 from CPU copies: exporting them (step 5) and resuming on
# another machine (even `--device cpu`) work as for a CPU run. Effective batch = NGPU × BATCH
# clips (× 8 frames); every rank draws its own data.
set -euo pipefail
NGPU=${NGPU:-1}; DATA=${DATA:-/work/data}; CKPT=${CKPT:-/work/ckpt_cuda}
CLIPS=${CLIPS:-2000}; FWD_MORE=${FWD_MORE:-40000}; DET_MORE=${DET_MORE:-20000}
BATCH=${BATCH:-8}; LR=${LR:-5e-5}; MIX=${MIX:-8:0.5,4:0.2,2:0.15,1:0.15}
THREADS=${THREADS:-4}; PRECISION=${PRECISION:-bf16}; CPUS=$(nproc)
export OMP_NUM_THREADS=$THREADS

# 1. data: CLIPS synth-v2 training clips (seed 3000; the held-out split stays seed 900000), one shard per core
for ((k = 0; k < CPUS; k++)); do
  diffren synth --out "$DATA/train3" --clips "$CLIPS" --seed 3000 --kind mixed --res 128 --frames 8 --spp 32 \
    --threads 1 --shard "$k/$CPUS" --no-progress &
done
wait
[ -e "$DATA/eval/clip_00000" ] || diffren synth --out "$DATA/eval" --clips 16 --seed 900000 --kind mixed --res 128 \
  --frames 8 --spp 64 --threads 0 --relit --no-progress
# 2. the shipped bundle's checkpoints (the VAE and the latent space stay), and the latents of the data
[ -e "$CKPT/vae.json" ] || diffren train recover --out "$CKPT"
diffren train latents --data "$DATA/train3" --out "$CKPT" --threads "$THREADS" --workers "$CPUS"

target() {  # NAME MORE → the absolute --steps: the recovered step + MORE, fixed at the first run
  local f="$CKPT/$1.target"
  [ -s "$f" ] || python -c 'import json, sys; print(json.load(open(sys.argv[1]))["extra"]["step"] + int(sys.argv[2]))' \
    "$CKPT/$1.json" "$2" > "$f"
  cat "$f"
}
RUN=(torchrun --standalone --nproc_per_node "$NGPU")
# 3. the forward model + env encoder
"${RUN[@]}" -m diffren.train.cli forward --data "$DATA/train3" --out "$CKPT" --steps "$(target forward "$FWD_MORE")" \
  --device cuda --precision "$PRECISION" --batch "$BATCH" --frames 8 --frames-mix "$MIX" --lr "$LR" --seed 21 \
  --threads "$THREADS" --ckpt-every 1000 --log-every 50 --no-progress
# 4. the det. inverse model (from its own recovered checkpoint, not from `inverse`)
"${RUN[@]}" -m diffren.train.cli inverse-det --data "$DATA/train3" --out "$CKPT" --steps "$(target inverse_det "$DET_MORE")" \
  --device cuda --precision "$PRECISION" --batch "$BATCH" --frames 8 --frames-mix "$MIX" --lr "$LR" --seed 23 \
  --threads "$THREADS" --ckpt-every 1000 --log-every 50 --no-progress
# 5. export (fp16-stored weights, int8 variants calibrated on four training clips), then the eval
diffren export --ckpt "$CKPT" --out "$DATA/bundle_cuda" --storage fp16w --precision int8 \
  --calib "$DATA/train3/clip_00000" "$DATA/train3/clip_00001" "$DATA/train3/clip_00002" "$DATA/train3/clip_00003"
diffren eval "$DATA/eval" --bundle "$DATA/bundle_cuda" --out "$DATA/eval_cuda"
