"""Rollout workers: play episodes with the current policy and return what the learner needs.

A worker is a plain class, so ``--workers 0`` runs it in the learner's process and Ray runs
the same class as an actor (``ray.remote(RolloutWorker)``).
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import torch

from deepexplore.config import SimConfig
from deepexplore.policy.batch import to_tensors
from deepexplore.rl.buffer import compact_graph as compact
from deepexplore.rl.mappool import MapPool
from deepexplore.sim.env import ExplorationEnv
from deepexplore.sim.explorer import Explorer


def slot_of(obs: dict[str, np.ndarray], node: int) -> int | None:
    """The action slot leading to ``node`` from the current node, or None."""
    cur = int(obs["current"])
    hit = np.nonzero((obs["neighbors"][cur] == node) & obs["neighbor_mask"][cur])[0]
    return int(hit[0]) if len(hit) else None


def policy_slot(policy, obs: dict[str, np.ndarray], greedy: bool, rng: np.random.Generator,
                forbid_stay: bool = True) -> int:
    """The policy's action slot; "stay" (the self-loop) is excluded as in the DRL planner."""
    cur = int(obs["current"])
    with torch.inference_mode():
        logits = policy(to_tensors(obs))[0].float()
        if forbid_stay:
            stay = torch.from_numpy(obs["neighbors"][cur] == cur) & torch.isfinite(logits)
            if (torch.isfinite(logits) & ~stay).any():
                logits = logits.masked_fill(stay, float("-inf"))
    if greedy:
        return int(torch.argmax(logits))
    p = torch.softmax(logits, -1).double().numpy()
    return int(rng.choice(len(p), p=p / p.sum()))


class RolloutWorker:
    def __init__(self, pool: MapPool, sim_config: SimConfig, net_config: dict, teacher: str | None,
                 seed: int, max_steps: int, env_kwargs: dict | None = None, threads: int = 1):
        from deepexplore.policy.network import NetConfig, PolicyNet
        torch.set_num_threads(threads)
        self.pool = pool
        self.specs = pool.specs()
        self.config = sim_config
        self.policy = PolicyNet(NetConfig(**net_config)).eval()
        self.teacher_name = teacher
        self.rng = np.random.default_rng(seed)
        self.max_steps = max_steps
        self.env_kwargs = env_kwargs or {}
        self.version = -1

    def set_weights(self, state_dict: dict, version: int) -> None:
        self.policy.load_state_dict(state_dict)
        self.version = version

    def _teacher(self):
        from deepexplore.planners import make_planner
        return make_planner(self.teacher_name) if self.teacher_name else None

    def dagger_episode(self, beta: float) -> dict[str, Any]:
        """One episode driven by the teacher with probability ``beta`` per step, else by the
        greedy policy; every visited state is labelled with the teacher's choice (DAgger)."""
        t0 = time.perf_counter()
        sim = Explorer(self.pool.sample(self.rng, self.specs), self.config)
        teacher = self._teacher()
        teacher.reset(sim)
        samples, agree = [], 0
        while not sim.done and sim.steps < self.max_steps:
            obs = sim.observation()
            node = teacher.plan(sim)
            if node is None:
                break
            label = slot_of(obs, node)
            if label is None:  # cannot happen for planners honouring the interface
                raise RuntimeError(f"teacher {self.teacher_name} chose node {node}, not a neighbour")
            mine = policy_slot(self.policy, obs, greedy=True, rng=self.rng)
            agree += mine == label
            samples.append((compact(obs), label))
            slot = label if self.rng.random() < beta else mine
            sim.move_to(int(obs["neighbors"][int(obs["current"]), slot]))
        return {"samples": samples, "distance": sim.travel_distance, "steps": sim.steps,
                "explored": sim.explored_ratio, "success": sim.done,
                "agreement": agree / max(1, len(samples)), "seconds": time.perf_counter() - t0,
                "version": self.version}

    def sac_episode(self, critic: str) -> dict[str, Any]:
        """One SAC episode with the stochastic policy; transitions carry the critic's view."""
        from deepexplore.policy.batch import belief_critic_observation
        t0 = time.perf_counter()
        gridmap = self.pool.sample(self.rng, self.specs)
        env = ExplorationEnv(gridmap=gridmap, config=self.config, max_steps=self.max_steps,
                             critic_info=(critic == "ground_truth"), **self.env_kwargs)
        _, info = env.reset(seed=int(self.rng.integers(2**31)))
        obs = info["compact_observation"]
        cobs = info["critic_observation"] if critic == "ground_truth" else belief_critic_observation(obs)
        transitions, ret = [], 0.0
        terminated = truncated = False
        while not (terminated or truncated):
            slot = policy_slot(self.policy, obs, greedy=False, rng=self.rng, forbid_stay=False)
            _, reward, terminated, truncated, info = env.step(slot)
            nobs = info["compact_observation"]
            ncobs = info["critic_observation"] if critic == "ground_truth" else belief_critic_observation(nobs)
            transitions.append({"obs": compact(obs), "critic_obs": compact(cobs), "action": slot,
                                "reward": reward, "next_obs": compact(nobs), "next_critic_obs": compact(ncobs),
                                "done": bool(terminated)})
            ret += reward
            obs, cobs = nobs, ncobs
        sim = env.sim
        return {"transitions": transitions, "return": ret, "distance": sim.travel_distance,
                "steps": sim.steps, "explored": sim.explored_ratio, "success": sim.done,
                "seconds": time.perf_counter() - t0, "version": self.version}
