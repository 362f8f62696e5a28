#!/usr/bin/env bash
# Installs everything a fresh Debian/Ubuntu machine needs for the cell, its simulator and its tests.
# Safe to re-run: apt and pip skip what is already there.
set -euo pipefail
cd "$(dirname "$0")/.."

APT_PACKAGES=(libusb-1.0-0 libegl1 libegl-mesa0 libgl1-mesa-dri chromium)  # pyrealsense2; MuJoCo's EGL renderer; the web page's browser tests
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

# The project lives in a virtual environment, .venv in the checkout: a stock Debian 12 / Ubuntu 24.04
# system Python refuses `pip install` (PEP 668, externally managed). Inside a virtual environment already,
# that one is used and .venv links to it, so the README's `.venv/bin/...` commands work either way. The
# environment sees the system's packages, so what is already installed there (a CUDA torch, Debian's
# numpy) is not downloaded again.
if [ -n "${VIRTUAL_ENV:-}" ]; then
  [ -e .venv ] || ln -s "$VIRTUAL_ENV" .venv
elif [ ! -x .venv/bin/python ]; then
  if ! python3 -m venv --system-site-packages .venv 2>/dev/null; then
    rm -rf .venv  # the half-made one of this run (python3-venv missing)
    if command -v apt-get >/dev/null && [ "$(id -u)" = 0 ]; then
      echo "install.sh: apt-get install python3-venv" >&2
      apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq python3-venv >/dev/null
      python3 -m venv --system-site-packages .venv
    else
      echo "install.sh: python3 cannot make a virtual environment: install python3-venv (apt-get install python3-venv)" >&2
      exit 1
    fi
  fi
fi
PY=.venv/bin/python
# torch and torchvision first, pinned, so pip takes the wheels that match each other.
$PY -m pip install -q --disable-pip-version-check "torch==2.14.1" "torchvision==0.29.1" 2>&1 | grep -vi "running pip as the 'root'" || true
$PY -m pip install -q --disable-pip-version-check -e '.[all,test]' 2>&1 | grep -vi "running pip as the 'root'" || true
$PY -c "import cell, drivers, kinematics, model, sim_drivers, store, torch, mujoco, pinocchio, fastapi, uvicorn" \
  || { echo "install.sh: the install did not complete (see pip's messages above)" >&2; exit 1; }
