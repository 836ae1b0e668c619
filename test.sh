#!/usr/bin/env bash
# Set everything up and run the whole test suite (GL tests on EGL/llvmpipe, GUI tests under Xvfb).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")"
bash scripts/bootstrap.sh --test
export TRANSLUME_CACHE_DIR="${TRANSLUME_CACHE_DIR:-$(mktemp -d)}"
export NUMBA_CACHE_DIR="${NUMBA_CACHE_DIR:-$PWD/.venv/numba-cache}"
# Two or more worker processes (pytest-xdist; at most 4), each test file in one of them (its
# module fixtures, e.g. the one Xvfb window session, run once): on the 2-core CI machine the
# suite's subprocesses, imports and single-threaded numpy overlap the other file's kernels.
workers="${TRANSLUME_TEST_WORKERS:-$(n=$(nproc 2>/dev/null || echo 2); [ "$n" -gt 4 ] && n=4; [ "$n" -lt 2 ] && n=2; echo "$n")}"
exec .venv/bin/python -m pytest -q -rs -n "$workers" --dist loadfile "$@"
