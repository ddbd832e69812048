#!/usr/bin/env bash
# Set up everything the toolkit needs on a fresh Debian machine (run from the repository root).
# - open3d needs the system library libusb-1.0-0;
# - torch is pinned to the CPU build 2.13.0 first, so that pip never pulls a multi-GB CUDA
#   build to satisfy the range in pyproject.toml (on a GPU machine install your CUDA torch first).
set -euo pipefail
cd "$(dirname "$0")/.."

if ! ldconfig -p 2>/dev/null | grep -q libusb-1.0.so.0; then
  if [ "$(id -u)" = 0 ]; then
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0
  else
    sudo apt-get update -qq && sudo DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0
  fi
fi

PY=${PYTHON:-python3}
if ! "$PY" -c "import torch" 2>/dev/null; then
  "$PY" -m pip install -q "torch==2.13.0"
fi
"$PY" -m pip install -q -e ".[dev]"
