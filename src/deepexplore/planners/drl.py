"""The learned planner: the attention policy choosing the next neighbour node."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch

from deepexplore.planners.base import first_step_towards
from deepexplore.planners.nearest import NearestFrontierPlanner
from deepexplore.sim.explorer import Explorer


def load_policy(checkpoint: str | os.PathLike | None = None):
    """A ``PolicyNet`` (eval mode) and its metadata from a policy or run checkpoint."""
    from deepexplore.policy.network import NetConfig, PolicyNet
    from deepexplore.rl.checkpoint import POLICY_FORMAT, RUN_FORMAT, CheckpointError, default_policy_path, \
        load_checkpoint

    path = Path(checkpoint) if checkpoint is not None else default_policy_path()
    if checkpoint is None and not path.is_file():
        raise FileNotFoundError(f"no shipped model at {path}; train one with `deepexplore train` and pass "
                                "--checkpoint runs/NAME/policy.pt")
    ckpt = load_checkpoint(path)
    if ckpt["format"] == POLICY_FORMAT:
        state, net_cfg = ckpt["policy"], ckpt["net_config"]
    elif ckpt["format"] == RUN_FORMAT:
        state, net_cfg = ckpt["actor"], ckpt["net_config"]
    else:
        raise CheckpointError(f"checkpoint {path} has unknown format {ckpt['format']!r}")
    net = PolicyNet(NetConfig(**net_cfg))
    try:
        net.load_state_dict(state)
    except RuntimeError as e:
        raise CheckpointError(f"checkpoint {path} does not match the policy network: {e}") from e
    net.eval()
    return net, ckpt.get("meta", {})


class DRLPlanner:
    """Greedy (or sampled) decisions of a trained policy on the informative graph.

    Two guards keep a learned policy from wasting an episode, and the second is counted in
    ``guard_fired``: "stay" (the self-loop) is never chosen, since a second scan from the same
    spot sees nothing new; and a loop -- returning to a node with exactly the knowledge the
    robot had when it last left it, so the cycle gained nothing -- hands control to the
    nearest-frontier planner until the robot reaches the frontier node it chose (as the
    authors' ROS planner does). Walking back through visited nodes towards new frontiers does
    not trigger it: the map has grown since those nodes were last left.
    """

    name = "drl"

    def __init__(self, checkpoint: str | os.PathLike | None = None, greedy: bool = True, seed: int = 0,
                 threads: int | None = 1):
        if threads is not None:
            torch.set_num_threads(threads)
        self.policy, self.meta = load_policy(checkpoint)
        self.greedy = greedy
        self.rng = np.random.default_rng(seed)
        self._fallback = NearestFrontierPlanner()

    @classmethod
    def from_policy(cls, policy, greedy: bool = True, seed: int = 0) -> "DRLPlanner":
        """Wrap an in-memory ``PolicyNet`` (used by training's evaluation)."""
        self = cls.__new__(cls)
        self.policy, self.meta = policy, {}
        self.greedy = greedy
        self.rng = np.random.default_rng(seed)
        self._fallback = NearestFrontierPlanner()
        return self

    def reset(self, sim: Explorer) -> None:
        self.guard_fired = 0
        self._known_when_left: dict[int, int] = {}
        self._rescue_key: int | None = None  # frontier node the fallback is driving to

    def _continue_rescue(self, sim: Explorer) -> int | None:
        """The next fallback step towards the kept frontier node, or None once it is over."""
        g = sim.graph
        idx = int(g.index_of_key[self._rescue_key])
        if idx != sim.current and (g.utility[idx] > 0 or g.visible_frontiers[idx] > 0):
            dist, pred = g.shortest_paths(sim.current)
            if np.isfinite(dist[idx]):
                return first_step_towards(pred, sim.current, idx)
        self._rescue_key = None  # arrived, or nothing left to see there: the policy resumes
        return None

    def _start_rescue(self, sim: Explorer) -> int | None:
        found = self._fallback.target(sim)
        if found is None:
            return None
        target, pred = found
        self._rescue_key = int(sim.graph.keys[target])
        return first_step_towards(pred, sim.current, target)

    @torch.inference_mode()
    def plan(self, sim: Explorer) -> int | None:
        if sim.exhausted and not (sim.graph.visible_frontiers[: sim.graph.n] > 0).any():
            return None
        if self._rescue_key is not None:
            step = self._continue_rescue(sim)
            if step is not None:
                return step
        obs = sim.observation()
        cur = int(obs["current"])
        from deepexplore.policy.batch import to_tensors
        logits = self.policy(to_tensors(obs))[0].float().clone()
        nbrs = obs["neighbors"][cur]
        logits[torch.from_numpy(nbrs == cur)] = float("-inf")
        if not torch.isfinite(logits).any():
            return self._fallback.plan(sim)
        if self.greedy:
            slot = int(torch.argmax(logits))
        else:
            p = torch.softmax(logits, -1).double().numpy()
            slot = int(self.rng.choice(len(p), p=p / p.sum()))
        target = int(nbrs[slot])
        key = int(sim.graph.keys[target])
        if self._known_when_left.get(key) == sim.known_reachable:
            self.guard_fired += 1
            fb = self._start_rescue(sim)
            target = fb if fb is not None else target
        self._known_when_left[int(sim.graph.keys[cur])] = sim.known_reachable
        return target
