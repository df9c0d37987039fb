"""Feasibility: rank the policy's slots at decision time with the belief critic's Q (min of the twins)."""
import json, sys, time
import numpy as np, torch
torch.set_num_threads(1)
from deepexplore.policy.checkpoint import load_checkpoint
from deepexplore.policy.network import NetConfig, PolicyNet, QNet
from deepexplore.policy.batch import belief_critic_observation
from deepexplore.graph.observation import to_tensors
from deepexplore.planners.drl import DRLPlanner, load_policy
from deepexplore.rl.train import _episode
run, lams = sys.argv[1], [float(x) for x in sys.argv[2].split(",")]
actor_src = sys.argv[3] if len(sys.argv) > 3 else "compact"
ck = load_checkpoint(f"{run}/checkpoint.pt")
cfg = NetConfig(**ck["net_config"])
critics = []
for key in ("critic1", "critic2"):
    q = QNet(cfg); q.load_state_dict(ck["learner"][key]); q.eval(); critics.append(q)
if actor_src == "run":
    actor = PolicyNet(cfg); actor.load_state_dict(ck["learner"]["actor"]); actor.eval()
else:
    actor = load_policy(actor_src)[0]
specs = json.load(open(f"{run}/eval_baseline.json"))["specs"]
print("updates", ck["counters"]["sac_updates"], "maps", len(specs))
class Rerank:
    def __init__(self, lam): self.lam = lam
    def reset(self, sim): pass
    @torch.inference_mode()
    def __call__(self, sim, decision):
        if self.lam == 0: return decision.greedy_slot
        cobs = to_tensors(belief_critic_observation(decision.obs))
        q = torch.min(critics[0](cobs), critics[1](cobs))[0]
        score = decision.logits + self.lam * q
        return int(torch.argmax(score))
for lam in lams:
    t0 = time.time()
    planner = DRLPlanner.from_policy(actor, chooser=Rerank(lam))
    res = [_episode(s, "small", planner) for s in specs]
    d = np.mean([r.distance_m for r in res]); ok = np.mean([r.success for r in res])
    print(f"lambda {lam}: mean {d:.1f} success {ok:.2f} ({time.time()-t0:.0f} s)", flush=True)
