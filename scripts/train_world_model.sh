#!/usr/bin/env bash
# The small preset's frozen world model, the way the paper gets its UWM (Sec. 4.1): action-free
# video of tasks disjoint from the policy's (the 45 other MT50 tasks, scripted experts with seeded
# action noise) plus the policy tasks' demonstrations; the small VAE first, then the
# video-only DiT over it; then `pearl wm-eval` on the policy tasks' held-out episodes.
# This is the command that made assets/small-world-model (copy OUT/wm/checkpoint/{config.json,
# world_model.safetensors} there). ~1.5 h on a 2-core machine; STEPS_SCALE scales the steps.
# --augment: the asset was trained on OFT's augmentation, the small preset's default then.
set -euo pipefail
cd "$(dirname "$0")/.."
PEARL=${PEARL:-target/release/pearl}
OUT=${OUT:-runs/world_model}
DATA=${DATA:-data/metaworld5}
WM_DATA=${WM_DATA:-data/mt45}
TASKS=${TASKS:-reach-v3,push-v3,button-press-topdown-v3,drawer-open-v3,door-open-v3}
S=${STEPS_SCALE:-1}
export RAYON_NUM_THREADS=${RAYON_NUM_THREADS:-1}
export MUJOCO_GL=${MUJOCO_GL:-egl}
[ -x "$PEARL" ] || cargo build --release -p pearl-cli
mkdir -p "$OUT"
if [ ! -f "$DATA/meta/info.json" ]; then
  .venv/bin/pearl-sim record-metaworld --tasks "$TASKS" --episodes 20 --seed 0 --image-size 64 --out "$DATA"
fi
if [ ! -f "$WM_DATA/meta/info.json" ]; then
  OTHER=$(.venv/bin/python -c "
import metaworld
policy = set('$TASKS'.split(','))
print(','.join(sorted(set(metaworld.MT50(seed=0).train_classes) - policy)))")
  .venv/bin/pearl-sim record-metaworld --tasks "$OTHER" --episodes 8 --seed 0 --image-size 64 \
    --action-noise 0.1 --max-attempts-factor 3 --out "$WM_DATA"
fi
# A stopped run resumes: finished stages are skipped, an interrupted one continues (scripts/stage.sh).
source scripts/stage.sh
VAE_N=$((${VAE_STEPS:-700} * S))
WM_N=$((${WM_STEPS:-4000} * S))
train_stage "$OUT/vae" "$VAE_N" "$PEARL" train-vae --preset small --dataset "$DATA" --dataset "$WM_DATA" \
  --steps $((VAE_N)) --batch-size 8 --lr 1e-3 --warmup 50 --val-every 100 --ckpt-every 100 --augment --out "$OUT/vae"
train_stage "$OUT/wm" "$WM_N" "$PEARL" train-wm --preset small --dataset "$DATA" --dataset "$WM_DATA" \
  --steps $((WM_N)) --batch-size 8 --lr 1e-3 --warmup 50 --val-every 100 --ckpt-every 100 --augment --out "$OUT/wm" \
  --vae "$OUT/vae"
"$PEARL" wm-eval --world-model "$OUT/wm" --dataset "$DATA" --out "$OUT/wm_eval"
