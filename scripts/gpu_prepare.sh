#!/usr/bin/env bash
# Builds what scripts/gpu_check.sh runs on a GPU machine that has no Rust toolchain and no
# network: the CUDA-enabled `pearl` binary and the CUDA test binary (crates/pearl-cli/tests/
# cuda.rs), stripped and xz-compressed into gpu-bundle/ (gitignored), and prints its size. Only
# the working tree and a few tens of MiB of carried build output reach such a machine.
#
# Usage: scripts/gpu_prepare.sh          (after scripts/setup_cuda.sh has installed the toolkit)
# Env:   CUDA_COMPUTE_CAP (default 90), PEARL_GPU_BUNDLE (default gpu-bundle),
#        PEARL_BUNDLE_LIMIT_MIB (default 48: what the bundle should stay under)
set -euo pipefail
cd "$(dirname "$0")/.."
BUNDLE="${PEARL_GPU_BUNDLE:-gpu-bundle}"
LIMIT_MIB="${PEARL_BUNDLE_LIMIT_MIB:-48}"
say() { echo "gpu_prepare: $*"; }

# shellcheck source=scripts/cuda_env.sh
source scripts/cuda_env.sh || { echo "gpu_prepare: run scripts/setup_cuda.sh first" >&2; exit 1; }
say "CUDA $(nvcc --version | grep -o 'release [0-9.]*'), kernels for sm_$CUDA_COMPUTE_CAP, target $CARGO_TARGET_DIR"

t0=$(date +%s)
cargo build --release --features cuda -p pearl-cli
# The test binary in the release profile: it shares every dependency with the binary above.
test_bin="$(cargo test --release --features cuda -p pearl-cli --test cuda --no-run --message-format=json \
  | python3 -c 'import json,sys
for l in sys.stdin:
    m = json.loads(l)
    if m.get("reason") == "compiler-artifact" and m.get("executable") and m["target"]["name"] == "cuda":
        print(m["executable"])' | tail -1)"
[ -x "$test_bin" ] || { echo "gpu_prepare: no CUDA test binary was built" >&2; exit 1; }
say "built in $(($(date +%s) - t0)) s"

rm -rf "$BUNDLE"
mkdir -p "$BUNDLE"
cp "$CARGO_TARGET_DIR/release/pearl" "$BUNDLE/pearl"
cp "$test_bin" "$BUNDLE/cuda-tests"
for f in pearl cuda-tests; do
  before=$(du -m "$BUNDLE/$f" | cut -f1)
  strip "$BUNDLE/$f"
  after=$(du -m "$BUNDLE/$f" | cut -f1)
  xz -T0 -6 -f "$BUNDLE/$f"
  say "$f: ${before} MiB -> stripped ${after} MiB -> $(du -m "$BUNDLE/$f.xz" | cut -f1) MiB xz"
done
# Fallbacks for the non-CUDA libraries the binary links (plot fonts: fontconfig, freetype and
# theirs), in case the GPU machine's image lacks them; gpu_check.sh uses them only then.
mkdir -p "$BUNDLE/lib"
for lib in libfontconfig.so.1 libfreetype.so.6 libexpat.so.1 libpng16.so.16 libbrotlidec.so.1 libbrotlicommon.so.1; do
  src="$(ldd "$CARGO_TARGET_DIR/release/pearl" /lib/x86_64-linux-gnu/libfontconfig.so.1 /lib/x86_64-linux-gnu/libfreetype.so.6 2>/dev/null \
    | awk -v l="$lib" '$1 == l && $3 ~ /^\// {print $3; exit}')"
  if [ -n "$src" ]; then cp -L "$src" "$BUNDLE/lib/$lib"; else say "note: $lib not found here, not bundled"; fi
done
{
  echo "git: $(git rev-parse --short HEAD 2>/dev/null || echo unknown)$(git diff --quiet 2>/dev/null || echo ' (+ uncommitted changes)')"
  echo "built: $(date -u +%Y-%m-%dT%H:%M:%SZ)"
  echo "nvcc: $(nvcc --version | grep -o 'release [0-9.]*, V[0-9.]*')"
  echo "CUDA_COMPUTE_CAP: $CUDA_COMPUTE_CAP"
  echo "libraries the binaries load (besides libc):"
  objdump -p "$CARGO_TARGET_DIR/release/pearl" | awk '/NEEDED/ {print "  " $2}'
  (cd "$BUNDLE" && sha256sum ./*.xz)
} >"$BUNDLE/MANIFEST.txt"

size_mib=$(du -sm "$BUNDLE" | cut -f1)
tree_mib=$(git ls-files -co --exclude-standard -z | du --files0-from=- -cm 2>/dev/null | tail -1 | cut -f1)
say "$BUNDLE/: ${size_mib} MiB (working tree without ignored files: ${tree_mib} MiB)"
if [ "$size_mib" -gt "$LIMIT_MIB" ]; then
  say "WARNING: the bundle is over ${LIMIT_MIB} MiB; with the working tree it may not fit the 64 MiB a GPU run carries"
fi
say "on the GPU machine: bash scripts/gpu_check.sh   (carrying $BUNDLE/)"
