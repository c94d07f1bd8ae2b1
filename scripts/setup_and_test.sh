#!/usr/bin/env bash
# Install everything bro-console needs (Debian packages, a virtual environment, the package with all
# extras) and run the test suite. Safe to run again: each step is idempotent.
set -euo pipefail
cd "$(dirname "$0")/.."

APT_PACKAGES=(
  libusb-1.0-0            # open3d and pyrealsense2 import it
  chromium                # headless browser for the console tests (driven by Playwright)
  python3-rospy python3-rosmaster python3-geometry-msgs python3-sensor-msgs python3-std-msgs  # dVRK driver tests
)
if command -v apt-get >/dev/null 2>&1; then
  missing=()
  for p in "${APT_PACKAGES[@]}"; do dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p"); done
  if [ ${#missing[@]} -gt 0 ]; then
    SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}"
  fi
fi

PYTHON=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$PYTHON" -m venv .venv
. .venv/bin/activate
python -m pip install -q --upgrade pip
# A pinned CPU build of torch first, so nothing pulls a multi-GB CUDA build.
python -m pip install -q "torch==2.13.0"
python -m pip install -q -e ".[dev,ray,realsense]"

export MPLBACKEND=Agg
python -m mypy  # the package type-checks clean ([tool.mypy] in pyproject.toml)
# One worker per core (at most 8), a test file per worker at a time (its browser and fixtures stay its own).
python -m pytest -q -m "not slow" -n auto --maxprocesses 8 --dist loadfile "$@"
