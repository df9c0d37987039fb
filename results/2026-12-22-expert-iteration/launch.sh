#!/bin/bash
# Expert iteration: DAgger from the compact model with the rollout planner over that model as teacher.
cd "$(dirname "$0")/../.."
export NUMBA_CACHE_DIR=$PWD/.numba_cache
exec .venv/bin/deepexplore train --run-dir runs/expit-run2 --maps ../shared/maps/dungeon-train --profile small \
  --workers 2 --precision fp32 --init-policy src/deepexplore/checkpoints/drl_compact.pt \
  --teacher "rollout:base='drl:checkpoint=compact'" \
  --dagger-iterations 10000 --dagger-episodes 8 --dagger-updates 40 --dagger-beta0 0.3 --dagger-beta-decay 0.9 \
  --dagger-dataset 60000 --bc-lr 1e-4 --bc-batch 64 --checkpoint-minutes 5 --eval-minutes 10 --eval-maps 50 \
  --snapshots true --max-hours 1.6 --seed 41 "$@"
