#!/usr/bin/env bash
# Idempotent set-up for lgs-mi on Debian 12: system LLVM >= 17, .venv, torch CPU wheel first, then the package.
# Usage: bash .ci/setup.sh        (safe to run again; does only what is missing)
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
PY="${LGS_MI_PYTHON:-python3}"

have_llvm() {
  local f
  for f in /usr/lib/*-linux-gnu/libLLVM-1[7-9]*.so* /usr/lib/*-linux-gnu/libLLVM-[2-9][0-9]*.so* \
           /usr/lib/*-linux-gnu/libLLVM.so.1[7-9]* /usr/lib/*-linux-gnu/libLLVM.so.[2-9][0-9]*; do
    [ -e "$f" ] && return 0
  done
  return 1
}
NEED=""
have_llvm || NEED="libllvm19"                      # Dr.Jit's llvm backend needs LLVM >= 17
command -v chromium >/dev/null || NEED="$NEED chromium"   # the browser tests (report, viewer): Debian's own build
command -v npm >/dev/null || NEED="$NEED npm"              # a second splat reader for the export's browser test
if [ -n "$NEED" ]; then
  echo "[setup] installing from Debian:${NEED}"
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq $NEED >/dev/null
fi

if [ ! -x .venv/bin/python ]; then
  echo "[setup] creating .venv"
  "$PY" -m venv .venv
fi
VPY=.venv/bin/python
# pip warns once per missing local index folder of this machine's pip.conf; keep the log readable
quiet() { "$@" 2>&1 | { grep -v "^WARNING: Location 'file:" || true; }; }
if ! $VPY -c "import torch, sys; sys.exit(0 if torch.__version__.startswith('2.13.0') else 1)" 2>/dev/null; then
  echo "[setup] installing torch==2.13.0 (CPU wheel) first"
  quiet $VPY -m pip install -q "torch==2.13.0"
fi
STAMP=.venv/.lgs_mi_installed
if [ ! -f "$STAMP" ] || [ pyproject.toml -nt "$STAMP" ] || ! [ -x .venv/bin/lgs-mi ]; then
  echo "[setup] installing lgs-mi and its pinned dependencies"
  quiet $VPY -m pip install -q -e ".[test]"
  touch "$STAMP"
fi

# gsplat.js (npm, MIT): an independent 3DGS PLY reader and renderer, opened in chromium by tests/test_viewer.py
GSPLAT_VERSION=1.2.9
if ! grep -qs "\"version\": \"$GSPLAT_VERSION\"" .cache/js/node_modules/gsplat/package.json \
   || [ ! -f .cache/js/node_modules/gsplat/dist/index.es.js ]; then
  echo "[setup] installing gsplat@$GSPLAT_VERSION (npm) into .cache/js"
  mkdir -p .cache/js
  # without it only that browser test fails (naming the missing file), so a failed install does not stop set-up
  npm install --prefix .cache/js --no-save --no-audit --no-fund --loglevel=error "gsplat@$GSPLAT_VERSION" >/dev/null \
    || echo "[setup] WARNING: npm could not install gsplat@$GSPLAT_VERSION; tests/test_viewer.py's gsplat.js test will fail"
fi
