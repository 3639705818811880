#!/usr/bin/env bash
# Installs mambavo with its dev extras into ./.venv and runs the whole test suite:
# cargo test, cargo clippy (-D warnings, with and without the Python bindings) and pytest.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON="${PYTHON:-python3}"

# The build needs about 8 GB (cargo targets, a venv with torch); say so before it fails.
free_kb=$(df -Pk . | awk 'NR == 2 {print $4}')
echo "== disk: $((free_kb / 1024 / 1024)) GiB free here"
if [ "$free_kb" -lt $((8 * 1024 * 1024)) ]; then
    echo "warning: under 8 GiB free; the install may run out of space" >&2
fi

echo "== cargo test"
cargo test --release --locked 2>&1 | tee /tmp/mambavo-cargo-test.log
# cargo exits 0 when no test ran; make that a failure.
grep -Eq "test result: ok\. [1-9][0-9]* passed" /tmp/mambavo-cargo-test.log

echo "== cargo clippy"
cargo clippy --version >/dev/null 2>&1 || rustup component add clippy
cargo clippy --locked --all-targets -- -D warnings
cargo clippy --locked --features python -- -D warnings

echo "== install"
[ -x .venv/bin/python ] || "$PYTHON" -m venv .venv
.venv/bin/python -m pip install --quiet --upgrade pip
.venv/bin/python -m pip install --quiet -e ".[dev]"

echo "== pytest"
# pytest exits 5 when it collects no test, which fails this script as it should.
.venv/bin/python -m pytest tests
