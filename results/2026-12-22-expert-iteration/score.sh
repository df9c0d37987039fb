#!/bin/bash
# Scores every snapshot of an expert-iteration run on the 300 validation maps (the rule of
# results/2026-12-22-sac-continued/rescore.py), from the repository root:
#   bash results/2026-12-22-expert-iteration/score.sh runs/expit-run2 OUT_DIR
# MIN_UPDATES=N scores only the snapshots of at least N updates (run 3: 1000).
set -euo pipefail
RUN=${1:?run directory}; OUT=${2:?output directory}
mkdir -p "$OUT"
P="drl:checkpoint=compact,precision=fp32"
for f in "$RUN"/snapshots/policy-*.pt; do
  n=$(basename "$f" .pt); n=$((10#${n#policy-}))
  if [ "$n" -ge "${MIN_UPDATES:-0}" ]; then P="$P,drl:checkpoint=$f,precision=fp32"; fi
done
deepexplore benchmark --planners "$P" --maps ../shared/maps/dungeon-train --offset 5463 --n 100 --workers 2 \
  --json "$OUT/val_dungeon.json"
deepexplore benchmark --planners "$P" --maps generated:10200000-10200199 --n 200 --workers 2 \
  --json "$OUT/val_generated.json"
python results/2026-12-22-sac-continued/rescore.py "expert-iteration=$OUT/val_dungeon.json,$OUT/val_generated.json" \
  --csv "$OUT/v300_scores.csv" --out "$OUT/v300.png" --xlabel "imitation updates"
