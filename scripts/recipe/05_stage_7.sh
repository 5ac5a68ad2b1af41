#!/usr/bin/env bash
# Stage 7 (session 9), on top of the shipped bundle's checkpoints (`diffren train recover`):
#   1. synth-v2 training clips (seed 2000; two --shard processes; in session 9 stopped after 40 min, at
#      985 clips — run with CLIPS=2000 to the end, or stop it the same way);
#   2. the guided G-buffer cache of those clips (the deployed det. path of the shipped bundle);
#   3. two runs side by side, one core each:
#      a. the guided G-buffer decoder fine-tuned on whole frames (crop 0: its GroupNorms see the
#         statistics they see at run time), the normals' loss the angle itself (--angle) and an MSE
#         on roughness/metallic beside their L1 (--scalar-l2);
#      b. the det. inverse UNet + guided decoder end to end (train/e2e_inverse.py) with the same losses;
#   4. export of the chosen run, (b): the recovered checkpoints with its inverse_det and
#      guided_gbuffer_decoder (fp16w storage, int8 with 7-bit weights). Run (a) lost albedo and was
#      not shipped (runtime/assets/bundle/TRAINING.md, stage 7).
# The caches were made with session 8's (stage-6) bundle; the shipped bundle is stage 7 now, whose det.
# latents differ: run (a) trains on the cached latents, run (b) recomputes them from the cached frames.
# Every step resumes where it stopped.
#   DATA=/work/data CKPT=/work/ckpt4 WORK=/work bash scripts/stage7.sh
set -euo pipefail
DATA=${DATA:-/work/data}; CKPT=${CKPT:-/work/ckpt4}; WORK=${WORK:-/work}
CLIPS=${CLIPS:-2000}; GGD_STEPS=${GGD_STEPS:-6000}; E2E_STEPS=${E2E_STEPS:-3000}

[ -e "$CKPT/inverse_det.json" ] || diffren train recover --out "$CKPT"
[ -e "$WORK/bundle_cache/manifest.json" ] || cp -r runtime/assets/bundle "$WORK/bundle_cache"
# 1. data
for s in 0 1; do
  diffren synth --out "$DATA/train2" --clips "$CLIPS" --seed 2000 --kind mixed --res 128 --frames 8 --spp 32 \
    --threads 1 --shard $s/2 --no-progress &
done
wait
[ -e "$DATA/eval/clip_00000" ] || diffren synth --out "$DATA/eval" --clips 16 --seed 900000 --kind mixed --res 128 \
  --frames 8 --spp 64 --threads 1 --relit
# 2. caches
for s in 0 1; do
  diffren train guided-gbuffer-cache --data "$DATA/train2" --bundle "$WORK/bundle_cache" --cache "$WORK/ggcache" \
    --shard $s/2 --no-progress &
done
wait
diffren train guided-gbuffer-cache --data "$DATA/eval" --bundle "$WORK/bundle_cache" --cache "$WORK/ggcache_eval" --no-progress
# 3. the two runs
diffren train guided-gbuffer-decoder --cache "$WORK/ggcache" --eval-cache "$WORK/ggcache_eval" --init "$CKPT" \
  --out "$WORK/ckpt_ggd7" --steps "$GGD_STEPS" --crop 0 --batch 4 --lr 5e-4 --angle --scalar-l2 1.0 --seed 41 \
  --threads 1 --ckpt-every 250 --no-progress &
diffren train inverse-e2e --cache "$WORK/ggcache" --bundle "$WORK/bundle_cache" --ckpt "$CKPT" --out "$WORK/ckpt_e2e7" \
  --eval-cache "$WORK/ggcache_eval" --steps "$E2E_STEPS" --seed 42 --lr-unet 3e-5 --lr-decoder 2e-4 --angle \
  --scalar-l2 1.0 --threads 1 --ckpt-every 250 --no-progress &
wait
# 4. export run (b)
rm -rf "$WORK/ckpt_final9" && cp -r "$CKPT" "$WORK/ckpt_final9"
cp "$WORK"/ckpt_e2e7/{inverse_det,guided_gbuffer_decoder}.{json,safetensors} "$WORK/ckpt_final9/"
diffren export --ckpt "$WORK/ckpt_final9" --out "$WORK/bundle_v9" --storage fp16w --precision int8 \
  --calib "$DATA/train2/clip_00000" "$DATA/train2/clip_00001" "$DATA/train2/clip_00002" "$DATA/train2/clip_00003"
