#!/usr/bin/env bash
# Recipe of the shipped bundle, step 8 of 8: the forward guided decoder on v3 scenes
# (runtime/assets/bundle/TRAINING.md, "guided_decoder on v3 scenes"), fine-tuned
# on the v3 generator's scenes (backdrops, open sky, interiors, table tops, close-ups) beside the earlier
# generator's, on one core, then interpolated with the decoder it started from (WiSE-FT, α = 0.75): the fine-tune
# alone relit the photographs' pan with 3.07 % frame-to-frame change (bound 3 %); α trades it
# (python experiments/wise_ft_sweep.py, results/forward_wise_ft.md).
#   1. the decoder it starts from (step 7's bundle's, stage 6's weights) recovered from its graph (train/recover.py);
#   2. guided caches (the deployed forward path's latents, the radiance hints at the quality tiers' settings, the
#      path-traced targets): 600 v3 training clips (the inverse campaign's, dataset seed 3000) and the 96 clips
#      of the earlier generator (seed 2000, entered three times) side by side, and the v3 tuning split for the trainer's report;
#   3. 3,000 steps from the recovered weights (learning rate 2e-4, seed 41; 6–15 min on one core);
#   4. the fine-tune interpolated with the recovered decoder at α = 0.75 (train/wise_ft.py);
#   5. the decoder added to a copy of that bundle.
#   DATA=/work/data WORK=/work bash scripts/recipe/08_forward_decoder_v3.sh     → $BUNDLE (default $WORK/bundle)
set -euo pipefail
DATA=${DATA:-/work/data}; WORK=${WORK:-/work}; BUNDLE=${BUNDLE:-$WORK/bundle}
F=$WORK/fwd
[ -z "${PREV:-}" ] && [ -d "$WORK/bundle_s7" ] && PREV=$WORK/bundle_s7  # step 7's bundle
if [ -z "${PREV:-}" ]; then  # else the bundle as it was before this decoder shipped (its decoder is the base)
  PREV=$WORK/bundle_before_v3_decoder; rm -rf "$PREV"; mkdir -p "$PREV"
  git archive a252d77 runtime/assets/bundle | tar -x -C "$PREV" --strip-components=3
fi
# 1.
diffren train recover --bundle "$PREV" --out "$F/ckpt0" --only guided_decoder
# 2. (v3_train_s16: the clips scripts/recipe/07_inverse_campaign.sh's campaign renders; v3_tune: its step 1)
C="diffren train guided-cache --bundle $PREV --hint-qualities 12x24,48x24 --threads 1 --no-progress"
$C --data "$DATA/v3_train_s16" --cache "$F/gc_v3" --max-clips 600
$C --data "$DATA/train_v2" --cache "$F/gc_v2"
$C --data "$DATA/v3_tune" --cache "$F/gce_v3tune"
mkdir -p "$F/gc_mix" && cp "$F/gc_v3/cache.json" "$F/gc_mix/"
for f in "$F"/gc_v3/clip_*.npz; do ln -sf "$f" "$F/gc_mix/$(basename "$f")"; done
for r in a b c; do  # the earlier generator's clips entered three times: a third of the windows
  for f in "$F"/gc_v2/clip_*.npz; do b=$(basename "$f"); ln -sf "$f" "$F/gc_mix/clip_v2${r}_${b#clip_}"; done
done
# 3.
diffren train guided-decoder --cache "$F/gc_mix" --eval-cache "$F/gce_v3tune" --init "$F/ckpt0" --out "$F/ckpt_gd" \
  --steps 3000 --lr 2e-4 --threads 1 --ckpt-every 500 --seed 41 --no-progress
# 4.
diffren train wise-ft --base "$F/ckpt0" --tuned "$F/ckpt_gd" --name guided_decoder --alpha 0.75 --out "$F/ckpt_wise"
# 5.
python -m diffren.export.add_graph --bundle "$PREV" --ckpt "$F/ckpt_wise" --graph guided_decoder --out "$BUNDLE"
