"""Dual-stage viewpoint planner (DSVP; Zhu et al., IROS 2021) in 2-D.

DSVP alternates two stages:

- **Exploration stage.** A *dynamically expanding* RRT inside a local box around the robot:
  the previous tree, pruned to the new box and re-attached (``Drrt::pruneTree``), seeds the
  new one, which then grows by random samples; a quarter of them (``rand() > 0.75``) are
  drawn near one of the three local frontier points closest to the last exploration
  direction (``getThreeLocalFrontierPoint``, ``generateRrtNodeToLocalFrontier``), the rest
  uniformly in the box. Each vertex's gain is its visible unknown area
  (:func:`~deepexplore.planners.rrt.visible_unknown`, DSVP's ``Drrt::gain``), zeroed below
  ``min_gain``; the goal is the vertex of largest ``gain * exp(-lam * d)``, d its tree
  distance from the robot. The robot drives to that goal (DSVP hands the whole path to its
  navigation) and plans again when it gets there.
- **Relocation stage.** When the local tree finds no gain, DSVP turns to its *global graph*,
  the viewpoints the robot has passed and planned from. From the newest vertex to the oldest
  (``getNextNodeToClosestGlobalFrontier``) it looks for one that can see a global frontier
  point within sensor range + gain range (no occupied cell in between); from all vertices
  closer to that frontier with a free straight line to it, the closest is the relocation
  goal. The robot drives there along the graph, then the exploration stage resumes; the
  frontier is taken off the global frontiers once the robot has gone for it
  (``updateToCleanFrontier``), so the next relocation looks elsewhere.

Parameters and their source (github.com/HongbiaoZ/dsv_planner,
``src/dsvplanner/dsvp_launch/config/exploration_indoor.yaml`` and ``octomap_indoor.yaml``;
lengths in metres of that setup): ``gain_range = 5.0`` (``drrt/gain/kRange``),
``sensor_range = 15.0`` (``octo/sensorMaxRange``), ``extension = 0.8`` and
``min_extension = 0.6`` (``drrt/tree/kExtensionRange``, ``kMinExtensionRange``),
``local_bound = 15.0`` (``lb/kMaxXLocal`` = -``kMinXLocal``), ``vertex_size = 120``
(``drrt/vertexSize``), ``cutoff_iterations = 200`` (``drrt/tree/kCuttoffIterations``),
``loop_count = 1500`` samples at most per tree (``drrt/kLoopCountThres``),
``min_gain = 10`` (``drrt/gain/kMinEffectiveGain``, voxels there, cells here),
``lam = 0.3`` (``graph/kDegressiveCoeff``), ``frontier_bias = 0.25`` (``drrt.cpp``).

Where 2-D forces a choice:

- **Lengths.** ``sensor_range`` is mapped onto the profile's sensor range: one DSVP metre is
  ``sensor_range / 15`` cells (5.3 px small, 3.3 cells = 1.3 m large). The local box is then
  +-1 sensor range, as in the indoor setup, and the gain disc a third of it.
- **Extension.** 0.8 DSVP metres is 4 px / 1 m, less than a lattice edge (22 px / 2 m): tree
  vertices that close map to the same graph node, and the tree would need thousands of them
  to leave the robot's cell. The extension is therefore raised to one lattice spacing, the
  minimum extension (and the minimum vertex spacing, DSVP's ``graph/kMinVertexDist`` of the
  same 0.6 m) keep their 0.75 ratio to it.
- **Gain.** Unknown cells in a disc that a lidar ray from the vertex reaches before any
  occupied cell (:func:`~deepexplore.planners.rrt.visible_unknown`); no vertical field of view
  in 2-D.
- **Graph nodes.** Goals (tree vertices, relocation vertices) are continuous points; the robot
  drives to the graph node that matches each (:func:`~deepexplore.planners.rrt.node_for_point`)
  along the informative graph's shortest path. An exploration goal is the best vertex whose
  matching node (not the robot's) itself sees ``min_gain`` unknown cells, and that node's gain
  decides when the goal is spent (see ``_explore_goal``). The global graph's vertices are kept as
  points (the robot's positions at its decisions and the goals it chose), its edges are the
  informative graph's paths between the matching nodes.
- **Left out.** DSVP's direction term (``graph/kDirectionCoeff``) in ranking the local vertices,
  its "keep trying" re-plans before relocating (``keepTryingNum``), terrain and return home.
  When no global vertex sees a frontier (DSVP then rebuilds a tree over its whole graph, which
  "mostly happens at the end of the exploration"), the planner heads for the nearest
  frontier candidate of the informative graph (``stats["fallback"]``).
- **On the trajectory.** DSVP gives no gain to a vertex on the robot's trajectory; here that
  is a vertex whose nearest graph node is visited (the graph's guidepost). Without it the
  robot can shuttle between two goals whose unknown cells its scans never reveal (seen in the
  belief-only engine, where a conservatively resampled grid keeps such cells unknown).

A goal is kept until the robot's node matches it, it stops having gain (exploration: its
visible unknown drops below ``min_gain``; relocation: its frontier is gone), or it was not
reached within twice its hop count + 4 decisions. ``seed`` seeds the sampler in ``reset``.
``stats`` counts decisions, trees, exploration goals, relocations and fallbacks; ``last_plan``
holds the latest stage, goal and the local tree's best gain.
"""

from __future__ import annotations

import numba as nb
import numpy as np
from scipy.sparse.csgraph import dijkstra

from deepexplore.planners.base import PlannerView, first_step_towards
from deepexplore.planners.nearest import NearestFrontierPlanner
from deepexplore.planners.rrt import (
    VALUE_VERTEX,
    Tree,
    _visible,
    check_positive,
    edge_free,
    grow,
    node_for_point,
    visible_unknown,
)
from deepexplore.sim.explorer import lattice_spacing


@nb.njit(cache=True, nogil=True)
def _first_seeing(belief, verts, pts, reach):
    """(vertex, point) of the newest vertex (highest index) that sees a frontier point within
    ``reach`` with no occupied cell in between (the first such point in order); (-1, -1) if none."""
    r2 = reach * reach
    for i in range(verts.shape[0] - 1, -1, -1):
        xa = int(np.round(verts[i, 0]))
        ya = int(np.round(verts[i, 1]))
        for j in range(pts.shape[0]):
            dx = pts[j, 0] - verts[i, 0]
            dy = pts[j, 1] - verts[i, 1]
            if dx * dx + dy * dy > r2:
                continue
            if _visible(belief, xa, ya, pts[j, 0], pts[j, 1]):
                return i, j
    return -1, -1


#: Upper bound of ``loop_count`` (sampling attempts per decision, the original's 1500): 10**9
#: never finishes a decision.
MAX_LOOP_COUNT = 100_000


class DSVPlanner:
    """DSVP in 2-D: a local dynamic RRT, and relocation over the global graph when it finds no gain."""

    name = "dsvp"

    def __init__(self, gain_range: float = 5.0, sensor_range: float = 15.0, extension: float = 0.8,
                 min_extension: float = 0.6, local_bound: float = 15.0, vertex_size: int = 120,
                 cutoff_iterations: int = 200, loop_count: int = 1500, min_gain: int = 10, lam: float = 0.3,
                 frontier_bias: float = 0.25, seed: int = 0) -> None:
        for key, value in (("gain_range", gain_range), ("sensor_range", sensor_range), ("extension", extension),
                           ("local_bound", local_bound)):
            check_positive(key, value)
        check_positive("min_extension", min_extension, allow_zero=True)
        check_positive("lam", lam, allow_zero=True)
        for key, value in (("vertex_size", vertex_size), ("cutoff_iterations", cutoff_iterations),
                           ("loop_count", loop_count)):
            check_positive(key, value, integer=True)
        check_positive("min_gain", min_gain, integer=True, allow_zero=True)
        if loop_count > MAX_LOOP_COUNT:
            raise ValueError(f"loop_count must be at most MAX_LOOP_COUNT = {MAX_LOOP_COUNT:,} (sampling attempts "
                             f"per decision; the default is 1500), got {loop_count!r}")
        if min_extension > extension:
            raise ValueError(f"min_extension ({min_extension}) must be <= extension ({extension})")
        if vertex_size > cutoff_iterations:
            raise ValueError(f"vertex_size ({vertex_size}) must be <= cutoff_iterations ({cutoff_iterations})")
        if not (isinstance(frontier_bias, (int, float)) and 0.0 <= frontier_bias <= 1.0) or isinstance(
                frontier_bias, bool):
            raise ValueError(f"frontier_bias must be a probability in [0, 1], got {frontier_bias!r}")
        if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool) or seed < 0:
            raise ValueError(f"seed must be a whole number >= 0, got {seed!r}")
        self.gain_range = float(gain_range)
        self.sensor_range = float(sensor_range)
        self.extension = float(extension)
        self.min_extension = float(min_extension)
        self.local_bound = float(local_bound)
        self.vertex_size = int(vertex_size)
        self.cutoff_iterations = int(cutoff_iterations)
        self.loop_count = int(loop_count)
        self.min_gain = int(min_gain)
        self.lam = float(lam)
        self.frontier_bias = float(frontier_bias)
        self.seed = int(seed)
        self._fallback = NearestFrontierPlanner()
        self.reset(None)

    def reset(self, sim: PlannerView | None) -> None:
        self.rng = np.random.default_rng(self.seed)
        self._tree_pts = np.zeros((0, 2))  # the last tree's vertices (the pruned tree's seed)
        self._global: list[tuple[float, float]] = []  # the global graph's vertices, oldest first
        self._direction = np.zeros(2)  # the last exploration direction
        self._goal: dict | None = None  # stage, point, node key, budget (and frontier point)
        self._cleaned: set[tuple[int, int]] = set()  # frontier blocks taken off the global frontiers
        self.last_tree: Tree | None = None
        self.last_plan: dict = {}
        self.stats = {"decisions": 0, "trees": 0, "explore": 0, "relocations": 0, "fallback": 0}
        self._fallback.reset(sim)

    # ------------------------------------------------------------------ lengths
    def cells_per_metre(self, sim: PlannerView) -> float:
        """Cells of this profile per DSVP metre: DSVP's sensor range is the profile's."""
        return float(sim.config.sensor_range) / self.sensor_range

    def _extension(self, sim: PlannerView) -> tuple[float, float]:
        """(extension, min extension) in cells: DSVP's, raised to at least one lattice spacing."""
        u = self.cells_per_metre(sim)
        spacing = lattice_spacing(sim.belief.shape, sim.config)
        ext = max(self.extension * u, spacing)
        return ext, ext * (self.min_extension / self.extension)

    # ------------------------------------------------------------------ exploration stage
    def _samples(self, sim: PlannerView, box, root: np.ndarray, local_pts: np.ndarray, gain_r: float) -> np.ndarray:
        x0, x1, y0, y1 = box
        n = self.loop_count
        out = np.column_stack([x0 + self.rng.random(n) * (x1 - x0), y0 + self.rng.random(n) * (y1 - y0)])
        biased = self.rng.random(n) < self.frontier_bias
        if len(local_pts) and biased.any():
            # The three local frontier points closest to the last exploration direction.
            d = local_pts - root
            if np.any(self._direction):
                ang = np.abs(np.arctan2(d[:, 1], d[:, 0]) - np.arctan2(self._direction[1], self._direction[0]))
                ang = np.minimum(ang, 2 * np.pi - ang)
            else:
                ang = np.zeros(len(d))
            three = local_pts[np.lexsort((np.arange(len(d)), ang))[:3]].astype(np.float64)
            k = int(biased.sum())
            which = three[self.rng.integers(len(three), size=k)]
            r = gain_r * np.sqrt(self.rng.random(k))
            a = 2 * np.pi * self.rng.random(k)
            out[biased] = which + np.column_stack([r * np.cos(a), r * np.sin(a)])
        return out

    def local_tree(self, sim: PlannerView) -> Tree | None:
        """The exploration stage's tree, or None when the local box holds no frontier."""
        u = self.cells_per_metre(sim)
        h, w = sim.belief.shape
        root = np.array([float(sim.position[0]), float(sim.position[1])])
        b = self.local_bound * u
        box = (max(0.0, root[0] - b), min(w - 1.0, root[0] + b), max(0.0, root[1] - b), min(h - 1.0, root[1] + b))
        pts = sim.frontiers.points()
        inside = (pts[:, 0] >= box[0]) & (pts[:, 0] <= box[1]) & (pts[:, 1] >= box[2]) & (pts[:, 1] <= box[3])
        local_pts = pts[inside]
        if len(local_pts) == 0:
            return None
        gain_r = self.gain_range * u
        ext, min_ext = self._extension(sim)
        seeds = self._tree_pts
        if len(seeds):
            keep = ((seeds[:, 0] >= box[0]) & (seeds[:, 0] <= box[1]) & (seeds[:, 1] >= box[2])
                    & (seeds[:, 1] <= box[3]))
            seeds = seeds[keep]
        samples = self._samples(sim, box, root, local_pts, gain_r)
        t = grow(sim.belief, (root[0], root[1]), seeds, samples, extension=ext, gain_range=gain_r,
                 lam=self.lam / u, mode=VALUE_VERTEX, box=box, max_new=self.cutoff_iterations,
                 min_new=self.vertex_size, stop_at_gain=True, min_extension=min_ext, min_gain=self.min_gain,
                 min_spacing=min_ext, count_seeds=False, num_rays=int(sim.config.num_rays))
        self._tree_pts = t.xy[1:].copy()
        return self._off_trajectory(sim, t)

    @staticmethod
    def _off_trajectory(sim: PlannerView, t: Tree) -> Tree:
        """``t`` with the best vertex chosen among those off the robot's trajectory: DSVP gives a
        vertex on the trajectory no gain (``DualStateGraph``: ``!isOnTrajectory(state)``); here
        a vertex is on it when its nearest graph node is visited (the guidepost)."""
        value = DSVPlanner._ranked_values(sim, t)
        best = int(np.argmax(value)) if len(value) else -1
        return t._replace(best=best if best >= 0 and value[best] > 0 else -1)

    @staticmethod
    def _ranked_values(sim: PlannerView, t: Tree) -> np.ndarray:
        """The vertices' values with those on the robot's trajectory set to 0."""
        g = sim.graph
        if t.n <= 1:
            return np.zeros(t.n)
        d2 = ((t.xy[:, None, :] - g.coords[None, : g.n, :]) ** 2).sum(-1)
        on = g.visited[np.argmin(d2, axis=1)]
        return np.where(on, 0.0, t.value)

    def _explore_goal(self, sim: PlannerView, t: Tree, dist: np.ndarray) -> tuple[np.ndarray, int] | None:
        """(vertex, graph node) of the exploration goal: the best vertex whose matching node is
        not the robot's and sees at least ``min_gain`` unknown cells itself, or None.

        The robot can stand only on graph nodes: a vertex the graph does not reach (the tree's
        straight free segments pass where the lattice has no edge) stands for a node that may
        not see its cells, and going for it again and again would shuttle the robot between
        two nodes (seen on office:100). The vertices are tried best first, at most 16."""
        value = self._ranked_values(sim, t)
        gain_r = self.gain_range * self.cells_per_metre(sim)
        rays = int(sim.config.num_rays)
        for v in np.argsort(-value, kind="stable")[:16]:
            if value[v] <= 0:
                break
            node = node_for_point(sim, (t.xy[v, 0], t.xy[v, 1]), dist)
            if node is None or node == sim.current:
                continue
            x, y = sim.graph.coords[node]
            if visible_unknown(sim.belief, float(x), float(y), gain_r, rays) >= max(1, self.min_gain):
                return t.xy[v], int(node)
        return None

    # ------------------------------------------------------------------ relocation stage
    def relocation_point(self, sim: PlannerView) -> tuple[np.ndarray, np.ndarray] | None:
        """(goal point, frontier point) of the relocation stage, or None (see the module docstring)."""
        if not self._global:
            return None
        u = self.cells_per_metre(sim)
        verts = np.asarray(self._global, dtype=np.float64)
        pts = sim.frontiers.points()
        if self._cleaned and len(pts):
            b = sim.frontiers.block
            keep = np.array([(int(x) // b, int(y) // b) not in self._cleaned for x, y in pts], dtype=bool)
            pts = pts[keep]
        if len(pts) == 0:
            return None
        i, j = _first_seeing(sim.belief, verts, pts, (self.sensor_range + self.gain_range) * u)
        if i < 0:
            return None
        f = pts[j].astype(np.float64)
        d = np.hypot(verts[:, 0] - f[0], verts[:, 1] - f[1])
        best = i
        for k in np.argsort(d, kind="stable"):
            if d[k] > d[i]:
                break
            if edge_free(sim.belief, verts[k, 0], verts[k, 1], f[0], f[1]) or k == i:
                best = int(k)
                break
        return verts[best], f

    # ------------------------------------------------------------------ decision
    def goal_node(self, sim: PlannerView) -> int | None:
        """The graph node of the goal being driven to, or None."""
        if self._goal is None:
            return None
        t = int(sim.graph.index_of_key[self._goal["key"]])
        return t if t >= 0 else None

    def _keep(self, sim: PlannerView, cand: np.ndarray) -> int | None:
        """The kept goal's node while it is worth going on to, else None (the goal is dropped)."""
        goal = self._goal
        if goal is None:
            return None
        t = self.goal_node(sim)
        goal["budget"] -= 1
        ok = t is not None and t != sim.current and goal["budget"] >= 0
        if not ok and goal["stage"] == "relocate" and goal["frontier"] is not None:
            self._clean(sim, goal["frontier"])
        if ok and goal["stage"] == "explore":
            gain = visible_unknown(sim.belief, goal["point"][0], goal["point"][1],
                                   self.gain_range * self.cells_per_metre(sim), int(sim.config.num_rays))
            ok = gain >= max(1, self.min_gain)
        elif ok and goal["stage"] == "fallback":
            ok = t in set(cand.tolist())
        elif ok:
            fx, fy = goal["frontier"]
            b = sim.frontiers.block
            ok = bool(sim.frontiers.frontier[int(fy) // b, int(fx) // b]) or t in set(cand.tolist())
        if not ok:
            self._goal = None
            return None
        return t

    def _clean(self, sim: PlannerView, frontier) -> None:
        """Take a relocation's frontier off the global frontiers once the robot went for it
        (DSVP's ``cleanFrontierServiceCallback`` / ``updateToCleanFrontier``)."""
        b = sim.frontiers.block
        self._cleaned.add((int(frontier[0]) // b, int(frontier[1]) // b))

    def _set_goal(self, sim: PlannerView, stage: str, point, node: int, pred: np.ndarray, frontier=None) -> None:
        hops, v = 0, int(node)
        while v != sim.current and v >= 0:
            v = int(pred[v])
            hops += 1
        self._goal = {"stage": stage, "point": (float(point[0]), float(point[1])), "key": int(sim.graph.keys[node]),
                      "budget": 2 * hops + 4, "frontier": frontier}

    def plan(self, sim: PlannerView) -> int | None:
        g = sim.graph
        dist, pred = dijkstra(g.adjacency(), directed=True, indices=sim.current, return_predecessors=True)
        cand = sim.frontier_candidates(np.isfinite(dist))
        if len(cand) == 0:
            return None
        self.stats["decisions"] += 1
        target = self._keep(sim, cand)
        if target is None:
            here = (float(sim.position[0]), float(sim.position[1]))
            self._global.append(here)
            t = self.local_tree(sim)
            self.last_tree = t
            best_gain = 0 if t is None or t.best < 0 else int(t.gain[t.best])
            if t is not None:
                self.stats["trees"] += 1
            node = None
            found = None if t is None or t.best < 0 else self._explore_goal(sim, t, dist)
            if found is not None:
                point, node = found
                self.stats["explore"] += 1
                self._direction = point - np.asarray(here)
                self._global.append((float(point[0]), float(point[1])))
                self._set_goal(sim, "explore", g.coords[node], node, pred)
                self.last_plan = {"stage": "explore", "goal": tuple(point), "best_gain": best_gain}
            else:
                found = self.relocation_point(sim)
                while found is not None:
                    point, frontier = found
                    if node_for_point(sim, (point[0], point[1]), dist) != sim.current:
                        node = node_for_point(sim, (point[0], point[1]), dist, exclude=sim.current)
                        break
                    # The robot stands at that vertex already: the frontier is cleaned, look again.
                    self._clean(sim, frontier)
                    found = self.relocation_point(sim)
                if node is not None:
                    self.stats["relocations"] += 1
                    self._set_goal(sim, "relocate", point, node, pred, frontier=(float(frontier[0]),
                                                                                  float(frontier[1])))
                    self.last_plan = {"stage": "relocate", "goal": tuple(point), "frontier": tuple(frontier),
                                      "best_gain": best_gain}
                else:
                    self.stats["fallback"] += 1
                    found = self._fallback.target(sim)
                    if found is None:
                        return None
                    node = found[0]
                    self._set_goal(sim, "fallback", g.coords[node], node, pred)
                    self.last_plan = {"stage": "fallback", "goal": tuple(g.coords[node]), "best_gain": best_gain}
            target = node
        if sim.far_waypoints:
            return int(target)
        return first_step_towards(pred, sim.current, int(target))
