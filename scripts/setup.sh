#!/usr/bin/env bash
# Sets up reloc from nothing: the EGL/Mesa system libraries for headless rendering (when
# missing and we may install them), a virtual environment in .venv, and the package with its
# test and sweep extras. Safe to run again.
set -euo pipefail
cd "$(dirname "$0")/.."

PY=${PYTHON:-python3}

have_egl() { ldconfig -p 2>/dev/null | grep -q 'libEGL_mesa.so' && ldconfig -p 2>/dev/null | grep -q 'libEGL.so.1'; }
if ! have_egl; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "[setup] installing EGL/Mesa libraries for headless rendering (libegl1 libegl-mesa0 libgl1-mesa-dri)"
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libegl1 libegl-mesa0 libgl1-mesa-dri >/dev/null
  else
    echo "[setup] WARNING: EGL libraries not found; install libegl1 libegl-mesa0 libgl1-mesa-dri to render the benchmark" >&2
  fi
fi

if [ ! -x .venv/bin/python ]; then
  echo "[setup] creating .venv"
  "$PY" -m venv .venv
fi
echo "[setup] installing reloc and its dependencies into .venv"
.venv/bin/python -m pip install -q --disable-pip-version-check -e ".[dev]" 2> >(grep -v "is ignored: it is neither a file nor a directory" >&2)
echo "[setup] done: $(.venv/bin/python -c 'import torch, kornia, lightning; print(f"torch {torch.__version__}, kornia {kornia.__version__}, lightning {lightning.__version__}")')"
