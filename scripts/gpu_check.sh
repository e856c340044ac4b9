#!/usr/bin/env bash
# The GPU checks, in one run of about 9 minutes on a machine with one H100/H200 and no network:
#   1. nvidia-smi;
#   2. the CUDA correctness tests (crates/pearl-cli/tests/cuda.rs: CUDA = CPU in f32 within 1e-4,
#      one SFT step's loss and gradients, checkpoints CUDA <-> CPU, bf16 CUDA vs bf16 CPU);
#   3. `pearl bench --preset openvla-7b --device cuda --precision bf16 --random-init` over
#      K in {0,1,2,4}, H in {8,20}, batch {1,8} (target: K=4 H=8 batch 1 <= 80 ms on an H100);
#   4. a paper-preset bf16 SFT step (`pearl bench --train`) at K=4 H=8 batch 8, with the GPU's
#      memory sampled while it runs (target: fits an 80 GB card at batch >= 8).
# Everything lands in $OUT (default ./gpu-out): at most 8 files, summary.txt first to read.
#
# Binaries: gpu-bundle/ as scripts/gpu_prepare.sh leaves it (stripped, xz-compressed), or, if
# that is absent and cargo is on PATH, a build here (`cargo build --release --features cuda`).
# Env: PEARL_GPU_BUNDLE (default gpu-bundle), PEARL_BENCH_ITERS (default 5),
#      PEARL_T_TESTS / PEARL_T_BENCH / PEARL_T_TRAIN (timeouts in s, default 150 / 240 / 150).
set -uo pipefail
cd "$(dirname "$0")/.."
OUT="${OUT:-$PWD/gpu-out}"
mkdir -p "$OUT"
BUNDLE="${PEARL_GPU_BUNDLE:-gpu-bundle}"
ITERS="${PEARL_BENCH_ITERS:-5}"
T_TESTS="${PEARL_T_TESTS:-150}"
T_BENCH="${PEARL_T_BENCH:-240}"
T_TRAIN="${PEARL_T_TRAIN:-150}"
SUMMARY="$OUT/summary.txt"
: >"$SUMMARY"
note() { echo "gpu_check: $*" | tee -a "$SUMMARY"; }
T0=$(date +%s)

# 1. The GPU.
{ nvidia-smi; echo; nvidia-smi --query-gpu=name,compute_cap,memory.total,driver_version --format=csv; } \
  >"$OUT/nvidia-smi.txt" 2>&1 || note "nvidia-smi failed (see nvidia-smi.txt)"
GPU="$(nvidia-smi --query-gpu=name,compute_cap,memory.total --format=csv,noheader 2>/dev/null | head -1)"
note "GPU: ${GPU:-none found}"

# 2. The binaries.
BIN="$(mktemp -d)"
if [ -f "$BUNDLE/pearl.xz" ] && [ -f "$BUNDLE/cuda-tests.xz" ]; then
  for f in pearl cuda-tests; do
    if command -v xz >/dev/null; then
      xz -dc "$BUNDLE/$f.xz" >"$BIN/$f"
    else
      python3 -c 'import lzma,sys; sys.stdout.buffer.write(lzma.open(sys.argv[1]).read())' "$BUNDLE/$f.xz" >"$BIN/$f"
    fi
    chmod +x "$BIN/$f"
  done
  note "binaries from $BUNDLE/ ($(head -1 "$BUNDLE/MANIFEST.txt" 2>/dev/null))"
elif command -v cargo >/dev/null; then
  cap="$(nvidia-smi --query-gpu=compute_cap --format=csv,noheader 2>/dev/null | head -1 | tr -d .)"
  export CUDA_COMPUTE_CAP="${CUDA_COMPUTE_CAP:-${cap:-90}}"
  [ -f scripts/cuda_env.sh ] && [ -d .venv-cuda ] && source scripts/cuda_env.sh
  export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-target-cuda}"
  note "no $BUNDLE/: building with cargo (sm_$CUDA_COMPUTE_CAP)"
  cargo build --release --features cuda -p pearl-cli >"$OUT/build.log" 2>&1 || { note "FAIL: build (build.log)"; exit 1; }
  t="$(cargo test --release --features cuda -p pearl-cli --test cuda --no-run --message-format=json 2>>"$OUT/build.log" \
    | python3 -c 'import json,sys
for l in sys.stdin:
    m = json.loads(l)
    if m.get("reason") == "compiler-artifact" and m.get("executable") and m["target"]["name"] == "cuda":
        print(m["executable"])' | tail -1)"
  cp "$CARGO_TARGET_DIR/release/pearl" "$BIN/pearl" && cp "$t" "$BIN/cuda-tests" || { note "FAIL: test build"; exit 1; }
else
  note "FAIL: neither $BUNDLE/ (scripts/gpu_prepare.sh) nor cargo is here"
  exit 1
fi

# The CUDA 13 libraries the binaries link (cuBLAS, cuBLASLt, cuRAND, NVRTC, the runtime) and
# the driver's libcuda.so.1: found where they are (system CUDA, NVIDIA's wheels of the Python
# environment, the driver's folder) unless the loader already finds them.
missing() { ldd "$BIN/pearl" 2>/dev/null | awk '/not found/ {print $1}'; }
if [ -n "$(missing)" ]; then
  dirs=""
  for d in /usr/local/cuda/lib64 /usr/local/cuda/targets/x86_64-linux/lib /usr/local/nvidia/lib64 /usr/local/nvidia/lib \
    $(python3 -c 'import nvidia, os; [print(os.path.join(p, q, "lib")) for p in nvidia.__path__ for q in os.listdir(p)]' 2>/dev/null); do
    [ -d "$d" ] && dirs="$dirs:$d"
  done
  export LD_LIBRARY_PATH="${dirs#:}${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
  names="$(missing | sed 's/.*/-name &/' | paste -sd' ' | sed 's/ -name/ -o -name/g')"
  if [ -n "$names" ]; then
    # One search of the whole file system for what is still missing (link stubs excluded).
    # shellcheck disable=SC2086
    for d in $(timeout 90 find / -xdev \( $names \) -not -path '*/stubs/*' 2>/dev/null | xargs -r -n1 dirname | sort -u); do
      export LD_LIBRARY_PATH="$d${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
    done
  fi
fi
# Non-CUDA libraries (fontconfig, freetype, ...) the image lacks: the bundle's copies.
if [ -n "$(missing)" ] && [ -d "$BUNDLE/lib" ]; then
  export LD_LIBRARY_PATH="${LD_LIBRARY_PATH:-}:$(cd "$BUNDLE/lib" && pwd)"
fi
{ echo "LD_LIBRARY_PATH=${LD_LIBRARY_PATH:-}"; ldd "$BIN/pearl"; } >"$OUT/env.txt" 2>&1
if [ -n "$(missing)" ]; then
  note "FAIL: libraries not found: $(missing | tr '\n' ' ') (env.txt)"
  exit 1
fi

# 3. Correctness (each test prints its measured differences).
timeout "$T_TESTS" "$BIN/cuda-tests" --test-threads=1 --nocapture >"$OUT/cuda-tests.log" 2>&1
rc=$?
note "cuda tests: rc=$rc ($(grep -E '^test result' "$OUT/cuda-tests.log" | tail -1)) [$(($(date +%s) - T0)) s]"
if grep -q '^test .*skipped: no CUDA device' "$OUT/cuda-tests.log"; then
  note "cuda tests: SKIPPED, no CUDA device was found (they pass without running)"
fi
grep -E 'vs CPU|->|skipped|panicked' "$OUT/cuda-tests.log" | sed 's/^/  /' | tee -a "$SUMMARY" >/dev/null

# 4. Query latency, paper preset, bf16.
timeout "$T_BENCH" "$BIN/pearl" bench --preset openvla-7b --device cuda --precision bf16 --random-init \
  --k 0,1,2,4 --horizon 8,20 --batch 1,8 --iters "$ITERS" --json >"$OUT/bench-bf16.jsonl" 2>"$OUT/bench.log"
note "bench (bf16 queries): rc=$? ($(wc -l <"$OUT/bench-bf16.jsonl") of 16 settings) [$(($(date +%s) - T0)) s]"

# 5. One paper-preset bf16 SFT step setting, with the GPU memory sampled every 0.5 s.
nvidia-smi --query-gpu=timestamp,memory.used,memory.total --format=csv,noheader,nounits -lms 500 >"$OUT/gpu-mem.csv" 2>/dev/null &
SMI=$!
timeout "$T_TRAIN" "$BIN/pearl" bench --train --preset openvla-7b --device cuda --precision bf16 \
  --k 4 --horizon 8 --batch 8 --iters 3 --json >>"$OUT/bench-bf16.jsonl" 2>>"$OUT/bench.log"
rc=$?
kill "$SMI" 2>/dev/null
note "bench --train (bf16 SFT step, batch 8): rc=$rc [$(($(date +%s) - T0)) s]"

# 6. The targets.
python3 - "$OUT/bench-bf16.jsonl" "$OUT/gpu-mem.csv" <<'EOF' | tee -a "$SUMMARY"
import json, sys
rows = []
for line in open(sys.argv[1]):
    line = line.strip()
    if line.startswith("{"):
        rows.append(json.loads(line))
q = {(r["k"], r["horizon"], r["batch"]): r for r in rows if r["kind"] == "query"}
for key in sorted(q):
    r = q[key]
    print(f"  query K={key[0]} H={key[1]} batch={key[2]}: median {r['median_ms']:.1f} ms, p90 {r['p90_ms']:.1f} ms")
t = q.get((4, 8, 1))
if t:
    ok = t["median_ms"] <= 80.0
    print(f"target K=4 H=8 batch 1 bf16 <= 80 ms: {'MET' if ok else 'NOT MET'} ({t['median_ms']:.1f} ms)")
else:
    print("target K=4 H=8 batch 1 bf16 <= 80 ms: NOT MEASURED")
steps = [r for r in rows if r["kind"] == "train_step"]
peak = None
try:
    used = [float(l.split(",")[1]) for l in open(sys.argv[2]) if l.count(",") >= 2]
    total = [float(l.split(",")[2]) for l in open(sys.argv[2]) if l.count(",") >= 2]
    if used:
        peak = (max(used), total[0])
except Exception as e:
    print(f"  (memory samples unreadable: {e})")
for r in steps:
    print(f"  train step K={r['k']} H={r['horizon']} batch={r['batch']}: median {r['median_ms']:.1f} ms")
if peak:
    print(f"  GPU memory during the train step: peak {peak[0] / 1024:.1f} GiB of {peak[1] / 1024:.1f} GiB")
fits = bool(steps) and peak is not None and peak[0] <= 80 * 1000**3 / 1024**2
print(f"target bf16 SFT step at batch >= 8 fits 80 GB: {'MET' if fits else 'NOT MET' if steps else 'NOT MEASURED'}")
EOF
note "done in $(($(date +%s) - T0)) s; files in $OUT"
rm -rf "$BIN"
