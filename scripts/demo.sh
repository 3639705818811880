#!/usr/bin/env bash
# Installs mambavo into ./.venv and runs the main job on the bundled default.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON="${PYTHON:-python3}"
[ -x .venv/bin/python ] || "$PYTHON" -m venv .venv
.venv/bin/python -m pip install --quiet --upgrade pip
.venv/bin/python -m pip install --quiet .
# Until the tracker lands this is the installation self-check; then `mambavo demo`.
.venv/bin/mambavo demo
