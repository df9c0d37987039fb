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
from deepexplore.graph.observation import GraphObs, compact_record
from deepexplore.graph.rarefaction import SparseGraph
from deepexplore.online.closedloop import run_episode
from deepexplore.planners import make_planner
from deepexplore.planners.cnn import CandidateDecision, CNNPlanner
from deepexplore.planners.drl import Decision, DRLPlanner
from deepexplore.policy.batch import belief_critic_observation
from deepexplore.policy.checkpoint import build_network
from deepexplore.policy.cnn import CNNPolicy
from deepexplore.rl.mappool import MapPool
from deepexplore.runtime import configure_allocator
from deepexplore.sim.env import ExplorationEnv
from deepexplore.sim.explorer import Explorer


def slot_of(obs: GraphObs, node: int) -> int | None:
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


def planner_for(policy, chooser=None, greedy: bool = True, seed: int = 0):
    """The planner that acts with ``policy``: ``cnn`` for the CNN, ``drl`` for the attention network."""
    if isinstance(policy, CNNPolicy):
        return CNNPlanner.from_policy(policy, greedy=greedy, seed=seed, chooser=chooser)
    return DRLPlanner.from_policy(policy, greedy=greedy, seed=seed, chooser=chooser)


def is_policy_teacher(teacher) -> bool:
    """Whether ``teacher`` (a built planner) is a trained policy, i.e. DAgger is distillation."""
    return isinstance(teacher, DRLPlanner)


class DaggerChooser:
    """The DAgger hook of :class:`~deepexplore.planners.drl.DRLPlanner`: at every fresh
    decision the teacher labels the state and, with probability ``beta``, its label is acted
    on instead of the policy's greedy slot (DAgger's mixture policy).

    A planner teacher's label is the slot leading to its next node on the dense graph, or on a
    rarefied graph the sparse neighbour most on the way to its goal
    (:func:`sparse_teacher_slot`; the goal is the teacher's ``goal_node`` where it has one,
    else its next step); for the CNN planner (a :class:`CandidateDecision`) the slot of the
    teacher's goal among the candidate frontier nodes. Where no label exists (the teacher sees
    nothing left, no sparse neighbour is closer to its goal, or its goal is not among the CNN's
    candidates) the policy acts and nothing is recorded. A teacher that
    keeps waypoints between decisions and can drop them (``release()``: a policy, or a rollout
    planner over one) is released first, so its label is a fresh decision at the student's
    state, not the rest of a plan made at a state the student has left. A teacher that grades
    the slots as well (``slot_targets(obs, label)``: the rollout planner's re-weighted base
    policy, one-hot where it has none) gives each sample that target, ``(obs, label, probs)``.

    A policy teacher (distillation: a ``drl`` planner loaded from a checkpoint) scores the
    student's own observation, dense or sparse alike (``DRLPlanner.slot_logits``: its network,
    "stay" excluded, its shift ensemble if it has one); the label is its greedy slot and the
    sample also keeps its probabilities over the slots, ``(obs, label, probs)``, which the
    imitation loss then matches (``rl/imitation.py``). Only its network is asked: its acting
    rules (rescue, commitment, loop guard) stay the student planner's, as at deployment.
    """

    def __init__(self, teacher, beta: float, rng: np.random.Generator, tolerance: float):
        self.teacher = teacher
        self.beta = beta
        self.rng = rng
        self.tolerance = tolerance
        self.samples: list[tuple[dict, int]] = []
        self.agree = 0

    def reset(self, sim: Explorer) -> None:
        """A new episode: the planner resets its chooser, which resets the teacher."""
        self.teacher.reset(sim)

    def teach(self, decision: Decision) -> tuple[int, np.ndarray]:
        """A policy teacher's (greedy slot, probabilities (K,) float32) on the decision's observation."""
        probs = torch.softmax(self.teacher.slot_logits(decision.obs), dim=-1)
        return int(torch.argmax(probs)), probs.numpy().astype(np.float32)

    def label(self, sim: Explorer, decision: Decision) -> int | None:
        release = getattr(self.teacher, "release", None)
        if release is not None:  # a teacher that keeps waypoints: decide afresh at the student's state
            release()
        step = self.teacher.plan(sim)
        if step is None:
            return None
        if isinstance(decision, CandidateDecision):  # the CNN's candidates: the teacher's goal, if one
            goal_of = getattr(self.teacher, "goal_node", None)
            goal = goal_of(sim) if goal_of is not None else None
            return decision.slot_of(step if goal is None else goal)
        if decision.sparse is None:
            label = slot_of(decision.obs, step)
            if label is None:  # cannot happen for planners honouring the interface
                raise RuntimeError(f"teacher {self.teacher.name} chose node {step}, not a neighbour")
            return label
        goal_of = getattr(self.teacher, "goal_node", None)
        goal = goal_of(sim) if goal_of is not None else None
        goal = step if goal is None or goal == sim.current else goal
        return sparse_teacher_slot(sim.graph, decision.sparse, goal, self.tolerance)

    def __call__(self, sim: Explorer, decision: Decision) -> int:
        if is_policy_teacher(self.teacher):
            label, probs = self.teach(decision)
            self.samples.append((decision.record(), label, probs))
        else:
            label = self.label(sim, decision)
            if label is None:
                return decision.slot
            targets = getattr(self.teacher, "slot_targets", None)
            if targets is None:
                self.samples.append((decision.record(), label))
            else:  # a teacher that grades the slots (a rollout planner): its soft target too
                self.samples.append((decision.record(), label, targets(decision.obs, label)))
        self.agree += decision.greedy_slot == label
        return label if self.rng.random() < self.beta else decision.greedy_slot


class RolloutWorker:
    def __init__(self, pool: MapPool, sim_config: SimConfig, net_config: dict, teacher: str | None,
                 seed: int, max_steps: int, env_kwargs: dict | None = None, threads: int = 1,
                 motion: str | None = None):
        torch.set_num_threads(threads)
        configure_allocator()  # a Ray actor is its own process
        self.pool = pool
        self.specs = pool.specs()
        self.config = sim_config
        self.policy = build_network(net_config).eval()
        self.teacher_name = teacher
        self._policy_teacher: DRLPlanner | None = None  # a distillation teacher, loaded once
        self.rng = np.random.default_rng(seed)
        self.max_steps = max_steps
        self.env_kwargs = env_kwargs or {}
        self.motion = motion  # of DAgger's episodes; None: the profile's default (run_episode)
        self.version = -1

    def set_weights(self, state_dict: dict, version: int) -> None:
        self.policy.load_state_dict(state_dict)
        self.version = version

    def _teacher(self):
        """The teacher, built once per worker (a policy teacher loads its checkpoint once)."""
        if not self.teacher_name:
            raise ValueError("DAgger needs a teacher planner (--teacher)")
        if self._policy_teacher is not None:
            return self._policy_teacher
        teacher = make_planner(self.teacher_name)
        if is_policy_teacher(teacher):
            self._policy_teacher = teacher
        return teacher

    def dagger_episode(self, beta: float) -> dict[str, Any]:
        """One DAgger episode: the ``drl`` planner with this worker's policy, played as the
        benchmark plays it (the profile's motion, every acting rule), with the teacher's label
        acted on with probability ``beta`` at each decision (:class:`DaggerChooser`); every
        labelled state is a sample."""
        t0 = time.perf_counter()
        gridmap = self.pool.sample(self.rng, self.specs)
        chooser = DaggerChooser(self._teacher(), beta, self.rng, tolerance=self.config.node_spacing or 0.0)
        planner = planner_for(self.policy, chooser=chooser)
        result = run_episode(gridmap, planner, self.config, self.motion, max_steps=self.max_steps)
        return {"samples": chooser.samples, "distance": result.distance_m, "steps": result.decisions,
                "explored": result.explored, "success": result.success,
                "agreement": chooser.agree / max(1, len(chooser.samples)), "seconds": time.perf_counter() - t0,
                "version": self.version}

    def sac_episode(self, critic: str) -> dict[str, Any]:
        """One SAC episode: the ``drl`` planner with this worker's policy, sampling its slots,
        steps the env through the benchmark's decision path (``env.decide``: every acting rule
        of the planner, then the rescue; the transition's action is the slot of the node moved
        to, in the observation it was taken in); transitions carry the critic's view."""
        t0 = time.perf_counter()
        gridmap = self.pool.sample(self.rng, self.specs)
        env = ExplorationEnv(gridmap=gridmap, config=self.config, max_steps=self.max_steps,
                             critic_info=(critic == "ground_truth"), **self.env_kwargs)
        _, info = env.reset(seed=int(self.rng.integers(2**31)))
        planner = DRLPlanner.from_policy(self.policy, greedy=False, seed=int(self.rng.integers(2**31)),
                                         rarefaction=False)
        planner.reset(env.sim)
        obs = info["compact_observation"]
        cobs = info["critic_observation"] if critic == "ground_truth" else belief_critic_observation(obs)
        transitions, ret = [], 0.0
        terminated = truncated = False
        while not (terminated or truncated):
            nodes_before = env.sim.graph.n
            slot = env.decide(planner)  # the benchmark's decision path: the planner, then the rescue
            if slot is None:  # nothing the robot can reach is left: the episode ends here
                break
            if env.sim.graph.n != nodes_before:  # the rescue laid anchors: the state acted in
                _, info = env.observe()
                obs = info["compact_observation"]
                cobs = info["critic_observation"] if critic == "ground_truth" else belief_critic_observation(obs)
            _, reward, terminated, truncated, info = env.step(slot)
            nobs = info["compact_observation"]
            ncobs = info["critic_observation"] if critic == "ground_truth" else belief_critic_observation(nobs)
            transitions.append({"obs": obs.compact(), "critic_obs": compact_record(cobs), "action": slot,
                                "reward": reward, "next_obs": nobs.compact(), "next_critic_obs": compact_record(ncobs),
                                "done": bool(terminated)})
            ret += reward
            obs, cobs = nobs, ncobs
        sim = env.sim
        decisions, fallback_decisions = env.decisions
        return {"transitions": transitions, "return": ret, "distance": sim.travel_distance,
                "steps": sim.steps, "decisions": decisions, "fallback_decisions": fallback_decisions,
                "explored": sim.explored_ratio, "success": sim.done,
                "seconds": time.perf_counter() - t0, "version": self.version}
