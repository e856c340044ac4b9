#!/usr/bin/env bash
# Regenerates docs/bench_torch_small.md (policy query), docs/bench_torch_train_small.md (SFT
# step) and, where `perf` is installed, docs/bench_profile_small.md (top functions by CPU time):
# Pearl with its fused CPU kernels, Pearl with them off (PEARL_FUSED=0), and the PyTorch
# eager stand-in with the same shapes, interleaved A B C A B C, 1 thread each. Run it on an
# otherwise idle machine. `BASELINE=<ops>` adds Pearl with `PEARL_FUSED=<ops>` (e.g. every op
# but the one a change adds) to the same interleaving. The PyTorch side lives in its own venv
# (.venv-bench, PyPI's torch wheel, ~5 GB installed), made here on first use.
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
base=(${BASELINE:+--baseline "$BASELINE"})
torch=$("$PY" -c 'import torch; print(torch.__version__)')
day=$(date -u +%F)
{
  echo "# Policy query: candle vs PyTorch eager (small preset shapes)"
  echo
  echo "\`bash benches/regenerate.sh\` (\`benches/torch_policy/run.py --composite ${base[*]} --rounds $ROUNDS --iters $ITERS\`;"
  echo "PyTorch $torch CPU, 1 thread each, interleaved, $day). Random weights, H = 8; \"PEARL_FUSED=0\" is"
  echo "Pearl with its fused CPU kernels off (the composite candle expressions)."
  echo
  "$PY" benches/torch_policy/run.py --composite "${base[@]}" --rounds "$ROUNDS" --iters "$ITERS"
} > docs/bench_torch_small.md
{
  echo "# SFT training step: candle vs PyTorch eager (small preset shapes)"
  echo
  echo "\`bash benches/regenerate.sh\` (\`benches/torch_policy/run.py --train --composite ${base[*]} --rounds $ROUNDS --iters $TRAIN_ITERS\`;"
  echo "PyTorch $torch CPU, 1 thread each, interleaved, $day). Both sides: K = 4 rounds of 10 DDIM steps with"
  echo "gradients through the frozen world model, LoRA rank 16 on the backbone, \`25 * MSE\` on the action"
  echo "chunk, backward, clip 1.0, AdamW (Pearl's fused AdamW vs \`torch.optim.AdamW\`). The teacher"
  echo "condition and the DCT / alignment terms are left out on both sides."
  echo
  "$PY" benches/torch_policy/run.py --train --composite "${base[@]}" --rounds "$ROUNDS" --iters "$TRAIN_ITERS"
} > docs/bench_torch_train_small.md
# Where the time goes: `perf record` of one query setting and the SFT step, top functions by
# self time (CPU samples, model set-up included).
if command -v perf > /dev/null; then
  PEARL_BIN=${PEARL:-target/release/pearl}
  tmp=$(mktemp -d)
  profile() {
    RAYON_NUM_THREADS=1 perf record -q -F 499 -o "$tmp/perf.data" "$PEARL_BIN" bench "$@" > /dev/null 2>&1
    echo '```'
    # (`|| true`: head closing the pipe early is not a failure under pipefail.)
    perf report -i "$tmp/perf.data" --no-children --sort symbol --stdio 2>/dev/null \
      | grep -E '^ +[0-9.]+%' | sed -E 's/[ -]+$//; s/ {2,}/  /g' | head -n 15 || true
    echo '```'
  }
  {
    echo "# Profile: top functions by self time (small preset, 1 thread)"
    echo
    echo "\`bash benches/regenerate.sh\` (\`perf record\`, $day). \`[k]\` is the kernel (page clearing"
    echo "is page faults on fresh memory: model set-up, as \`perf stat\` counts as many for 2 timed"
    echo "steps as for 6); \`gemm_*\` the matrix products."
    echo
    echo "## Query, K = 4, batch 1 (\`pearl bench --k 4 --batch 1 --iters 30\`)"
    echo
    profile --k 4 --horizon 8 --batch 1 --iters 30
    echo
    echo "## SFT step, K = 4, batch 8 (\`pearl bench --k 4 --batch 8 --train --iters 5\`)"
    echo
    profile --k 4 --horizon 8 --batch 8 --train --iters 5
  } > docs/bench_profile_small.md
  rm -rf "$tmp"
fi
cat docs/bench_torch_small.md docs/bench_torch_train_small.md
