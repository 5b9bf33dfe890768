#!/usr/bin/env bash
# The whole test suite on a fresh machine: make the venv, install the project with its test extras,
# run ruff, mypy and the fast pytest suite, then the vcan tests (natively or in a VM, see hil_sim/vcan/).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q -e '.[test,remote,campaign]'
.venv/bin/ruff check .
.venv/bin/mypy
.venv/bin/python -m pytest -q "$@"
if [ -f hil_sim/vcan/run-tests.sh ]; then
  bash hil_sim/vcan/run-tests.sh
fi
