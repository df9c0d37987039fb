"""The CNN baseline (the paper's Table I row "CNN", its reference chen2019self): a convolutional
network reads images of the belief and picks the next waypoint among candidate frontier nodes.

The observation and the candidates are :mod:`deepexplore.graph.belief_image`'s, the network
:class:`~deepexplore.policy.cnn.CNNPolicy`. Like the frontier planners it decides afresh at
every node (the previous goal is one of its inputs, so it can keep to it; asked between nodes, it
keeps its goal while the goal still sees a frontier) and returns the first
step of the graph path to the chosen node, or the node itself where the robot drives to any
node (``sim.far_waypoints``: the continuous simulator, the robot engine). Where no frontier node
is reachable it returns None, and the episode core's rescue takes over as for every planner.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import torch

from deepexplore.graph.belief_image import belief_image_observation
from deepexplore.planners.base import PlannerView, first_step_towards
from deepexplore.policy.checkpoint import load_policy
from deepexplore.policy.cnn import CNNPolicy, collate_images


@dataclass
class CandidateDecision:
    """One run of the CNN at one state: its observation, the candidate node of each slot, its
    scores (-inf where no candidate), the greedy slot and the slot acted on (the policy's, or a
    DAgger teacher's label)."""

    obs: dict[str, np.ndarray]
    nodes: np.ndarray
    logits: torch.Tensor
    greedy_slot: int
    slot: int

    def node(self, slot: int | None = None) -> int:
        return int(self.nodes[self.slot if slot is None else slot])

    def slot_of(self, node: int) -> int | None:
        """The slot of candidate ``node``, or None where it is not a candidate."""
        hit = np.nonzero(self.nodes == node)[0]
        return int(hit[0]) if len(hit) else None

    def record(self) -> dict[str, np.ndarray]:
        """What a DAgger shard stores of this state."""
        return self.obs


class CNNPlanner:
    """Greedy (or sampled) choices of a trained :class:`CNNPolicy` among the frontier nodes."""

    name = "cnn"

    def __init__(self, checkpoint: str | os.PathLike | None = None, greedy: bool = True, seed: int = 0):
        if not isinstance(greedy, bool):
            raise ValueError(f"greedy must be true or false, got {greedy!r}")
        policy, self.meta = load_policy(checkpoint, architecture="cnn")
        self._setup(policy, greedy, seed, chooser=None)

    @classmethod
    def from_policy(cls, policy: CNNPolicy, greedy: bool = True, seed: int = 0, chooser=None) -> "CNNPlanner":
        """A planner acting with ``policy`` (training's workers and evaluation); ``chooser`` is
        DAgger's hook (``chooser(sim, decision) -> slot``, see ``rl/workers.py``)."""
        planner = cls.__new__(cls)
        planner.meta = {}
        planner._setup(policy, greedy, seed, chooser)
        return planner

    def _setup(self, policy: CNNPolicy, greedy: bool, seed: int, chooser) -> None:
        self.policy = policy.eval()
        self.greedy = greedy
        self.generator = torch.Generator().manual_seed(int(seed))
        self.chooser = chooser
        self._goal_key: int | None = None

    def reset(self, sim: PlannerView) -> None:
        self._goal_key = None
        if self.chooser is not None:
            self.chooser.reset(sim)

    def goal_node(self, sim: PlannerView) -> int | None:
        """The candidate node the last decision chose, or None."""
        if self._goal_key is None:
            return None
        node = int(sim.graph.index_of_key[self._goal_key])
        return node if node >= 0 else None

    def decide(self, sim: PlannerView, dist: np.ndarray) -> CandidateDecision | None:
        """The network's choice among the frontier nodes reachable on the graph (path lengths
        ``dist`` from the robot), or None when there is none."""
        obs, nodes = belief_image_observation(sim, dist, goal=self.goal_node(sim))
        if len(nodes) == 0:
            return None
        with torch.no_grad():
            logits = self.policy(collate_images([obs]))[0]
        greedy_slot = int(torch.argmax(logits))
        slot = greedy_slot if self.greedy else int(torch.multinomial(torch.softmax(logits, -1), 1,
                                                                     generator=self.generator))
        decision = CandidateDecision(obs, nodes, logits, greedy_slot, slot)
        if self.chooser is not None:
            decision.slot = int(self.chooser(sim, decision))
        return decision

    def plan(self, sim: PlannerView) -> int | None:
        dist, pred = sim.graph.shortest_paths(sim.current)
        goal = self.goal_node(sim)
        if goal is not None and not getattr(sim, "at_node", True) and np.isfinite(dist[goal]) and (
                sim.graph.utility[goal] > 0 or sim.graph.visible_frontiers[goal] > 0):
            # Asked mid-edge (the continuous simulator replans on a timer): it was taught to
            # decide at nodes, so it keeps its goal until the next one while the goal still sees
            # a frontier.
            return goal if getattr(sim, "far_waypoints", False) else first_step_towards(pred, sim.current, goal)
        decision = self.decide(sim, dist)
        if decision is None:
            self._goal_key = None
            return None
        goal = decision.node()
        self._goal_key = int(sim.graph.keys[goal])
        return goal if getattr(sim, "far_waypoints", False) else first_step_towards(pred, sim.current, goal)
