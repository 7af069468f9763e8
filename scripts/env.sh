#!/usr/bin/env bash
# Creates .venv/ (Python 3.12 via pyenv's .python-version) and installs hvd-adapters with its
# test tools. Idempotent: a second run with an up-to-date .venv does nothing but check.
set -euo pipefail
cd "$(dirname "$0")/.."

# System libraries: ffmpeg lets torchcodec decode LeRobot videos; OSMesa/EGL let MuJoCo render
# offscreen. Installed where we are root and they are missing; optional otherwise.
if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
  if ! command -v ffmpeg >/dev/null 2>&1 || ! ldconfig -p | grep -q libOSMesa; then
    apt-get update -qq >/dev/null 2>&1 || true
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq ffmpeg libosmesa6 libegl1 libgl1 \
      >/dev/null 2>&1 || echo "env.sh: could not install ffmpeg/osmesa (video decode and rendering may be unavailable)"
  fi
fi

PYTHON=${PYTHON:-python}
if [ ! -x .venv/bin/python ]; then
  "$PYTHON" -c 'import sys; assert sys.version_info[:2] >= (3, 12), sys.version' 2>/dev/null || {
    echo "env.sh: need Python >= 3.12 (pyenv reads .python-version; or set PYTHON=python3.12)"; exit 1; }
  "$PYTHON" -m venv .venv
fi
stamp=.venv/.hvd-installed
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
  # uv resolves the same versions as pip from the same index and installs them in a fraction of
  # pip's time (the main job's install seconds: benchmarks/results/main_job_cpu.json); pip stays
  # the fallback where uv cannot be had.
  if .venv/bin/python -m pip install -q uv 2>&1 | grep -v "^WARNING: Location"; [ -x .venv/bin/uv ]; then
    .venv/bin/uv pip install -q --python .venv/bin/python -e ".[test]"
  else
    .venv/bin/python -m pip install -q -e ".[test]" 2>&1 | grep -v "^WARNING: Location" || true
  fi
  .venv/bin/python -c "import hvd_adapters, hvd_policies, lerobot, torch" 
  touch "$stamp"
fi
