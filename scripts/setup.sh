#!/usr/bin/env bash
# Create .venv and install dsmop-torchrl with its test extras, pinned by ci/constraints.txt.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q -c ci/constraints.txt torch==2.13.0
.venv/bin/python -m pip install -q -c ci/constraints.txt -e ".[test]"
