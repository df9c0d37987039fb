"""Rollout workers: play episodes with the current policy and return what the learner needs.

A worker is a plain class, so ``--workers 0`` runs it in the learner's process and Ray runs
the same class as an actor (``ray.remote(RolloutWorker)``).
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import torch
from scipy.sparse.csgraph import dijkstra

from deepexplore.config import SimConfig
from deepexplore.graph.rarefaction import SparseGraph
from deepexplore.planners.drl import sparse_observation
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


def sparse_teacher_slot(graph, sg: SparseGraph, goal: int, tolerance: float) -> int | None:
    """The sparse action slot most on the way to the teacher's dense ``goal`` node, or None.

    A teacher plans on the dense graph, the policy of the large profile acts on the rarefied
    one, whose neighbours are up to ``sparse_radius`` away. The label is the sparse neighbour
    ``n`` with the least detour ``d(robot, n) + d(n, goal)`` among those strictly closer to
    the goal than the robot (the rule the oracle uses for its own dense steps); detours
    within one node spacing of the least count as equal, and of those the one nearest the
    goal wins, since the planner commits to the waypoint it picks. None when no neighbour is
    closer to the goal (the robot is at it, or it is unreachable). ``graph`` is the dense
    ``InformativeGraph`` ``sg`` was rarefied from; ``tolerance`` the detour slack (cells).
    """
    cur = sg.current
    slots = np.nonzero(sg.neighbor_mask[cur] & (sg.neighbors[cur] != cur))[0]
    if len(slots) == 0:
        return None
    # Distances *to* the goal: Dijkstra from it on the reversed (directed) dense graph.
    to_goal = dijkstra(graph.adjacency().T.tocsr(), directed=True, indices=int(goal))
    dense = sg.nodes[sg.neighbors[cur, slots]]
    here = to_goal[sg.dense_current]
    closer = np.isfinite(sg.dense_dist[dense]) & (to_goal[dense] < here - 1e-9)
    if not closer.any():
        return None
    detour = np.where(closer, sg.dense_dist[dense] + to_goal[dense], np.inf)
    near_best = detour <= detour.min() + tolerance + 1e-9
    best = np.lexsort((slots, to_goal[dense], ~near_best))[0]
    return int(slots[best])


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
        if self.config.rarefaction:
            return self._sparse_dagger_episode(sim, teacher, beta, t0)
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

    def _sparse_dagger_episode(self, sim: Explorer, teacher, beta: float, t0: float) -> dict[str, Any]:
        """DAgger on the rarefied graph, as the ``drl`` planner of a rarefying profile acts.

        At each decision the policy sees the sparse graph around the robot; the label is the
        sparse neighbour most on the way to the teacher's goal (``sparse_teacher_slot``; the
        goal is the teacher's ``goal_node`` where it has one, else its next step). The chosen
        waypoint (the label with probability ``beta``, else the policy's) is then driven to
        along the dense graph, scanning at every node, and kept until reached or, if it was
        chosen for its utility, until that is gone -- the planner's commitment rule. Where no
        label exists (no sparse neighbour, or none closer to the goal) the teacher's own step
        is taken and nothing is recorded.
        """
        cfg = self.config
        goal_of = getattr(teacher, "goal_node", None)
        samples, agree = [], 0
        while not sim.done and sim.steps < self.max_steps:
            step = teacher.plan(sim)
            if step is None:
                break
            goal = goal_of(sim) if goal_of is not None else None
            goal = step if goal is None or goal == sim.current else goal
            obs, sg = sparse_observation(sim)
            label = sparse_teacher_slot(sim.graph, sg, goal, tolerance=cfg.node_spacing or 0.0)
            if label is None:
                sim.move_to(step)
                continue
            mine = policy_slot(self.policy, obs, greedy=True, rng=self.rng)
            agree += mine == label
            samples.append((compact(obs), label))
            slot = label if self.rng.random() < beta else mine
            waypoint = int(sg.nodes[sg.neighbors[sg.current, slot]])
            for_utility = bool(sim.graph.utility[waypoint] > 0)
            for node in sg.dense_path_to(int(sg.neighbors[sg.current, slot]))[1:]:
                if not sim.graph.is_neighbour(sim.current, int(node)):
                    break  # cannot happen while known free space only grows; re-decide
                sim.move_to(int(node))
                if sim.done or sim.steps >= self.max_steps or (for_utility and not sim.graph.utility[waypoint] > 0):
                    break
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
