"""Probe: does the SAC run's privileged critic rank the policy's top slots as rollouts on the
true map do?  Replays belief_corr.py's states (the compact policy is deterministic) and scores
the same slots with the critics of a SAC checkpoint, min(Q1, Q2); higher Q is better, so its
ranking is compared with -L_true.

    python results/2026-12-22-belief-rollouts/critic_corr.py CORR.jsonl CHECKPOINT.pt
"""
import json
import sys
from pathlib import Path

import numpy as np
import torch
from scipy.stats import spearmanr

from deepexplore.config import SMALL
from deepexplore.graph.observation import CRITIC_KEYS, compact_record
from deepexplore.maps import list_map_specs, load_map
from deepexplore.planners import make_planner
from deepexplore.policy.batch import collate
from deepexplore.policy.network import NetConfig, QNet
from deepexplore.sim.episode import make_explorer

sys.path.insert(0, str(Path(__file__).parent))
from belief_rollout import drive  # noqa: E402  (the probe's driver, beside this script)

rows = [json.loads(line) for line in open(sys.argv[1])]
checkpoint = torch.load(sys.argv[2], weights_only=True, map_location="cpu")
state, px_per_reward = checkpoint["learner"], 1.0 / checkpoint["config"]["reward_distance_scale"]
critics = []
for key in ("critic1", "critic2"):
    width = state[key]["encoder.embed.weight"].shape[1]
    net = QNet(NetConfig(**{**state["net_config"], "input_dim": width}))
    net.load_state_dict(state[key])
    critics.append(net.eval())
wanted = {(r["map"], r["step"]): r for r in rows}
specs = list_map_specs("../shared/maps/dungeon-train")
rank_q, rank_pi, agree_q, gain_q, big, spread = [], [], 0, [], [], []
for i in sorted({r["map"] for r in rows}):
    sim = make_explorer(load_map(specs[5463 + i]), SMALL)
    pol = make_planner("drl:checkpoint=compact,precision=fp32")
    pol.reset(sim)
    for step, d in drive(sim, pol):
        r = wanted.get((i, step))
        if r is not None:
            cobs = compact_record(sim.critic_observation(d.obs))
            with torch.no_grad():
                batch = collate([cobs], CRITIC_KEYS)
                q = torch.min(critics[0](batch), critics[1](batch))[0].numpy()
            slots, t = r["slots"], np.array(r["true"])
            qs = q[slots]
            pi = d.logits.numpy()[slots]
            if np.ptp(t) > 0:
                rank_q.append(spearmanr(qs, -t)[0])
                rank_pi.append(spearmanr(pi, -t)[0])
            agree_q += int(np.argmax(qs) == np.argmin(t))
            spread.append(np.ptp(qs) * px_per_reward)  # in px of path
            if t[0] - t.min() > 20:
                big.append(int(np.argmax(qs) == np.argmin(t)))
            gain_q.append(t[0] - t[int(np.argmax(qs))])
n = len(gain_q)
print(f"{checkpoint['counters']['sac_updates']} updates: {n} of {len(rows)} decisions replayed; "
      f"critic vs -L_true: Spearman {np.nanmean(rank_q):.3f}, "
      f"best slot agrees {agree_q / n:.2f}, acting on it saves {np.mean(gain_q):+.1f} px/decision; "
      f"the policy's own logits vs -L_true: Spearman {np.nanmean(rank_pi):.3f}; where the true gain > 20 px "
      f"the critic finds the best slot {sum(big)} of {len(big)}; spread of Q over the slots, median "
      f"{np.median(spread):.1f} px of path (true lengths: {np.median([np.ptp(r['true']) for r in rows]):.1f})")
