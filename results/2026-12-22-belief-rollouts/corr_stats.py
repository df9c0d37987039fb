"""Summarises belief_corr.py's lines: how well imagined rollouts rank the slots that rollouts
on the true map rank.  python corr_stats.py FILE.jsonl ..."""
import json
import sys

import numpy as np
from scipy.stats import spearmanr

for path in sys.argv[1:]:
    rows = [json.loads(line) for line in open(path)]
    rank, agree, true_gain, pick_gain, big, big_found, ratio = [], 0, [], [], 0, 0, []
    for r in rows:
        t, im = np.array(r["true"]), np.array(r["imag"])
        if np.ptp(t) > 0 and np.ptp(im) > 0:
            rank.append(spearmanr(t, im)[0])
        agree += int(np.argmin(t) == np.argmin(im))
        true_gain.append(t[0] - t.min())  # slot 0 is the policy's own choice
        pick_gain.append(t[0] - t[np.argmin(im)])
        ratio.append(im.mean() / t.mean())
        if t[0] - t.min() > 20:
            big += 1
            big_found += int(np.argmin(t) == np.argmin(im))
    chance = np.mean([1 / len(r["slots"]) for r in rows])
    print(f"{path}: {len(rows)} decisions on maps {sorted({r['map'] for r in rows})}; "
          f"Spearman {np.nanmean(rank):.3f}; best slot agrees {agree / len(rows):.2f} (chance {chance:.2f}); "
          f"true gain {np.mean(true_gain):.1f} px/decision, imagined pick {np.mean(pick_gain):+.1f}; "
          f"true gain > 20 px: {big}, found {big_found}; imagined/true length {np.mean(ratio):.2f}")
