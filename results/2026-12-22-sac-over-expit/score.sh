#!/bin/bash
# Scores every snapshot of the run on the 300 validation maps, beside the compact model and the
# run's warm start (run 4's snapshot 1400), from the repository root:
#   bash results/2026-12-22-sac-over-expit/score.sh runs/sac-expit WARM.pt OUT_DIR
# MIN_UPDATES=N scores only the snapshots of more than N updates (a continuation: 6400).
set -euo pipefail
RUN=${1:?run directory}; WARM=${2:?the warm start checkpoint}; OUT=${3:?output directory}
mkdir -p "$OUT"
W="drl:checkpoint=$WARM,precision=fp32"
P="drl:checkpoint=compact,precision=fp32,$W"
for f in "$RUN"/snapshots/policy-*.pt; do
  n=$(basename "$f" .pt); n=$((10#${n#policy-}))
  if [ "$n" -gt "${MIN_UPDATES:--1}" ]; then P="$P,drl:checkpoint=$f,precision=fp32"; fi
done
deepexplore benchmark --planners "$P" --maps ../shared/maps/dungeon-train --offset 5463 --n 100 --workers 2 \
  --json "$OUT/val_dungeon.json"
deepexplore benchmark --planners "$P" --maps generated:10200000-10200199 --n 200 --workers 2 \
  --json "$OUT/val_generated.json"
R=results/2026-12-22-sac-continued/rescore.py
python $R "${LABEL:-sac-over-expit}=$OUT/val_dungeon.json,$OUT/val_generated.json" --warm-planner "$W" \
  --csv "$OUT/v300_scores.csv" --out "$OUT/v300.png"
python $R "${LABEL:-sac-over-expit}=$OUT/val_dungeon.json,$OUT/val_generated.json" --csv "$OUT/v300_scores_vs_compact.csv"
