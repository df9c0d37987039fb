#!/bin/bash
# SAC (privileged critic, KL-anchored) from the expert-iteration candidate (run 4, snapshot 1400):
# the SAC record's settings, one Ray worker playing while the learner updates.
# Usage: launch.sh INIT_POLICY [extra train flags, e.g. --resume]
cd "$(dirname "$0")/../.."
export NUMBA_CACHE_DIR=$PWD/.numba_cache
init=$1; shift
exec .venv/bin/deepexplore train --config results/2026-12-22-sac-continued/config_ground_truth.json \
  --run-dir runs/sac-expit --init-policy "$init" --seed 23 --workers 1 --max-hours 1.9 "$@"
