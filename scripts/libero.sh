#!/usr/bin/env bash
# LIBERO-Object on the small preset, end to end (paper Sec. 4, OFT's evaluation protocol):
#   1. scripted demonstrations of the 10 LIBERO-Object tasks (`pearl-sim record-libero`);
#   2. world-model video from LIBERO-90 scenes, disjoint from the evaluated suite, as the paper
#      post-trains its world model on LIBERO-90: the living-room basket / tray pick-and-place
#      tasks (46-62), every episode kept (`--keep-failures`), seeded action noise;
#   3. the small VAE + world model on both (scripts/train_world_model.sh);
#   4. SFT at K = 4 and the K = 0 control, same recipe and seed;
#   5. `pearl eval --sim libero`: the suite's fixed init states, 10 wait steps, 280 max steps,
#      whole chunk executed; TRIALS per task.
# Every stage is skipped when its output exists, so a stopped run resumes where it stopped.
# The step counts below are the ones docs/results.md reports; STEPS_SCALE scales them.
set -euo pipefail
cd "$(dirname "$0")/.."
PEARL=${PEARL:-target/release/pearl}
SIM=${SIM:-.venv/bin/pearl-sim}
OUT=${OUT:-runs/libero}
DATA=${DATA:-data/libero_object}
WM_DATA=${WM_DATA:-data/libero90_video}
EPISODES=${EPISODES:-20}
WM_TASKS=${WM_TASKS:-46-62}
WM_EPISODES=${WM_EPISODES:-3}
TRIALS=${TRIALS:-5}
S=${STEPS_SCALE:-1}
export RAYON_NUM_THREADS=${RAYON_NUM_THREADS:-2}
export MUJOCO_GL=${MUJOCO_GL:-egl}
[ -x "$PEARL" ] || cargo build --release -p pearl-cli
mkdir -p "$OUT"

if [ ! -f "$DATA/record_report.json" ]; then  # written after the merge: the dataset is complete
  "$SIM" record-libero --suite libero_object --tasks 0-9 --episodes "$EPISODES" --seed 0 --image-size 64 \
    --out "$DATA" --resume
fi
if [ ! -f "$WM_DATA/record_report.json" ]; then
  "$SIM" record-libero --suite libero_90 --tasks "$WM_TASKS" --episodes "$WM_EPISODES" --seed 1 --image-size 64 \
    --max-steps 200 --action-noise 0.05 --keep-failures --out "$WM_DATA" --resume
fi
if [ ! -f "$OUT/world_model/wm_eval/wm_eval.json" ]; then  # the world model's last step
  PEARL="$PEARL" OUT="$OUT/world_model" DATA="$DATA" WM_DATA="$WM_DATA" STEPS_SCALE="$S" \
    bash scripts/train_world_model.sh
fi
WM="$OUT/world_model/wm"
source scripts/stage.sh
SFT_N=$((${SFT_STEPS:-4000} * S))
for K in 4 0; do
  RUN="$OUT/sft_k$K"
  train_stage "$RUN" "$SFT_N" "$PEARL" train --preset small --dataset "$DATA" --steps $((SFT_N)) --batch-size 8 \
    --lr 5e-4 --warmup 50 --mse-warmup 100 --val-every 100 --ckpt-every 100 --k $((K)) --seed 0 --out "$RUN" \
    --world-model "$WM"
  "$PEARL" plot "$RUN" > /dev/null
  if [ ! -f "$RUN/eval/eval_libero.json" ]; then
    "$PEARL" eval --checkpoint "$RUN" --sim libero --suite libero_object --tasks 0,1,2,3,4,5,6,7,8,9 \
      --episodes $((TRIALS)) --out "$RUN/eval" --port 0 --video-dir "$RUN/eval/videos"
  fi
done
echo "results: $OUT/sft_k{4,0}/eval/; world model: $OUT/world_model/wm_eval/"
