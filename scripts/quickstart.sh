#!/usr/bin/env bash
# The main job on the small preset, end to end on a CPU: record Meta-World demonstrations,
# train the VAE, the world model and PearlVLA, then evaluate the policy in Meta-World.
# Step counts are sized for a 2-core machine (~40 min); scale them with STEPS_SCALE=2 etc.
set -euo pipefail
cd "$(dirname "$0")/.."
PEARL=${PEARL:-target/release/pearl}
OUT=${OUT:-runs/quickstart}
DATA=${DATA:-data/metaworld5}
TASKS=${TASKS:-reach-v3,push-v3,button-press-topdown-v3,drawer-open-v3,door-open-v3}
S=${STEPS_SCALE:-1}
export RAYON_NUM_THREADS=${RAYON_NUM_THREADS:-1}   # candle's 2-thread training is no faster here
export MUJOCO_GL=${MUJOCO_GL:-egl}
[ -x "$PEARL" ] || cargo build --release -p pearl-cli
mkdir -p "$OUT"
if [ ! -f "$DATA/meta/info.json" ]; then
  .venv/bin/pearl-sim record-metaworld --tasks "$TASKS" --episodes 20 --seed 0 --image-size 64 --out "$DATA"
fi
"$PEARL" data stats "$DATA" --json > "$OUT/dataset_stats.json"
"$PEARL" train-vae --preset small --dataset "$DATA" --steps $((100 * S)) --batch-size 8 --lr 1e-3 --warmup 10 \
  --val-every 50 --ckpt-every 50 --out "$OUT/vae"
"$PEARL" train-wm --preset small --dataset "$DATA" --steps $((300 * S)) --batch-size 8 --lr 1e-3 --warmup 20 \
  --val-every 50 --ckpt-every 100 --out "$OUT/wm" --vae "$OUT/vae"
"$PEARL" train --preset small --dataset "$DATA" --steps $((1000 * S)) --batch-size 8 --lr 5e-4 --warmup 50 --mse-warmup 100 \
  --val-every 100 --ckpt-every 200 --out "$OUT/sft" --world-model "$OUT/wm"
"$PEARL" plot "$OUT/sft" > /dev/null
"$PEARL" eval --checkpoint "$OUT/sft" --sim metaworld --tasks "$TASKS" --episodes "${EPISODES:-5}" \
  --sim-seed 1000 --out "$OUT/eval" --port 0
echo "results: $OUT/eval/eval_metaworld.{json,png}; curves: $OUT/{vae,wm,sft}/plots/"
