#!/usr/bin/env bash
# Recipe of the shipped bundle, step 3 of 7: stage 4, the guided decoders (trained 2026-12-16).
# Step 2's graphs are unchanged (re-exported bit for bit from `diffren train recover`); the new graphs
# are trained on the *deployed* paths' own latents:
#   * guided_decoder (forward): the forward UNet's Euler×4 latents (and Euler×15 for every 3rd clip)
#     of 600 synth-v2 clips, with the radiance hints of the exposure-normalised env map;
#   * guided_gbuffer_decoder (inverse): the det. model's latents, the joint decoder's output and the
#     exposure-normalised frames of the same clips.
# Ships from here: guided_decoder (then fine-tuned by step 4). guided_gbuffer_decoder is continued by steps 5–6.
# Every step resumes where it stopped.
#   DATA=/work/data WORK=/work bash scripts/recipe/03_stage_4.sh           → $WORK/bundle_s4
set -euo pipefail
DATA=${DATA:-/work/data}; WORK=${WORK:-/work}; CKPT=${CKPT:-$WORK/ckpt_final4}; PREV=${PREV:-$WORK/bundle_s3}
GD_STEPS=${GD_STEPS:-6000}; GGD_STEPS=${GGD_STEPS:-5000}

# 1. data: 600 synth-v2 training clips (seed 2000) and the held-out split (seed 900000, relit twins)
diffren synth --out "$DATA/train2" --clips 600 --seed 2000 --kind mixed --res 128 --frames 8 --spp 32 --threads 1
diffren synth --out "$DATA/eval" --clips 16 --seed 900000 --kind mixed --res 128 --frames 8 --spp 64 --threads 1 --relit
# 2. step 2's checkpoints, and a copy of its bundle that records the exposure references: the env
#    maps' median exposure_scale over the training clips (0.46 → 0.5) and the frames' median
#    frame_exposure_scale (0.135 → 0.15); runtime/shading/hints.py defines both statistics
[ -e "$CKPT/vae.json" ] || diffren train recover --bundle "$PREV" --out "$CKPT"
rm -rf "$WORK/bundle_cache" && cp -r "$PREV" "$WORK/bundle_cache"
python - "$WORK/bundle_cache/manifest.json" <<'PY'
import json, sys
m = json.load(open(sys.argv[1])); m["exposure_reference"] = 0.5; m["rgb_exposure_reference"] = 0.15
json.dump(m, open(sys.argv[1], "w"), indent=1)
PY
# 3. caches of the deployed paths (forward: Euler×4 + Euler×15 every 3rd clip; inverse: det.).
#    The shipped decoder's forward cache held 447 of the 600 clips when it was stopped.
diffren train guided-cache --data "$DATA/train2" --bundle "$WORK/bundle_cache" --cache "$WORK/gcache"
diffren train guided-cache --data "$DATA/eval" --bundle "$WORK/bundle_cache" --cache "$WORK/gcache_eval" --extra-every 1 --seed 7
diffren train guided-gbuffer-cache --data "$DATA/train2" --bundle "$WORK/bundle_cache" --cache "$WORK/ggcache"
diffren train guided-gbuffer-cache --data "$DATA/eval" --bundle "$WORK/bundle_cache" --cache "$WORK/ggcache_eval"
# 4. the two decoders (one core each)
diffren train guided-decoder --cache "$WORK/gcache" --eval-cache "$WORK/gcache_eval" --out "$WORK/ckpt_gd" \
  --steps "$GD_STEPS" --threads 1 --seed 21 --ckpt-every 250 &
diffren train guided-gbuffer-decoder --cache "$WORK/ggcache" --eval-cache "$WORK/ggcache_eval" --out "$WORK/ckpt_ggd" \
  --steps "$GGD_STEPS" --threads 1 --seed 22 --ckpt-every 250 &
wait
cp "$WORK"/ckpt_gd/guided_decoder.{json,safetensors} "$WORK"/ckpt_ggd/guided_gbuffer_decoder.{json,safetensors} "$CKPT/"
# 5. export (fp16w storage, int8 variants with 7-bit weights calibrated on four training clips)
diffren export --ckpt "$CKPT" --out "$WORK/bundle_s4" --storage fp16w --precision int8 \
  --calib "$DATA/train2/clip_00000" "$DATA/train2/clip_00001" "$DATA/train2/clip_00002" "$DATA/train2/clip_00003"
