#!/usr/bin/env bash
# The whole test suite on a fresh machine: make the venv, install the project with its test extras at the
# versions CI passed with (requirements/ci.txt), run ruff, mypy and the fast pytest suite on every core,
# then the examples/ tests, then the vcan tests (natively or in a VM, see hil_sim/vcan/). Each phase prints
# its wall time.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
phase() { printf 'run.sh: %-12s %5d s\n' "$1" "$(( $(date +%s) - $2 ))"; }
t=$(date +%s)
[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q -c requirements/ci.txt -e '.[test,remote,campaign,docs]'
phase install "$t"; t=$(date +%s)
.venv/bin/ruff check .
.venv/bin/mypy
phase lint "$t"; t=$(date +%s)
.venv/bin/python tools/gen_cli_docs.py --check
.venv/bin/python tools/gen_dbc_docs.py --check
.venv/bin/python tools/gen_scenario_docs.py --check
NO_MKDOCS_2_WARNING=1 .venv/bin/mkdocs build --strict -q -d site
phase docs "$t"; t=$(date +%s)
.venv/bin/python -m pytest -q -n "${CANGRIP_TEST_WORKERS:-auto}" --dist worksteal --durations=12 "$@"
phase fast-suite "$t"; t=$(date +%s)
# the examples a user writes (examples/README.md), through the pytest plugin the install registered
.venv/bin/python -m pytest -q examples/
phase examples "$t"; t=$(date +%s)
if [ -f hil_sim/vcan/run-tests.sh ]; then
  bash hil_sim/vcan/run-tests.sh
  phase vcan "$t"
fi
