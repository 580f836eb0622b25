#!/usr/bin/env bash
# Builds the Python package into a virtual environment and runs its tests
# (python/tests, against the command line: the eigenlight binary of
# target/release or target/debug, built if missing).
#
#   bash python/test.sh            # venv in $EIGENLIGHT_VENV, default target/python-venv
#
# The extension is built in the dev profile (the library at opt-level 1, its
# dependencies at 3), in the workspace's target folder: after `cargo test` it
# reuses most dependencies' artifacts instead of a release build of them all
# (CI time). EIGENLIGHT_PYTHON_PROFILE=release builds what
# `pip install ./python` installs.
set -euo pipefail
cd "$(dirname "$0")/.."
venv=${EIGENLIGHT_VENV:-target/python-venv}
if [ ! -x "$venv/bin/python" ]; then
  python3 -m venv "$venv" || {
    echo "python3 -m venv failed: install Python 3.9 or later with venv (Debian: apt-get install python3-venv)" >&2
    exit 1
  }
fi
"$venv/bin/python" -m pip install --quiet --upgrade pip
MATURIN_PEP517_ARGS="--profile ${EIGENLIGHT_PYTHON_PROFILE:-dev}" \
  "$venv/bin/python" -m pip install --quiet "./python[test]"
"$venv/bin/python" -m pytest -q python/tests
