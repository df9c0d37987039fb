"""Monte-Carlo cost-to-go labels: at states of the compact policy, the total path of each of its
4 best slots, each rolled out to the end of the episode on the true map with the policy acting
greedily after the first step (the rollout teacher's lengths, planners/rollout.py).

    python results/2026-12-22-cost-to-go/collect.py OUT.pt --maps A:B [--every 2] [--minutes M]

Maps A..B-1 of dungeon-train's training part (the first 5463 files, never the held-out
validation and test maps). Every ``every``-th fresh decision with at least 2 candidate slots is
labelled. Stored per state: the actor's observation, the privileged critic's observation (the
ground-truth graph) and the belief critic's one (packed, ``weights_only``-loadable), the 4
slots and their path lengths (cells), the map and the step. Written atomically every few maps.
"""
import argparse
import time

import torch

from deepexplore.config import SMALL
from deepexplore.graph.observation import compact_record
from deepexplore.maps import list_map_specs, load_map
from deepexplore.planners import make_planner
from deepexplore.planners.rollout import RolloutPlanner, candidate_slots
from deepexplore.policy.batch import belief_critic_observation
from deepexplore.policy.checkpoint import save_atomic
from deepexplore.rl.buffer import pack_records

BASE = "drl:checkpoint=compact,precision=fp32"
CANDIDATES = 4


def label_map(spec: str, every: int, teacher: RolloutPlanner) -> list[dict]:
    from deepexplore.sim.episode import make_explorer

    sim = make_explorer(load_map(spec), SMALL)
    policy = make_planner(BASE)
    policy.reset(sim)
    teacher.reset(sim)  # its base policy keeps per-episode state that the rollouts copy
    captured: dict = {}

    def chooser(s, decision):
        captured["d"] = decision
        return decision.slot

    policy.chooser = chooser
    out, fresh = [], 0
    while not sim.done and sim.steps < SMALL.max_steps:
        captured.clear()
        nxt = policy.plan(sim)
        if nxt is None:
            break
        d = captured.get("d")
        if d is not None:
            fresh += 1
            slots = candidate_slots(d, CANDIDATES)
            if len(slots) > 1 and fresh % every == 0:
                lengths = [teacher._policy_rollout(sim, s) for s in slots]
                pad = CANDIDATES - len(slots)
                out.append({"obs": d.obs.compact(),
                            "critic_obs": compact_record(sim.critic_observation(d.obs)),
                            "belief_obs": compact_record(belief_critic_observation(d.obs)),
                            "slots": slots + [-1] * pad, "lengths": lengths + [float("nan")] * pad,
                            "step": sim.steps})
        sim.move_to(nxt)
    return out


def save(states: list[dict], maps: list[int], path: str) -> None:
    save_atomic({"format": "deepexplore-cost-to-go-v1", "base": BASE,
                 "obs": pack_records([s["obs"] for s in states]),
                 "critic_obs": pack_records([s["critic_obs"] for s in states]),
                 "belief_obs": pack_records([s["belief_obs"] for s in states]),
                 "slots": torch.tensor([s["slots"] for s in states], dtype=torch.int64),
                 "lengths": torch.tensor([s["lengths"] for s in states], dtype=torch.float64),
                 "map": torch.tensor(maps, dtype=torch.int64),
                 "step": torch.tensor([s["step"] for s in states], dtype=torch.int64)}, path)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("out")
    p.add_argument("--maps", required=True, help="A:B, indices into dungeon-train's training part")
    p.add_argument("--every", type=int, default=2)
    p.add_argument("--minutes", type=float, default=1e9, help="stop after this long (the file keeps what is done)")
    args = p.parse_args()
    a, b = (int(x) for x in args.maps.split(":"))
    specs = list_map_specs("../shared/maps/dungeon-train")[:5463]
    if not 0 <= a < b <= len(specs):
        raise SystemExit(f"--maps {args.maps}: need 0 <= A < B <= {len(specs)}")
    teacher = RolloutPlanner(candidates=CANDIDATES, base=BASE)
    states, maps, t0 = [], [], time.time()
    for i in range(a, b):
        got = label_map(specs[i], args.every, teacher)
        states += got
        maps += [i] * len(got)
        print(f"map {i}: {len(got)} states, {len(states)} in all, {time.time() - t0:.0f} s", flush=True)
        if (i - a) % 5 == 4 or i == b - 1 or time.time() - t0 > 60 * args.minutes:
            save(states, maps, args.out)
        if time.time() - t0 > 60 * args.minutes:
            break


if __name__ == "__main__":
    main()
