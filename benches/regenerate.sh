#!/usr/bin/env bash
# Regenerates docs/bench_torch_small.md (policy query) and docs/bench_torch_train_small.md (SFT
# step): Pearl with its fused CPU kernels, Pearl with them off (PEARL_FUSED=0), and the PyTorch
# eager stand-in with the same shapes, interleaved A B C A B C, 1 thread each. Run it on an
# otherwise idle machine. The PyTorch side lives in its own venv (.venv-bench, PyPI's torch
# wheel, ~5 GB installed), made here on first use.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=.venv-bench/bin/python
if [ ! -x "$PY" ]; then
  python3 -m venv .venv-bench && echo '*' > .venv-bench/.gitignore
  .venv-bench/bin/pip install -q torch numpy
fi
[ -x "${PEARL:-target/release/pearl}" ] || cargo build --release -p pearl-cli
ROUNDS=${ROUNDS:-3}
ITERS=${ITERS:-10}
TRAIN_ITERS=${TRAIN_ITERS:-3}
torch=$("$PY" -c 'import torch; print(torch.__version__)')
day=$(date -u +%F)
{
  echo "# Policy query: candle vs PyTorch eager (small preset shapes)"
  echo
  echo "\`bash benches/regenerate.sh\` (\`benches/torch_policy/run.py --composite --rounds $ROUNDS --iters $ITERS\`;"
  echo "PyTorch $torch CPU, 1 thread each, interleaved, $day). Random weights, H = 8; \"PEARL_FUSED=0\" is"
  echo "Pearl with its fused CPU kernels off (the composite candle expressions)."
  echo
  "$PY" benches/torch_policy/run.py --composite --rounds "$ROUNDS" --iters "$ITERS"
} > docs/bench_torch_small.md
{
  echo "# SFT training step: candle vs PyTorch eager (small preset shapes)"
  echo
  echo "\`bash benches/regenerate.sh\` (\`benches/torch_policy/run.py --train --composite --rounds $ROUNDS --iters $TRAIN_ITERS\`;"
  echo "PyTorch $torch CPU, 1 thread each, interleaved, $day). Both sides: K = 4 rounds of 10 DDIM steps with"
  echo "gradients through the frozen world model, LoRA rank 16 on the backbone, \`25 * MSE\` on the action"
  echo "chunk, backward, clip 1.0, AdamW (Pearl's fused AdamW vs \`torch.optim.AdamW\`). The teacher"
  echo "condition and the DCT / alignment terms are left out on both sides."
  echo
  "$PY" benches/torch_policy/run.py --train --composite --rounds "$ROUNDS" --iters "$TRAIN_ITERS"
} > docs/bench_torch_train_small.md
cat docs/bench_torch_small.md docs/bench_torch_train_small.md
