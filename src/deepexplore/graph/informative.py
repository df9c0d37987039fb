"""The informative graph (paper §IV-B): the collision-free graph plus utility and guidepost."""

from __future__ import annotations

import numpy as np

from deepexplore.config import SimConfig
from deepexplore.graph import kernels
from deepexplore.graph.lattice import Box, LatticeGraph
from deepexplore.sensing.frontiers import FrontierMap

#: Columns of a policy observation's ``node_features``. The first four are the paper's node
#: (x, y, utility u, guidepost g); the fifth and sixth are ours. A network reads the first
#: ``NetConfig.input_dim`` of them, so models trained on fewer features run unchanged.
#:
#: - ``path_distance``, the graph path length from the robot's node. The teacher planners
#:   rank frontier nodes by path length, which a 6-layer neighbour-attention encoder can only
#:   estimate from the coordinates; behaviour cloning disagreed with its teacher on 12-15 % of
#:   the states without it.
#: - ``frontier_cost_to_go``, each node's least cost to a frontier candidate under the
#:   cost-utility trade-off of explore_lite (:data:`COST_PER_FRONTIER_CELL`): path length
#:   to the candidate minus the candidate's visible frontier length over that trade-off. A
#:   policy chooses among the robot's neighbours; which neighbour leads to the best frontier
#:   of the whole graph is a global question that neighbour attention over the rarefied graph
#:   answered for only 88-93 % of the states of a utility teacher (and 25-53 % of a
#:   hierarchical one). With the field, the next step towards that frontier is the neighbour
#:   with the least edge + cost-to-go; the policy still weighs it against everything else it
#:   reads.
NODE_FEATURES: tuple[str, ...] = ("x", "y", "utility", "guidepost", "path_distance", "frontier_cost_to_go")
#: Path lengths are divided by ``coord_scale`` like the coordinates and capped here (4 map
#: widths); nodes the robot cannot reach get the cap. The cost-to-go is clipped to
#: [-cap, cap], and is the cap where no candidate is reachable.
PATH_DISTANCE_CAP = 4.0
#: Path length (in cells or pixels) that one cell of visible frontier is worth in the
#: cost-to-go feature: explore_lite's default potential_scale 3 against gain_scale 1, the
#: ``utility`` planner's.
COST_PER_FRONTIER_CELL = 3.0
#: The coordinate box of the small profile's 640 x 480 maps in feature units (x / 640,
#: y / 640). The large profile's 130 m x 100 m floors (325 x 250 cells / 400) fit inside it.
COORD_BOX: tuple[float, float] = (1.0, 0.75)


def shift_range(xy: np.ndarray, box: tuple[float, float] = COORD_BOX) -> tuple[np.ndarray, np.ndarray]:
    """``(low, high)`` (each (2,)): the translations of the feature coordinates ``xy`` (N, 2)
    that keep every node inside ``box``; both are 0 along an axis the graph already spans.

    Training (``--augment-shift``) draws offsets from this range, so that a model that only
    ever saw small floors near the origin has seen every part of the box; the ``drl``
    planner's shift ensemble averages over offsets from it.
    """
    lo, hi = xy.min(axis=0), xy.max(axis=0)
    return -np.maximum(lo, 0.0), np.maximum(np.asarray(box, dtype=np.float64) - hi, 0.0)


def frontier_candidates(graph: InformativeGraph, current: int, reachable: np.ndarray | None = None) -> np.ndarray:
    """Nodes worth going to: utility > 0, else (to finish off) any node still seeing a frontier.

    The fallback matters only at the very end, when the last few unknown pockets are seen by
    fewer frontier blocks than the utility threshold but the done criterion is not yet met.
    ``reachable`` (a node mask) restricts both tiers, so that unreachable utility never hides
    reachable frontiers. The robot's own node (``current``) is never a candidate.
    """
    ok = np.ones(graph.n, dtype=bool) if reachable is None else np.asarray(reachable, dtype=bool).copy()
    ok[current] = False
    cand = ok & (graph.utility[: graph.n] > 0)
    if not cand.any():
        cand = ok & (graph.visible_frontiers[: graph.n] > 0)
    return np.nonzero(cand)[0]


def frontier_gain(graph: InformativeGraph, nodes: np.ndarray) -> np.ndarray:
    """Frontier blocks that ``nodes`` see: their utility, or where that is 0 (the finishing
    tier of :func:`frontier_candidates`) every visible frontier block."""
    u = graph.utility[nodes]
    return np.where(u > 0, u, graph.visible_frontiers[nodes])


def frontier_cost_to_go(graph: InformativeGraph, current: int, reachable: np.ndarray) -> np.ndarray:
    """(n,) every node's least ``d(node, c) - gain_c * frontier_block / COST_PER_FRONTIER_CELL``
    over the frontier candidates c that the robot at ``current`` can reach (``reachable``);
    inf where there is none. Lengths in cells (pixels on the small profile)."""
    cand = frontier_candidates(graph, current, reachable)
    start = np.full(graph.n, np.inf)
    start[cand] = -frontier_gain(graph, cand).astype(np.float64) * graph.config.frontier_block / COST_PER_FRONTIER_CELL
    return graph.cost_to_go(start)


def node_features(coords: np.ndarray, utility: np.ndarray, visited: np.ndarray, path_length: np.ndarray,
                  config: SimConfig, cost_to_go: np.ndarray) -> np.ndarray:
    """(N, 6) float32 policy features of N nodes (see :data:`NODE_FEATURES`), normalised."""
    feats = np.empty((len(coords), len(NODE_FEATURES)), dtype=np.float32)
    feats[:, :2] = coords / config.coord_scale
    feats[:, 2] = utility / config.utility_scale
    feats[:, 3] = visited
    feats[:, 4] = np.minimum(np.asarray(path_length, dtype=np.float64) / config.coord_scale, PATH_DISTANCE_CAP)
    feats[:, 5] = np.clip(np.asarray(cost_to_go, dtype=np.float64) / config.coord_scale, -PATH_DISTANCE_CAP,
                          PATH_DISTANCE_CAP)  # inf (nothing reachable) -> the cap
    return feats


class InformativeGraph(LatticeGraph):
    """``LatticeGraph`` over the belief, with per-node utility and a visited flag (guidepost).

    Utility is a pure function of the belief and the frontiers, so the incremental update only
    recomputes nodes within utility range of the changed box -- the only ones whose frontier
    set or line of sight can have changed.

    ``update_all(..., defer=True)`` only marks those nodes; the utilities are computed when
    ``utility`` or ``visible_frontiers`` is next read (or at :meth:`flush_utility`), once for
    all the scans since. Nodes are never removed and utility depends on nothing but the
    current belief and frontiers, so the values are exactly those of computing after every
    scan. The continuous simulator scans in every cell it drives through, several times per
    replanning step, from positions one cell apart, whose dirty sets nearly coincide: on a
    150 m forest the per-scan utility update was ~20 ms, most of a replanning step.
    """

    def __init__(self, shape: tuple[int, int], start: tuple[int, int], config: SimConfig):
        super().__init__(shape, start, config)
        self.config = config
        self._utility = np.zeros(self.coords.shape[0], dtype=np.int64)
        self._visible_frontiers = np.zeros(self.coords.shape[0], dtype=np.int64)
        self._utility_pending = np.zeros(self.coords.shape[0], dtype=np.bool_)
        self._pending_sources: tuple[np.ndarray, FrontierMap] | None = None
        self.visited_keys = np.zeros(self.num_keys, dtype=np.bool_)
        self.visited_keys[self.extra_key] = True

    def _grow(self, need: int) -> None:
        super()._grow(need)
        for name in ("_utility", "_visible_frontiers", "_utility_pending"):
            old = getattr(self, name, None)
            if old is not None and old.shape[0] < self.coords.shape[0]:
                arr = np.zeros(self.coords.shape[0], dtype=old.dtype)
                arr[: len(old)] = old
                setattr(self, name, arr)

    @property
    def utility(self) -> np.ndarray:
        """Frontier blocks in line of sight within utility range (0 below the threshold), per node."""
        if self._pending_sources is not None:
            self.flush_utility()
        return self._utility

    @property
    def visible_frontiers(self) -> np.ndarray:
        """The same count before the threshold (see ``kernels.node_utility``)."""
        if self._pending_sources is not None:
            self.flush_utility()
        return self._visible_frontiers

    def update_all(self, belief: np.ndarray, frontiers: FrontierMap, box: Box, defer: bool = False) -> np.ndarray:
        """Incremental update of nodes, edges and utility after a scan changed ``box``."""
        new = self.update(belief, box)
        self._grow(self.n)
        margin = int(np.ceil(self.config.utility_range)) + 2 * frontiers.block + 1
        x0, x1, y0, y1 = box
        c = self.coords[: self.n]
        dirty = ((c[:, 0] >= x0 - margin) & (c[:, 0] <= x1 + margin)
                 & (c[:, 1] >= y0 - margin) & (c[:, 1] <= y1 + margin))
        if defer:
            self._utility_pending[: self.n] |= dirty
            self._pending_sources = (belief, frontiers)
        else:
            if self._pending_sources is not None:
                dirty |= self._utility_pending[: self.n]
            self._compute_utility(belief, frontiers, np.nonzero(dirty)[0])
        return new

    def add_anchors_all(self, belief: np.ndarray, frontiers: FrontierMap, cells: np.ndarray) -> np.ndarray:
        """``add_anchors`` plus the new nodes' utilities (no other node's utility depends on them)."""
        new = self.add_anchors(belief, cells)
        self._grow(self.n)
        if len(new):
            if self._pending_sources is not None:
                self._utility_pending[new] = True
            else:
                self._compute_utility(belief, frontiers, new)
        return new

    def flush_utility(self) -> None:
        """Compute the utilities that deferred updates left pending (a no-op when none are)."""
        if self._pending_sources is None:
            return
        belief, frontiers = self._pending_sources
        self._compute_utility(belief, frontiers, np.nonzero(self._utility_pending[: self.n])[0])

    def rebuild_all(self, belief: np.ndarray, frontiers: FrontierMap) -> None:
        """Recompute the whole graph and every utility from scratch."""
        self.rebuild(belief)
        self._grow(self.n)
        self._compute_utility(belief, frontiers, np.arange(self.n))

    def _compute_utility(self, belief, frontiers: FrontierMap, rows: np.ndarray) -> None:
        kernels.node_utility(belief, frontiers.frontier, frontiers.block, self.coords, self.keys,
                             self.visited_keys, rows,
                             float(self.config.utility_range), int(self.config.utility_threshold),
                             self._utility, self._visible_frontiers)
        self._utility_pending[:] = False
        self._pending_sources = None

    def mark_visited(self, index: int) -> None:
        """Set the guidepost of node ``index``; its utility drops to zero."""
        # No flush needed: a pending node that is visited computes to zero anyway.
        self.visited_keys[self.keys[index]] = True
        self._utility[index] = 0
        self._visible_frontiers[index] = 0

    @property
    def visited(self) -> np.ndarray:
        return self.visited_keys[self.keys[: self.n]]

    def state_by_key(self) -> dict:
        """A canonical, order-free view (for comparing an incremental graph with a rebuild)."""
        n = self.n
        return {
            "nodes": dict(zip(self.keys[:n].tolist(), map(tuple, self.coords[:n].tolist()), strict=True)),
            "edges": self.edge_set_by_key(),
            "utility": dict(zip(self.keys[:n].tolist(), self.utility[:n].tolist(), strict=True)),
            "visible": dict(zip(self.keys[:n].tolist(), self.visible_frontiers[:n].tolist(), strict=True)),
        }
