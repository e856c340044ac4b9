# shellcheck shell=bash
# Source me (`source scripts/cuda_env.sh`) to use the CUDA toolkit that scripts/setup_cuda.sh
# installed into .venv-cuda: puts nvcc on PATH, points CUDA_ROOT/CUDA_PATH/CUDA_HOME (read by
# cudarc's and candle-kernels' build scripts) at it, sets CUDA_COMPUTE_CAP (default 90: H100/H200)
# and LD_LIBRARY_PATH, and builds into target-cuda unless CARGO_TARGET_DIR is already set.
# Afterwards e.g. `cargo test --features cuda -p pearl-cli --test cuda` works.
#
# On a machine with no NVIDIA driver (no libcuda.so.1), it also puts a stub libcuda.so.1 on
# LD_LIBRARY_PATH so that CUDA-enabled binaries start and report "no CUDA driver" instead of
# failing to load; set PEARL_CUDA_NO_STUB=1 to leave it off.
# Safe to source more than once; it changes nothing but environment variables.

_pearl_repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
PEARL_CUDA_VENV="${PEARL_CUDA_VENV:-$_pearl_repo/.venv-cuda}"
_pearl_site=""
for _d in "$PEARL_CUDA_VENV"/lib/python3*/site-packages; do
  [ -d "$_d/nvidia/cu13" ] && _pearl_site="$_d"
done
if [ -z "$_pearl_site" ]; then
  echo "cuda_env.sh: no CUDA toolkit under $PEARL_CUDA_VENV; run scripts/setup_cuda.sh first" >&2
  unset _pearl_repo _pearl_site _d
  return 1 2>/dev/null || exit 1
fi

export PEARL_CUDA_VENV
export CUDA_ROOT="$_pearl_site/nvidia/cu13"
export CUDA_PATH="$CUDA_ROOT" CUDA_HOME="$CUDA_ROOT" CUDA_TOOLKIT_ROOT_DIR="$CUDA_ROOT"
export NVCC="$CUDA_ROOT/bin/nvcc"
export CUDA_COMPUTE_CAP="${CUDA_COMPUTE_CAP:-90}"
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$_pearl_repo/target-cuda}"

_pearl_prepend() { # VAR DIR: put DIR first in the colon list VAR, once
  local cur="${!1:-}"
  case ":$cur:" in *":$2:"*) ;; *) export "$1=$2${cur:+:$cur}" ;; esac
}
_pearl_prepend PATH "$CUDA_ROOT/bin"
_pearl_prepend LD_LIBRARY_PATH "$CUDA_ROOT/lib"
if [ "${PEARL_CUDA_NO_STUB:-0}" != "1" ] && ! ldconfig -p 2>/dev/null | grep -q 'libcuda\.so\.1 ' \
  && [ ! -e /usr/local/nvidia/lib64/libcuda.so.1 ] && [ -e "$PEARL_CUDA_VENV/cuda-stub/libcuda.so.1" ]; then
  case ":${LD_LIBRARY_PATH:-}:" in
    *":$PEARL_CUDA_VENV/cuda-stub:"*) ;;
    *) export LD_LIBRARY_PATH="${LD_LIBRARY_PATH:+$LD_LIBRARY_PATH:}$PEARL_CUDA_VENV/cuda-stub" ;;
  esac
fi
unset -f _pearl_prepend
unset _pearl_repo _pearl_site _d
