#!/usr/bin/env bash
# Set everything up and run the whole test suite (GL tests on EGL/llvmpipe, GUI tests under Xvfb).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")"
bash scripts/bootstrap.sh --test
export TRANSLUME_CACHE_DIR="${TRANSLUME_CACHE_DIR:-$(mktemp -d)}"
export NUMBA_CACHE_DIR="${NUMBA_CACHE_DIR:-$PWD/.venv/numba-cache}"
exec .venv/bin/python -m pytest -q -rs "$@"
