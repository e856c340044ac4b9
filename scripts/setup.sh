#!/usr/bin/env bash
# Installs what Pearl needs on a fresh Debian machine: system packages (ffmpeg for LeRobot
# videos, fonts for plots, Mesa EGL for MuJoCo), the Python simulator venv, and a release build.
set -euo pipefail
cd "$(dirname "$0")/.."
SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
if command -v apt-get >/dev/null; then
  $SUDO apt-get update -qq
  $SUDO apt-get install -y -qq ffmpeg fonts-dejavu-core libegl1 libegl-mesa0 libgl1 libglx-mesa0 libgl1-mesa-dri libgbm1 >/dev/null
fi
if [ ! -x .venv/bin/python ]; then
  python3 -m venv .venv
fi
.venv/bin/pip install -q --upgrade pip
# The simulator package and every extra python/pyproject.toml declares (Meta-World, LIBERO,
# progress bars / videos / json_numpy, pytest for .ci/run).
.venv/bin/pip install -q -e "./python[metaworld,libero,extras,test]"
if [ "${PEARL_SKIP_BUILD:-0}" != "1" ]; then
  cargo build --release -p pearl-cli
fi
echo "setup done: binary at target/release/pearl, simulator venv at .venv"
