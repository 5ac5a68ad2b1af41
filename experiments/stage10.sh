#!/usr/bin/env bash
# Stage 10 (2026-12-20), measured and not shipped: the shipped stage-9 det. chain continued on fresh clips
# (seed 4000: clip seeds are SeedSequence([S, k]) draws, so no clip repeats a stage-9 one), as many as
# ~35 minutes of both cores allow:
#   1. synth-v2 clips, seed 4000 (two --shard processes; stopped by hand, the count is in TRAINING.md);
#      the held-out (seed 900000) and tuning (seed 700000) splits as in stages 8–9;
#   2. their guided G-buffer caches, made with the shipped bundle (E2E uses only the cached frames,
#      targets and coverage);
#   3. F, G side by side, one core each, from the shipped stage-9 checkpoints (`diffren train recover`):
#      F the stage-9 recipe (UNet lr 4e-5), G with UNet lr 1e-4; both mirror their windows (--augment);
#   4. both scored on the tuning and held-out splits (experiments/fit_gap.py, torch chain), the chosen one
#      (WINNER=F|G) exported and evaluated as deployed.
# Every step resumes where it stopped.
# The measured run stopped step 1 at 687 clips (clip_00000 … clip_00688 but 00685 and 00687: the two shards'
# clips in flight when they were stopped) and ran step 3 with STEPS=3600:
#   DATA=/work/data CKPT=/work/ckpt_s9 WORK=/work CLIPS=2000 WINNER=F STEPS=3600 bash experiments/stage10.sh
set -euo pipefail
DATA=${DATA:-/work/data}; CKPT=${CKPT:-/work/ckpt_s9}; WORK=${WORK:-/work}; WINNER=${WINNER:-F}
CLIPS=${CLIPS:-2000}; STEPS=${STEPS:-3600}
[ -e "$CKPT/inverse_det.json" ] || diffren train recover --out "$CKPT"
# 1.
for s in 0 1; do
  diffren synth --out "$DATA/train3" --clips "$CLIPS" --seed 4000 --kind mixed --res 128 --frames 8 --spp 32 \
    --threads 1 --shard $s/2 --no-progress &
done
wait
[ -e "$DATA/eval/clip_00015.relit" ] || diffren synth --out "$DATA/eval" --clips 16 --seed 900000 --kind mixed \
  --res 128 --frames 8 --spp 64 --threads 1 --relit
[ -e "$DATA/tune/clip_00023" ] || diffren synth --out "$DATA/tune" --clips 24 --seed 700000 --kind mixed --spp 32
# 2.
for s in 0 1; do
  diffren train guided-gbuffer-cache --data "$DATA/train3" --bundle runtime/assets/bundle --cache "$WORK/ggcache3" \
    --shard $s/2 --no-progress &
done
wait
for split in eval tune; do
  diffren train guided-gbuffer-cache --data "$DATA/$split" --bundle runtime/assets/bundle \
    --cache "$WORK/ggcache_$split" --no-progress
done
# 3.
E2E="diffren train inverse-e2e --cache $WORK/ggcache3 --bundle runtime/assets/bundle --eval-cache $WORK/ggcache_tune
  --angle --threads 1 --ckpt-every 250 --no-progress --ckpt $CKPT --steps $STEPS --lr-decoder 2e-4 --lr-pixel 5e-4
  --pixel-cond --scalar-l2 1.0 --augment"
$E2E --out "$WORK/ckpt_F" --seed 50 --lr-unet 4e-5 &
$E2E --out "$WORK/ckpt_G" --seed 51 --lr-unet 1e-4 &
wait
# 4.
python experiments/fit_gap.py --ckpt "$CKPT" --ckpt "$WORK/ckpt_F" --ckpt "$WORK/ckpt_G" --joint-ckpt "$CKPT" \
  --train-cache "$WORK/ggcache3" --train-clips 0:640:40 --cache "held-out=$WORK/ggcache_eval" --cache "tuning=$WORK/ggcache_tune" --bundle runtime/assets/bundle \
  --out results/stage11/fit_gap.md
rm -rf "$WORK/ckpt_s10" && cp -r "$CKPT" "$WORK/ckpt_s10"
cp "$WORK/ckpt_$WINNER"/{inverse_det,guided_gbuffer_decoder}.{json,safetensors} "$WORK/ckpt_s10/"
diffren export --ckpt "$WORK/ckpt_s10" --out "$WORK/bundle_s10" --storage fp16w --precision int8 \
  --calib "$DATA/train3/clip_00000" "$DATA/train3/clip_00001" "$DATA/train3/clip_00002" "$DATA/train3/clip_00003"
diffren eval "$DATA/eval" --out "$WORK/eval_s10" --max-clips 8 --bundle "$WORK/bundle_s10"
