"""Probe: do rollouts on imagined maps (belief + a donor map's cells where unknown) rank the
policy's top slots as rollouts on the true map do?  Prints one JSON line per decision.

From the repository root, for validation maps FIRST..LAST-1 (offset 5463 of dungeon-train):

    python results/2026-12-22-belief-rollouts/belief_corr.py FIRST LAST SAMPLES [BAND [true]]

The compact policy drives; at every third move where it decides afresh, its 4 best slots are
rolled out on the true map (``true``, the rollout teacher's lengths) and on SAMPLES imagined maps each
(``imag``, their mean). BAND (cells) keeps the imagined cells within that distance of the
known free space, the rest occupied; ``true`` fills the unknown from the map itself instead
of a donor (a control: the true map, but only near what is known).
"""
import json
import sys

sys.path.insert(0, str(__import__("pathlib").Path(__file__).parent))
from belief_rollout import BeliefRollout, drive

from deepexplore.config import SMALL
from deepexplore.maps import list_map_specs, load_map
from deepexplore.planners import make_planner
from deepexplore.planners.rollout import RolloutPlanner, candidate_slots
from deepexplore.sim.episode import make_explorer

specs = list_map_specs("../shared/maps/dungeon-train")
donors = [load_map(s).free for s in specs[:300]]
K = int(sys.argv[3])
BAND = float(sys.argv[4]) if len(sys.argv) > 4 else None
rows = []
for i in range(int(sys.argv[1]), int(sys.argv[2])):
    sim = make_explorer(load_map(specs[5463 + i]), SMALL)
    pol = make_planner("drl:checkpoint=compact,precision=fp32")
    true_r = RolloutPlanner(base="drl:checkpoint=compact,precision=fp32")
    own = len(sys.argv) > 5 and sys.argv[5] == "true"  # the true map itself within the band: a control
    imag = BeliefRollout(samples=K, donors=[sim.map.free] if own else donors, seed=i, band=BAND,
                         base="drl:checkpoint=compact,precision=fp32")
    imag.flip = not own
    for planner in (pol, true_r, imag):
        planner.reset(sim)
    for step, d in drive(sim, pol):
        if d is None or step % 3:
            continue
        slots = candidate_slots(d, 4)
        if len(slots) > 1:
            lt = [true_r._policy_rollout(sim, s) for s in slots]
            li = [imag._policy_rollout(sim, s) for s in slots]
            rows.append({"map": i, "step": step, "slots": slots, "true": lt, "imag": li})
            print(json.dumps(rows[-1]), flush=True)
