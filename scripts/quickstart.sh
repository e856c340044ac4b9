#!/usr/bin/env bash
# The main job on the small preset, end to end on a CPU: record Meta-World demonstrations, check
# the frozen world model on them, train PearlVLA against it, then evaluate the policy in
# Meta-World. The world model is the committed one (assets/small-world-model, made by
# scripts/train_world_model.sh on the 45 other MT50 tasks' video), as the paper starts from a
# post-trained UWM; TRAIN_WM=1 retrains it first (~1.5 h more). The paper's SFT starts from a
# trained VLA (OpenVLA-7B); the small preset has none, so SFT runs in two stages: 3000 steps at
# K = 0 (about three epochs; the VLA the paper starts from) and 1000 steps at K = 4 from it
# (`pearl train --init`, the paper's 2e-4; docs/training.md). Sized for a 2-core machine, under
# an hour in all with two threads; scale the SFT steps with STEPS_SCALE=2 etc.
set -euo pipefail
cd "$(dirname "$0")/.."
PEARL=${PEARL:-target/release/pearl}
OUT=${OUT:-runs/quickstart}
DATA=${DATA:-data/metaworld5}
TASKS=${TASKS:-reach-v3,push-v3,button-press-topdown-v3,drawer-open-v3,door-open-v3}
S=${STEPS_SCALE:-1}
export RAYON_NUM_THREADS=${RAYON_NUM_THREADS:-2}   # an SFT step takes 0.74x the 1-thread time (docs/results.md)
export MUJOCO_GL=${MUJOCO_GL:-egl}
[ -x "$PEARL" ] || cargo build --release -p pearl-cli
mkdir -p "$OUT"
if [ ! -f "$DATA/meta/info.json" ]; then
  .venv/bin/pearl-sim record-metaworld --tasks "$TASKS" --episodes 20 --seed 0 --image-size 64 --out "$DATA"
fi
"$PEARL" data stats "$DATA" --json > "$OUT/dataset_stats.json"
WM=${WM:-assets/small-world-model}
if [ "${TRAIN_WM:-0}" = "1" ]; then
  OUT="$OUT/world_model" DATA="$DATA" TASKS="$TASKS" bash scripts/train_world_model.sh
  WM="$OUT/world_model/wm"
fi
"$PEARL" wm-eval --world-model "$WM" --dataset "$DATA" --out "$OUT/wm_eval"
"$PEARL" train --preset small --dataset "$DATA" --steps $((3000 * S)) --batch-size 8 --lr 5e-4 --warmup 50 --mse-warmup 100 \
  --val-every 250 --ckpt-every 250 --k 0 --out "$OUT/vla" --world-model "$WM"
"$PEARL" train --preset small --dataset "$DATA" --steps $((1000 * S)) --batch-size 8 --lr 2e-4 --warmup 50 --mse-warmup 100 \
  --val-every 250 --ckpt-every 250 --k 4 --init "$OUT/vla" --out "$OUT/sft" --world-model "$WM"
"$PEARL" plot "$OUT/sft" > /dev/null
"$PEARL" eval --checkpoint "$OUT/sft" --sim metaworld --tasks "$TASKS" --episodes "${EPISODES:-10}" \
  --sim-seed 1000 --out "$OUT/eval" --port 0 --recording "$DATA"
echo "results: $OUT/eval/eval_metaworld.{json,png}; world model: $OUT/wm_eval/; curves: $OUT/sft/plots/"
