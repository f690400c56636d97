#!/usr/bin/env bash
# Set up (scripts/setup.sh) and run the main job: train DSMOP-Drive on the merge ramp and evaluate it.
# Extra arguments are Hydra overrides for recipes/merge_dsmop.py.
set -euo pipefail
cd "$(dirname "$0")/.."
DSMOP_EXTRAS= bash scripts/setup.sh
exec .venv/bin/python recipes/merge_dsmop.py "$@"
