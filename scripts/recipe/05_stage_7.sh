#!/usr/bin/env bash
# Recipe of the shipped bundle, step 5 of 7: stage 7 (trained 2026-12-20), on top of step 4's bundle:
#   1. the guided G-buffer cache of the synth-v2 training clips (the deployed det. path of step 4's
#      bundle; end-to-end training recomputes the det. latents from the cached frames). The shipped
#      stage-7 run saw 985 clips (two shards stopped after 40 min); step 6 caches all 2,000;
#   2. the det. inverse UNet + guided G-buffer decoder trained end to end (train/e2e_inverse.py), the
#      normals' loss the angle itself (--angle) and an MSE on roughness/metallic beside their L1
#      (--scalar-l2);
#   3. export: step 4's checkpoints with the two tuned ones.
# Ships from here: nothing directly; step 6 continues both graphs.
# Every step resumes where it stopped.
#   DATA=/work/data WORK=/work bash scripts/recipe/05_stage_7.sh           → $WORK/bundle_s7
set -euo pipefail
DATA=${DATA:-/work/data}; WORK=${WORK:-/work}; CKPT=${CKPT:-$WORK/ckpt4}; PREV=${PREV:-$WORK/bundle_s6}
E2E_STEPS=${E2E_STEPS:-4000}

[ -e "$CKPT/inverse_det.json" ] || diffren train recover --bundle "$PREV" --out "$CKPT"
[ -e "$DATA/eval/clip_00000" ] || diffren synth --out "$DATA/eval" --clips 16 --seed 900000 --kind mixed --res 128 \
  --frames 8 --spp 64 --threads 1 --relit
# 1. caches
for s in 0 1; do
  diffren train guided-gbuffer-cache --data "$DATA/train2" --bundle "$PREV" --cache "$WORK/ggcache" \
    --shard $s/2 --no-progress &
done
wait
diffren train guided-gbuffer-cache --data "$DATA/eval" --bundle "$PREV" --cache "$WORK/ggcache_eval" --no-progress
# 2. end to end
diffren train inverse-e2e --cache "$WORK/ggcache" --bundle "$PREV" --ckpt "$CKPT" --out "$WORK/ckpt_e2e7" \
  --eval-cache "$WORK/ggcache_eval" --steps "$E2E_STEPS" --seed 42 --lr-unet 3e-5 --lr-decoder 2e-4 --angle \
  --scalar-l2 1.0 --threads 1 --ckpt-every 250 --no-progress
# 3. export
rm -rf "$WORK/ckpt_final9" && cp -r "$CKPT" "$WORK/ckpt_final9"
cp "$WORK"/ckpt_e2e7/{inverse_det,guided_gbuffer_decoder}.{json,safetensors} "$WORK/ckpt_final9/"
diffren export --ckpt "$WORK/ckpt_final9" --out "$WORK/bundle_s7" --storage fp16w --precision int8 \
  --calib "$DATA/train2/clip_00000" "$DATA/train2/clip_00001" "$DATA/train2/clip_00002" "$DATA/train2/clip_00003"
