#!/usr/bin/env bash
# Refresh requirements.lock: exact versions, with hashes, of everything ./run.sh and
# ./test.sh install (the dependencies in pyproject.toml, the extras in $EXTRAS, and the
# build backend, so the editable install needs nothing unlocked), for CPython 3.11 on
# x86_64 Linux (glibc >= 2.35, e.g. Debian 12 / Ubuntu 22.04).
#
# Usage: scripts/lock.sh            re-resolve everything to the newest versions that
#                                   pyproject.toml allows
#        scripts/lock.sh --keep     keep the current pins; only re-resolve what a change
#                                   in pyproject.toml requires
#        (further arguments go to `uv pip compile`, e.g. --upgrade-package numpy with --keep)
#
# It uses `uv` from PATH, or $UV, or installs uv into a throwaway virtual environment
# under ${TMPDIR:-/tmp} (uv is not a dependency of the project). Needs PyPI access.
# Then run scripts/bootstrap.sh (or ./test.sh): the new lock reinstalls the environment.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$here"

# Optional extras to lock (and install in .venv); add new [project.optional-dependencies]
# groups here when the development environment should have them.
EXTRAS="${EXTRAS:-test reference dask}"

upgrade="--upgrade"
if [ "${1:-}" = "--keep" ]; then
    upgrade=""
    shift
fi

uv="${UV:-}"
if [ -z "$uv" ]; then
    if command -v uv >/dev/null 2>&1; then
        uv="uv"
    else
        tools="${TMPDIR:-/tmp}/translume-lock-tools"
        if [ ! -x "$tools/bin/uv" ]; then
            echo "translume: installing uv into $tools (only used to write the lock)" >&2
            "${PYTHON:-python3}" -m venv "$tools"
            "$tools/bin/python" -m pip install -q uv
        fi
        uv="$tools/bin/uv"
    fi
fi

extra_args=()
for e in $EXTRAS; do
    extra_args+=(--extra "$e")
done

# [build-system] requires (one line in pyproject.toml), locked too: bootstrap installs
# the project with --no-build-isolation from the locked setuptools.
build_requires="$(sed -n '/^\[build-system\]/,/^\[project\]/s/^requires *= *\[\(.*\)\]/\1/p' pyproject.toml \
    | tr ',' '\n' | tr -d ' "')"
if [ -z "$build_requires" ]; then
    echo "translume: could not read [build-system] requires from pyproject.toml" >&2
    exit 1
fi

printf '%s\n' "$build_requires" | "$uv" pip compile pyproject.toml - "${extra_args[@]}" \
    --generate-hashes --python-version 3.11 --python-platform x86_64-manylinux_2_35 \
    --custom-compile-command "scripts/lock.sh" --quiet $upgrade -o requirements.lock "$@"
echo "translume: wrote requirements.lock ($(grep -c '^[A-Za-z0-9]' requirements.lock) packages)" >&2
