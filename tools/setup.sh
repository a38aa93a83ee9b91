#!/usr/bin/env bash
# Set up a fresh machine for gsplatvnm: Debian packages, a virtualenv in .venv, the pinned CPU torch first,
# then the project (editable) with its dev and ray extras. Idempotent; safe to re-run.
set -euo pipefail
cd "$(dirname "$0")/.."

if command -v apt-get >/dev/null 2>&1; then
  need=()
  for pkg in libusb-1.0-0 libgomp1; do
    dpkg -s "$pkg" >/dev/null 2>&1 || need+=("$pkg")
  done
  if [ ${#need[@]} -gt 0 ]; then
    SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${need[@]}" >/dev/null
  fi
fi

PY=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
# The pinned CPU torch first: a loose torch requirement would pull a multi-GB CUDA build.
.venv/bin/python -m pip install -q -c constraints.txt torch==2.13.0
.venv/bin/python -m pip install -q -c constraints.txt -e ".[dev,ray]"
.venv/bin/rerun analytics disable >/dev/null 2>&1 || true
echo "gsplatvnm is set up in .venv ($(.venv/bin/python -c 'import torch; print("torch", torch.__version__)'))"
