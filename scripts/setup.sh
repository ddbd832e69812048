#!/usr/bin/env bash
# Set up everything the toolkit needs on a fresh Debian machine (run from the repository root).
# - open3d needs the system library libusb-1.0-0;
# - torch is pinned to the CPU build 2.13.0 first, so that pip never pulls a multi-GB CUDA
#   build to satisfy the range in pyproject.toml (on a GPU machine install your CUDA torch first).
set -euo pipefail
cd "$(dirname "$0")/.."

# - the viewer test (tests/test_viz_viewer.py) runs the real Rerun viewer headless; without a
#   GPU it needs a Vulkan loader and Mesa's software driver (lavapipe).
APT_PACKAGES=()
ldconfig -p 2>/dev/null | grep -q libusb-1.0.so.0 || APT_PACKAGES+=(libusb-1.0-0)
ldconfig -p 2>/dev/null | grep -q libvulkan.so.1 || APT_PACKAGES+=(libvulkan1)
ls /usr/share/vulkan/icd.d/lvp_icd*.json >/dev/null 2>&1 || APT_PACKAGES+=(mesa-vulkan-drivers)
if [ ${#APT_PACKAGES[@]} -gt 0 ]; then
  SUDO=""
  [ "$(id -u)" = 0 ] || SUDO=sudo
  $SUDO apt-get update -qq
  $SUDO env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${APT_PACKAGES[@]}"
fi

PY=${PYTHON:-python3}
if ! "$PY" -c "import torch" 2>/dev/null; then
  "$PY" -m pip install -q "torch==2.13.0"
fi
# onnx and onnxruntime are core dependencies since issue 25 (the default path on CPUs without
# native bf16); the onnx extra names them again, for installs made before
"$PY" -m pip install -q -e ".[dev,onnx]"
