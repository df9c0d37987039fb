#!/bin/bash
# Office stage for the compact model: DAgger at the large profile on 50 m x 40 m office floors,
# the shipped model as teacher (distillation; the rollout teacher cannot run in continuous motion), half of every batch rehearsed from the
# compact model's own small-map labels, translation augmentation.
# Resume: run this script again (it passes --resume when checkpoint.pt exists).
cd /work/main
export NUMBA_CACHE_DIR=/work/main/.numba_cache
RUN=/work/runs/compact-office
RESUME=""; [ -f "$RUN/checkpoint.pt" ] && RESUME="--resume"
exec .venv/bin/deepexplore train --run-dir "$RUN" $RESUME --profile large \
  --maps "office:1000-1999:width_m=50,height_m=40" --holdout 40 \
  --init-policy src/deepexplore/checkpoints/drl_compact.pt --teacher "drl:checkpoint=src/deepexplore/checkpoints/drl_small.pt,precision=fp32" --precision fp32 \
  --dagger-iterations 300 --dagger-episodes 4 --dagger-updates 40 --dagger-beta0 0.5 \
  --dagger-beta-decay 0.85 --dagger-dataset 60000 --dagger-max-steps 1500 --bc-lr 1e-4 \
  --rehearsal-data /work/runs/compact-l3d64/dagger_data --rehearsal-fraction 0.5 --rehearsal-samples 40000 \
  --augment-shift true --workers 0 --learner-threads 1 --max-hours ${HOURS:-1.5} \
  --eval-minutes 20 --eval-maps 10 --checkpoint-minutes 5 --snapshots true --seed 31
