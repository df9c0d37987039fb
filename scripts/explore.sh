#!/usr/bin/env bash
# Set up (if needed) and explore a built-in generated map with the shipped planner.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
.venv/bin/deepexplore explore --map generated:7 --png exploration.png "$@"
