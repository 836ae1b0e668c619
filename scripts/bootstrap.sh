#!/usr/bin/env bash
# Set up everything translume needs on Debian/Ubuntu: system libraries (through apt
# when run as root, otherwise print the exact command) and a local virtual
# environment in .venv with the package installed in editable mode.
# Usage: scripts/bootstrap.sh [--test]      (idempotent; quick when already done)
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$here"

# libusb: needed by `import open3d`; libegl1 + libgl1-mesa-dri: EGL/llvmpipe for moderngl;
# libvulkan1 + mesa-vulkan-drivers: Open3D's renderer (lavapipe); xvfb + xauth: GUI tests;
# libgomp1: OpenMP runtime used by open3d/pymeshlab.
APT_PKGS="libusb-1.0-0 libegl1 libgl1-mesa-dri libglx-mesa0 libgomp1 libvulkan1 mesa-vulkan-drivers xvfb xauth python3-venv"
missing=""
for p in $APT_PKGS; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing="$missing $p"
done
if [ -n "$missing" ]; then
    if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null; then
        echo "translume: installing system packages:$missing" >&2
        export DEBIAN_FRONTEND=noninteractive
        apt-get update -q >/dev/null
        apt-get install -y -q --no-install-recommends $missing >/dev/null
    else
        echo "translume: missing system packages; run:" >&2
        echo "    sudo apt-get install -y$missing" >&2
        [ "$(id -u)" = "0" ] || echo "translume: continuing; features needing them will report what is missing" >&2
    fi
fi

PY="${PYTHON:-python3}"
if [ ! -x .venv/bin/python ]; then
    echo "translume: creating virtual environment in .venv" >&2
    "$PY" -m venv .venv
fi
stamp=".venv/.translume-installed"

# Python packages: the exact versions (and hashes) of requirements.lock, made for CPython
# 3.11 by scripts/lock.sh; then translume itself, editable, without dependencies (built with
# the locked setuptools). The stamp is keyed on the lock and pyproject.toml, so a change to
# either reinstalls. Another Python version installs from the ranges in pyproject.toml.
want="$({ cat pyproject.toml; cat requirements.lock 2>/dev/null || true; } | sha1sum | cut -c1-40)"
if [ ! -f "$stamp" ] || ! grep -qx -- "$want" "$stamp"; then
    echo "translume: installing Python packages into .venv (first run takes a few minutes)" >&2
    if [ -f requirements.lock ] && .venv/bin/python -c 'import sys; sys.exit(sys.version_info[:2] != (3, 11))'; then
        .venv/bin/python -m pip install -q --require-hashes -r requirements.lock
        # (setuptools' build warnings only shown when the install fails)
        if ! log="$(.venv/bin/python -m pip install -q --no-deps --no-build-isolation -e . 2>&1)"; then
            echo "$log" >&2
            exit 1
        fi
    else
        echo "translume: warning: requirements.lock is for Python 3.11, .venv has" \
             "$(.venv/bin/python -c 'import platform; print(platform.python_version())');" \
             "installing the newest versions pyproject.toml allows" >&2
        .venv/bin/python -m pip install -q --upgrade pip >/dev/null
        .venv/bin/python -m pip install -q -e ".[test,reference,dask]"
    fi
    echo "$want" > "$stamp"
fi
