"""Probe: the rollout planner over the compact policy, with rollouts on *imagined* maps.

The unknown cells of the belief are filled from a random training map (flipped at random),
so the rollouts read the belief and a prior, never the true map. The donors are training
maps (the first 300 of dungeon-train), the maps played are validation maps.

    python results/2026-12-22-belief-rollouts/belief_rollout.py FIRST LAST SAMPLES

plays validation maps FIRST..LAST-1 with the compact policy and with this planner over it.
"""
import copy
import json
import sys
import time

import numpy as np

from deepexplore.maps import GridMap, list_map_specs, load_map
from deepexplore.planners.rollout import RolloutPlanner, _FirstSlot
from deepexplore.sensing import FREE, UNKNOWN
from deepexplore.sim.explorer import reachable_free


def drive(sim, policy, max_steps=300):
    """Drive ``policy`` (a ``drl`` planner, reset on ``sim``) greedily to the end of the episode;
    yield ``(step, decision)`` before each move, ``decision`` None where it kept its waypoint."""
    captured = {}

    def chooser(s, decision):
        captured["d"] = decision
        return decision.slot

    policy.chooser = chooser
    step = 0
    while not sim.done and step < max_steps:
        captured.clear()
        nxt = policy.plan(sim)
        if nxt is None:
            break
        yield step, captured.get("d")
        sim.move_to(nxt)
        step += 1


class BeliefRollout(RolloutPlanner):
    name = "belief-rollout"

    def __init__(self, samples=2, donors=None, seed=0, band=None, **kw):
        super().__init__(**kw)
        self.band = band
        self.flip = True
        self.samples = samples
        self.donors = donors
        self.rng = np.random.default_rng(seed)
        self._cache = None

    def _imagined(self, sim):
        key = (id(sim), sim.steps, sim.position)
        if self._cache is not None and self._cache[0] == key:
            return self._cache[1]
        known = sim.belief != UNKNOWN
        out = []
        for _ in range(self.samples):
            d = self.donors[int(self.rng.integers(len(self.donors)))]
            if self.flip and self.rng.random() < 0.5:
                d = d[::-1]
            if self.flip and self.rng.random() < 0.5:
                d = d[:, ::-1]
            free = np.where(known, sim.belief == FREE, d)
            if self.band is not None:  # imagine only within `band` cells of the known free space
                from scipy.ndimage import distance_transform_edt
                near = distance_transform_edt(sim.belief != FREE) <= self.band
                free &= known | near
            trial = copy.deepcopy(sim, memo={id(sim.map): sim.map})
            trial.map = GridMap(free=free, start=sim.map.start, name="imagined")
            trial.reachable = reachable_free(trial.map, 8 if sim.config.resolution == 1.0 else 4)
            trial.num_reachable = int(trial.reachable.sum())
            trial.known_reachable = int((trial.reachable & (sim.belief == FREE)).sum())
            trial._gt_graph = None
            out.append(trial)
        self._cache = (key, out)
        return out

    def _policy_rollout(self, sim, slot):
        base = self.base
        lengths = []
        for imagined in self._imagined(sim):
            shared = {id(base.policy): base.policy, id(base._forward): base._forward,
                      id(base.chooser): _FirstSlot(slot), id(imagined.map): imagined.map}
            trial = copy.deepcopy(imagined, memo={id(imagined.map): imagined.map})
            lengths.append(self._finish(trial, copy.deepcopy(base, memo=shared)))
        return float(np.mean(lengths))


if __name__ == "__main__":
    from deepexplore.config import SMALL
    from deepexplore.planners import make_planner
    from deepexplore.planners.nearest import NearestFrontierPlanner
    from deepexplore.sim.episode import make_explorer, play_episode
    lo, hi, samples = int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])
    specs = list_map_specs("../shared/maps/dungeon-train")
    donors = [load_map(s).free for s in specs[:300]]
    out = []
    for i in range(lo, hi):
        spec = specs[5463 + i]
        row = {"map": spec}
        for name, planner in [("compact", make_planner("drl:checkpoint=compact,precision=fp32")),
                              ("belief", BeliefRollout(samples=samples, donors=donors, seed=i,
                                                       base="drl:checkpoint=compact,precision=fp32"))]:
            t0 = time.perf_counter()
            sim = make_explorer(load_map(spec), SMALL)
            r = play_episode(sim, planner, fallback=NearestFrontierPlanner())
            row[name] = r.distance_cells if hasattr(r, "distance_cells") else r.distance_m
            row[name + "_s"] = time.perf_counter() - t0
            row[name + "_ok"] = bool(r.success)
        out.append(row)
        print(json.dumps(row), flush=True)
