#!/usr/bin/env bash
# Installs mambavo into ./.venv and runs the main job on the bundled default.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON="${PYTHON:-python3}"
[ -x .venv/bin/python ] || "$PYTHON" -m venv .venv
.venv/bin/python -m pip install --quiet --upgrade pip
.venv/bin/python -m pip install --quiet .
# The main job: visual odometry on a synthetic sequence made on the fly (ATE + plot).
.venv/bin/mambavo demo
