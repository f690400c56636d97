#!/usr/bin/env bash
# Set up (scripts/setup.sh) and run the test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
# the linter first (pyproject.toml's [tool.ruff]): seconds, before minutes of tests
.venv/bin/ruff check .
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
# -n: pytest-xdist, one worker per logical CPU (DSMOP_TEST_WORKERS overrides; 0 runs in this process);
# loadgroup keeps the Ray tests on one worker (tests/conftest.py)
exec .venv/bin/python -m pytest -q -p no:cacheprovider -n "${DSMOP_TEST_WORKERS:-logical}" --dist loadgroup "$@"
