#!/usr/bin/env bash
# Installs everything a fresh Debian/Ubuntu machine needs for the cell, its simulator and its tests.
# Safe to re-run: apt and pip skip what is already there.
set -euo pipefail
cd "$(dirname "$0")/.."

APT_PACKAGES=(libusb-1.0-0 libegl1 libegl-mesa0 libgl1-mesa-dri)  # pyrealsense2; MuJoCo's EGL renderer
missing=()
for p in "${APT_PACKAGES[@]}"; do dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p"); done
if [ ${#missing[@]} -gt 0 ]; then
  if command -v apt-get >/dev/null && [ "$(id -u)" = 0 ]; then
    echo "install.sh: apt-get install ${missing[*]}" >&2
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}" >/dev/null
  else
    echo "install.sh: please install these system packages: ${missing[*]}" >&2
  fi
fi

PY=${PYTHON:-python3}
# torch and torchvision first, pinned, so pip takes the wheels that match each other.
$PY -m pip install -q --disable-pip-version-check "torch==2.14.1" "torchvision==0.29.1" 2>&1 | grep -vi "running pip as the 'root'" || true
$PY -m pip install -q --disable-pip-version-check -e '.[all,test]' 2>&1 | grep -vi "running pip as the 'root'" || true
$PY -c "import cell, drivers, kinematics, model, sim_drivers, torch, mujoco, pinocchio" \
  || { echo "install.sh: the install did not complete (see pip's messages above)" >&2; exit 1; }
