#!/usr/bin/env bash
# Set up (if needed) and run the default test suite: pyproject.toml's addopts deselect the faults, ros
# and slow markers, which .ci/run runs after it (or pass e.g. -m slow).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export NUMBA_CACHE_DIR="${NUMBA_CACHE_DIR:-$PWD/.numba_cache}"
.venv/bin/python -m pytest -q "$@"
