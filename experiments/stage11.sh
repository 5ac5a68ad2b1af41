#!/usr/bin/env bash
# Stage 11 (2026-12-20): the material head (runtime/models/materials.py, train/material_head.py) on the shipped
# stage-9 networks — measured, not shipped. The head learns to correct the networks' estimate on clips they were
# not trained on, so its training clips are fresh ones: seed 4000 (stage 10's, 687 clips) and seed 5000
# (207 were cached; the count is in TRAINING.md). Stage 9 trained on seed 2000.
#   1. the clips (two seeds) and the held-out (seed 900000) / tuning (seed 700000) splits, as in stage 10;
#   2. their material caches, made with the shipped bundle (the det. pass as deployed, no refinement);
#   3. head C (3,000 steps, batch 2 clips x 8 frames, one core, per-level pooling over frames, albedo too,
#      per-clip RMSE loss), scored against the estimate on the held-out, tuning and training splits
#      (results/stage12/material_head.md). It did not beat the estimate; no bundle was exported.
# Every step resumes where it stopped.
#   DATA=/work/data WORK=/work bash experiments/stage11.sh
set -euo pipefail
DATA=${DATA:-/work/data}; WORK=${WORK:-/work}; CLIPS3=${CLIPS3:-687}
CLIPS4=${CLIPS4:-207}; STEPS=${STEPS:-3000}
# 1.
diffren synth --out "$DATA/train3" --clips "$CLIPS3" --seed 4000 --kind mixed --res 128 --frames 8 --spp 32 \
  --threads 1 --no-progress
diffren synth --out "$DATA/train4" --clips "$CLIPS4" --seed 5000 --kind mixed --res 128 --frames 8 --spp 32 \
  --threads 1 --no-progress
[ -e "$DATA/eval/clip_00015.relit" ] || diffren synth --out "$DATA/eval" --clips 16 --seed 900000 --kind mixed \
  --res 128 --frames 8 --spp 64 --threads 1 --relit
[ -e "$DATA/tune/clip_00023" ] || diffren synth --out "$DATA/tune" --clips 24 --seed 700000 --kind mixed --spp 32
# 2.
for split in train3 train4 tune eval; do
  diffren train material-cache --data "$DATA/$split" --bundle runtime/assets/bundle --cache "$WORK/mcache_$split" \
    --no-progress
done
# 3.
diffren train material-head --cache "$WORK/mcache_train3,$WORK/mcache_train4" --eval-cache "$WORK/mcache_tune" \
  --out "$WORK/mh_C" --steps "$STEPS" --threads 1 --no-progress
python experiments/material_head_check.py --ckpt C="$WORK/mh_C" --cache held-out="$WORK/mcache_eval" \
  --cache tuning="$WORK/mcache_tune" --cache "training (every 23rd)=$WORK/mcache_train3::23" \
  --out results/stage12/material_head.md
