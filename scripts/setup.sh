#!/usr/bin/env bash
# Create .venv and install dsmop-torchrl, pinned by ci/constraints.txt. DSMOP_EXTRAS picks the extras
# (default: test, everything the suite needs; scripts/train.sh installs none: the main job needs no
# Ray, rliable or pytest). Extras already installed stay installed.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
EXTRAS=${DSMOP_EXTRAS-test}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q -c ci/constraints.txt torch==2.13.0
if [ -n "$EXTRAS" ]; then
  .venv/bin/python -m pip install -q -c ci/constraints.txt -e ".[$EXTRAS]"
else
  .venv/bin/python -m pip install -q -c ci/constraints.txt -e .
fi
