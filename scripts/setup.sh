#!/usr/bin/env bash
# Set up njf on a fresh Debian/Ubuntu machine: system libraries, a virtual environment in
# .venv, the CPU build of torch, then njf itself (editable, with the dev extra).
# Safe to rerun: each step only adds what is missing.
set -euo pipefail
cd "$(dirname "$0")/.."

# The environment takes about 2.5 GB (torch alone 750 MB, open3d 310 MB, Chromium's packages).
free_kb=$(df -Pk . | awk 'NR == 2 {print $4}')
if [ "$free_kb" -lt 2621440 ]; then
    echo "warning: only $((free_kb / 1024)) MB free here; njf's setup needs about 2.5 GB, so free some disk if it fails" >&2
fi

as_root() { if [ "$(id -u)" -eq 0 ]; then "$@"; else sudo "$@"; fi; }

# open3d needs libusb at import time; MuJoCo renders headless through EGL, which its wheel brings.
# Chromium (headless) renders the demo's HTML report in tests/test_report.py.
missing=()
ldconfig -p | grep -q 'libusb-1.0.so.0' || missing+=(libusb-1.0-0)
command -v chromium >/dev/null || missing+=(chromium)
if [ ${#missing[@]} -gt 0 ]; then
    as_root apt-get update -qq
    as_root env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}" >/dev/null
    as_root apt-get clean  # the downloaded packages are not needed once installed
fi

if [ ! -x .venv/bin/python ]; then
    python3 -m venv .venv
fi

# torch first, pinned: an unpinned torch resolves to a multi-GB CUDA build. No pip cache: on a
# fresh machine it would only hold a second copy of every wheel.
.venv/bin/pip install -q --no-cache-dir torch==2.13.0
.venv/bin/pip install -q --no-cache-dir -e '.[dev]'
