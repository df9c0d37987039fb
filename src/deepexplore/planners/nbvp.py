"""Receding-horizon next-best-view planner (NBVP; Bircher et al., ICRA 2016) in 2-D.

At every decision NBVP grows an RRT from the robot through known free space
(:mod:`deepexplore.planners.rrt`). A vertex's gain is the unknown area it could see, discounted by
the path length to it, and summed along the branch:
``value(v) = value(parent) + gain(v) * exp(-lam * dist(v))``. The robot executes only the
first edge of the best branch, then plans again; the rest of that branch is remembered and
re-inserted first into the next tree (the receding horizon), so the robot keeps heading for a
good view instead of starting from scratch.

Parameters, with their source (nbvplanner, github.com/ethz-asl/nbvplanner, its RotorS
exploration setup ``interface_nbvp_rotors/resource/exploration.yaml``):

- ``lam = 0.5`` (``nbvp/gain/degressive_coeff``), ``extension = 1.0``
  (``nbvp/tree/extension_range``), ``gain_range = 1.5`` (``nbvp/gain/range``), all per metre
  of that setup; ``initial_iterations = 30`` (``nbvp/tree/initial_iterations``),
  ``cutoff_iterations = 200`` (``nbvp/tree/cuttoff_iterations``), ``zero_gain = 0``
  (``nbvp/gain/zero``); unknown cells gain 1, free and occupied 0 (``nbvp/gain/unmapped``,
  ``free``, ``occupied``).
- Sampling: uniform over the exploration bounds (nbvplanner samples a ball of the bounds'
  diagonal around the root and rejects what leaves the bounds, which is uniform over the
  bounds), here the map's extent, which is the planning frame in the simulator and the
  belief's frame on a robot. Samples whose edge is not known free are rejected and do not
  count as iterations, as in ``RrtTree::iterate``.

Where 2-D forces a choice:

- **Lengths.** nbvplanner's lengths are metres of a MAV with a 1.5 m gain range. Here the
  gain is what our lidar could reveal, so ``gain_range`` is mapped onto the profile's sensor
  range and every other length scales with it: one nbvplanner metre is
  ``sensor_range / gain_range`` cells (53 px small, 33 cells = 13 m large). The discount
  ``lam`` is per such metre, so ``exp(-lam * d)`` keeps its ratio to the gain range; the
  extension range becomes 2/3 of the sensor range, longer than a lattice edge (22 px / 2 m),
  as it must be for the first edge to move the robot to another node.
- **Gain.** Unknown *cells* in a disc instead of voxels in a frustum: the 2-D lidar sees all
  round (no yaw is sampled); a cell counts when a ray of the profile's lidar from the vertex
  reaches it before any occupied cell (nbvplanner's ray shooting, which lets unknown voxels
  through; see :mod:`deepexplore.planners.rrt` for the rays).
- **Graph nodes.** The simulator moves the robot along the informative graph. The RRT stays
  continuous (as in the paper) and its first edge is mapped to the graph: the target is the
  graph node matching the first vertex of the best branch (:func:`~deepexplore.planners.rrt.node_for_point`:
  nearest reachable node in line of sight); where that is the robot's own node (a first edge
  shorter than half a lattice spacing), the next vertex of the branch is used. The planner
  returns the first node of the graph's shortest path to that target (in continuous motion,
  ``far_waypoints``, the target itself). Building the tree over graph nodes instead would turn
  NBVP into a random walk on the lattice with the lattice's directions only.
- **No gain.** nbvplanner shuts down when ``cutoff_iterations`` vertices bring no gain
  ("No gain found, shutting down"), which on a benchmark is a failed run while frontiers are
  left beyond the tree's reach. Here the planner then heads for the nearest frontier node of
  the graph (``stats["fallback"]``), the usual benchmark completion of NBVP; it answers None
  (done) only when no frontier candidate is reachable, like the other planners.

``seed`` seeds the sampler in ``reset``: the same seed gives the same run. ``stats`` counts
decisions, trees grown, vertices added and fallbacks; ``last_tree`` holds the latest tree.
"""

from __future__ import annotations

import numpy as np
from scipy.sparse.csgraph import dijkstra

from deepexplore.planners.base import PlannerView, first_step_towards
from deepexplore.planners.nearest import NearestFrontierPlanner
from deepexplore.planners.rrt import VALUE_BRANCH, Tree, check_positive, grow, node_for_point

#: Upper bound of ``max_samples``: a tree of 10**9 vertices never finishes a decision (the
#: default 4000 is the original's bound; 25x that already takes seconds a decision).
MAX_SAMPLES = 100_000


class NBVPlanner:
    """NBVP in 2-D: the first edge of the best RRT branch, replanned every decision.

    Settings (nbvplanner's names and values; lengths in nbvplanner metres, i.e. units of
    ``sensor_range / gain_range`` cells, see the module docstring): ``lam`` (degressive
    coefficient, per metre), ``extension`` (max edge length), ``gain_range``,
    ``initial_iterations`` (vertices at least), ``cutoff_iterations`` (vertices at most),
    ``zero_gain`` (a branch value must exceed it), ``max_samples`` (samples drawn per tree,
    a guard for the rejection loop; nbvplanner samples until the counter is reached), ``seed``.
    """

    name = "nbvp"

    def __init__(self, lam: float = 0.5, extension: float = 1.0, gain_range: float = 1.5,
                 initial_iterations: int = 30, cutoff_iterations: int = 200, zero_gain: float = 0.0,
                 max_samples: int = 4000, seed: int = 0) -> None:
        check_positive("lam", lam, allow_zero=True)
        check_positive("extension", extension)
        check_positive("gain_range", gain_range)
        check_positive("initial_iterations", initial_iterations, integer=True)
        check_positive("cutoff_iterations", cutoff_iterations, integer=True)
        check_positive("zero_gain", zero_gain, allow_zero=True)
        check_positive("max_samples", max_samples, integer=True)
        if max_samples > MAX_SAMPLES:
            raise ValueError(f"max_samples must be at most MAX_SAMPLES = {MAX_SAMPLES:,} (tree vertices per decision; "
                             f"the default is 4000), got {max_samples!r}")
        if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool) or seed < 0:
            raise ValueError(f"seed must be a whole number >= 0, got {seed!r}")
        if initial_iterations > cutoff_iterations:
            raise ValueError(f"initial_iterations ({initial_iterations}) must be <= cutoff_iterations "
                             f"({cutoff_iterations})")
        self.lam = float(lam)
        self.extension = float(extension)
        self.gain_range = float(gain_range)
        self.initial_iterations = int(initial_iterations)
        self.cutoff_iterations = int(cutoff_iterations)
        self.zero_gain = float(zero_gain)
        self.max_samples = int(max_samples)
        self.seed = int(seed)
        self._fallback = NearestFrontierPlanner()
        self.reset(None)

    def reset(self, sim: PlannerView | None) -> None:
        self.rng = np.random.default_rng(self.seed)
        self._branch = np.zeros((0, 2))  # the remembered rest of the best branch (root side first)
        self._goal: tuple[float, float] | None = None
        self._goal_node: int | None = None
        self.last_tree: Tree | None = None
        self.stats = {"decisions": 0, "trees": 0, "vertices": 0, "fallback": 0}
        self._fallback.reset(sim)

    # ------------------------------------------------------------------ geometry
    def cells_per_metre(self, sim: PlannerView) -> float:
        """Cells of this profile per nbvplanner metre: the gain range is the sensor range."""
        return float(sim.config.sensor_range) / self.gain_range

    def tree(self, sim: PlannerView) -> Tree:
        """Grow this decision's RRT from the robot (seeded with the remembered branch)."""
        u = self.cells_per_metre(sim)
        h, w = sim.belief.shape
        root = (float(sim.position[0]), float(sim.position[1]))
        samples = self.rng.random((self.max_samples, 2)) * np.array([w - 1, h - 1], dtype=np.float64)
        t = grow(sim.belief, root, self._branch, samples, extension=self.extension * u,
                 gain_range=self.gain_range * u, lam=self.lam / u, mode=VALUE_BRANCH,
                 box=(0.0, w - 1.0, 0.0, h - 1.0), max_new=self.cutoff_iterations,
                 min_new=self.initial_iterations, stop_at_gain=True, count_seeds=True,
                 num_rays=int(sim.config.num_rays))
        if t.best >= 0 and t.value[t.best] <= self.zero_gain:
            t = t._replace(best=-1)
        return t

    def goal_node(self, sim: PlannerView) -> int | None:
        """The graph node standing for the best vertex of the last tree (or the fallback's goal)."""
        return self._goal_node

    # ------------------------------------------------------------------ decision
    def plan(self, sim: PlannerView) -> int | None:
        g = sim.graph
        dist, pred = dijkstra(g.adjacency(), directed=True, indices=sim.current, return_predecessors=True)
        if len(sim.frontier_candidates(np.isfinite(dist))) == 0:
            return None
        self.stats["decisions"] += 1
        t = self.tree(sim)
        self.last_tree = t
        self.stats["trees"] += 1
        self.stats["vertices"] += t.n - 1
        target = None
        if t.best >= 0:
            branch = t.branch(t.best)
            # nbvplanner's memorizeBestBranch: every vertex of the best branch but the first,
            # which the robot is about to reach (stored root side first, re-inserted in order).
            self._branch = t.xy[branch[1:]].copy()
            self._goal = tuple(t.xy[t.best])
            self._goal_node = node_for_point(sim, self._goal, dist, exclude=sim.current)
            for v in branch:
                target = node_for_point(sim, tuple(t.xy[v]), dist)
                if target is not None and target != sim.current:
                    break
            if target == sim.current:
                target = self._goal_node
        if target is None or target == sim.current:
            self.stats["fallback"] += 1
            self._branch = np.zeros((0, 2))
            self._goal = None
            found = self._fallback.target(sim)
            if found is None:
                return None
            target = found[0]
            self._goal_node = target
        if sim.far_waypoints:
            return int(target)
        return first_step_towards(pred, sim.current, int(target))
