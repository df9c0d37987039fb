"""The ground-truth graph the privileged critic reads (paper §IV-C)."""

from __future__ import annotations

import numpy as np

from deepexplore.config import SimConfig
from deepexplore.graph.informative import InformativeGraph
from deepexplore.graph.lattice import LatticeGraph
from deepexplore.graph.observation import GraphObs
from deepexplore.sensing.belief import FREE, ground_truth_belief

#: Node features of a critic observation: x, y, utility (-1 where unexplored), explored flag.
GROUND_TRUTH_FEATURES = 4


class GroundTruthGraph:
    """The informative graph's lattice laid over the whole reachable free space.

    Its structure is fixed per map; only the node features change as the robot explores:
    utility is the informative graph's where the node is explored, -1 where it is not, and an
    explored flag. Node keys match the informative graph's, so every informative node (every
    action) has a counterpart here: anchor nodes the informative graph gained (see
    :mod:`deepexplore.graph.anchors`) are added here too when an observation first meets them.
    """

    def __init__(self, reachable: np.ndarray, start: tuple[int, int], config: SimConfig):
        self.config = config
        self.graph = LatticeGraph(reachable.shape, start, config)
        self._belief = ground_truth_belief(reachable)
        self.graph.rebuild(self._belief)
        self._refresh()

    def _refresh(self) -> None:
        self.neighbors, self.neighbor_mask = self.graph.neighbour_arrays()
        n = self.graph.n
        self.xy = (self.graph.coords[:n] / self.config.coord_scale).astype(np.float32)

    @property
    def n(self) -> int:
        return self.graph.n

    def observation(self, informative: InformativeGraph, current: int, inf_neighbors: np.ndarray,
                    inf_mask: np.ndarray) -> GraphObs:
        """Critic observation for the robot at informative node ``current``."""
        g = self.graph
        ni = informative.n
        inf_keys = informative.keys[:ni]
        gt_index = g.index_of_key[inf_keys]
        if (gt_index < 0).any():
            cells = informative.coords[:ni][gt_index < 0]
            # An anchor lies in known free space, so in true free space; the robot's graph may
            # have reached it through a diagonal gap the reachable area leaves out.
            self._belief[cells[:, 1], cells[:, 0]] = FREE
            g.add_anchors(self._belief, cells)
            self._refresh()
            gt_index = g.index_of_key[inf_keys]
        n = g.n
        utility = np.full(n, -1.0, dtype=np.float32)
        explored = np.zeros(n, dtype=np.float32)
        utility[gt_index] = informative.utility[:ni] / self.config.utility_scale
        explored[gt_index] = 1.0
        feats = np.concatenate([self.xy, utility[:, None], explored[:, None]], axis=1)
        slots = inf_neighbors[current]
        return GraphObs(node_features=feats, neighbors=self.neighbors.copy(), neighbor_mask=self.neighbor_mask.copy(),
                        current=gt_index[current],
                        action_nodes=np.where(inf_mask[current], gt_index[slots], 0).astype(np.int64),
                        action_mask=inf_mask[current].copy())
