#!/usr/bin/env bash
# Main job: set everything up, bake the default scene (teapot, marble) and show it.
# With a display this opens the desktop viewer; headless it renders out/teapot.png.
# Extra arguments go to `translume demo` (e.g. ./run.sh --mesh bunny --material skin1).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")"
bash scripts/bootstrap.sh
exec .venv/bin/translume demo "$@"
