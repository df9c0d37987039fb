"""What the planners read on a robot: :class:`BeliefState` (the belief, frontiers, graph and
robot node, built from the robot's own grid and nothing of the ground truth) and the informative
graph the engine keeps in it, which remembers one call's shortest paths.
"""

from __future__ import annotations

import numpy as np

from deepexplore.config import SimConfig
from deepexplore.graph.informative import InformativeGraph
from deepexplore.sensing.frontiers import FrontierMap
from deepexplore.sim.explorer import Explorer


class BeliefState:
    """What a planner reads, built from the robot's belief alone (no map, no ground truth).

    The fields planners use of the simulator (``graph``, ``current``, ``position``, ``belief``,
    ``frontiers``, ``config``, ``far_waypoints``, ``known_reachable``, ``at_node``) and its
    methods, which are :class:`~deepexplore.sim.explorer.Explorer`'s own functions (shared,
    not copied: they read nothing but these fields). ``far_waypoints`` is True: the robot's
    navigation stack drives to any reachable node.
    """

    far_waypoints = True

    @property
    def ground_truth(self):
        # AttributeError, so that hasattr() reads "no such door", with a message for whoever tries.
        raise AttributeError("a robot's belief state has no ground truth: only the simulator's Explorer "
                             "has one, for privileged planners (oracle, rollout); plan with a belief-only planner")

    frontier_candidates = Explorer.frontier_candidates
    neighbour_nodes = Explorer.neighbour_nodes
    observation = Explorer.observation
    exhausted = Explorer.exhausted
    known_free = Explorer.known_free

    def __init__(self, config: SimConfig, belief: np.ndarray, frontiers: FrontierMap,
                 graph: InformativeGraph) -> None:
        self.config = config
        self.belief = belief
        self.frontiers = frontiers
        self.graph = graph
        self.current = 0
        self.position = (0, 0)
        self.at_node = True
        self.known_reachable = 0

    @property
    def shape(self) -> tuple[int, int]:
        return self.belief.shape  # type: ignore[return-value]

    @property
    def cell_size_m(self) -> float:
        return float(self.config.resolution)


class _Graph(InformativeGraph):
    """The informative graph with one call's shortest paths kept: the planner and the engine's
    path both ask for them from the robot's node, and edges change only in ``update``.
    The arrays returned are shared; callers read them."""

    _paths: tuple[int, np.ndarray, np.ndarray] | None = None

    def update(self, belief: np.ndarray, box) -> np.ndarray:
        self._paths = None
        return super().update(belief, box)

    def add_anchors(self, belief: np.ndarray, cells: np.ndarray) -> np.ndarray:
        self._paths = None
        return super().add_anchors(belief, cells)

    def rebuild(self, belief: np.ndarray) -> None:
        super().rebuild(belief)
        self._paths = None

    def shortest_paths(self, source: int) -> tuple[np.ndarray, np.ndarray]:
        if self._paths is None or self._paths[0] != source:
            self._paths = (int(source), *super().shortest_paths(source))
        return self._paths[1], self._paths[2]
