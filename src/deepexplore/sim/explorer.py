"""The exploration simulator: a robot, its lidar, its belief, frontiers and informative graph.

The robot lives on graph nodes. ``move_to`` drives it along one straight collision-free edge,
scans on arrival and brings frontiers and the graph up to date incrementally -- the paper's
training semantics (decide on arrival at the previous waypoint).

Construction refuses, with a :class:`MapError` that names the fix, what no episode could
explore: a profile whose lattice cannot cover the map (:func:`check_profile_fits`) and a
start sealed off from the map (:func:`check_start_not_sealed`). A map at another cell size
than a metric profile's is first resampled onto it (:func:`fit_to_profile`); ``sim.map`` is
the map the simulator runs on. A sealed start is an error
rather than an end reason because nothing about it depends on the planner: every planner's
episode would end at once, "done" with a path of 0.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np

from deepexplore.config import SMALL, SimConfig
from deepexplore.graph.anchors import anchor_frontier, connect_reachable
from deepexplore.graph.ground_truth import GroundTruthGraph
from deepexplore.graph.informative import InformativeGraph, frontier_candidates, frontier_cost_to_go, node_features
from deepexplore.graph.lattice import first_step_towards
from deepexplore.graph.observation import GraphObs
from deepexplore.maps.gridmap import GridMap, MapError
from deepexplore.sensing.belief import FREE, OCCUPIED, UNKNOWN, new_belief
from deepexplore.sensing.frontiers import FrontierMap
from deepexplore.sensing.lidar import scan, scan_bounds
from deepexplore.sensing.occupancy import OccupancyGrid, frame_covering, inflation_kernel, resample
from deepexplore.sensing.reach import disc_reachable, free_components


class InvalidMoveError(ValueError):
    """A waypoint that is not a collision-free neighbour of the robot's node."""


@dataclass(frozen=True)
class MoveResult:
    distance: float
    observed_frontiers: int
    newly_free: int
    done: bool


def reachable_free(gridmap: GridMap, connectivity: int = 8) -> np.ndarray:
    """Free cells connected to the start: what the robot can ever reach and must map.

    ``connectivity`` 8 is the pixel maps' rule (the paper's Dungeon maps: a point robot);
    4 is a disc robot's on a metric grid, where a diagonal step between two corner-touching
    walls is a gap of zero width (:mod:`deepexplore.sensing.reach`). ``Explorer`` uses 4 on
    metric profiles (``resolution`` set), so that explored % counts the area the robot can
    drive to."""
    return disc_reachable(gridmap.free, gridmap.start, None, connectivity)


def robot_reachable(gridmap: GridMap, config: SimConfig) -> np.ndarray:
    """What the robot of ``config`` can ever reach and must map on ``gridmap`` (at the profile's
    cell): on a metric profile the area a disc of ``robot_radius`` covers from the start
    (4-connected centres, :func:`deepexplore.sensing.reach.disc_reachable`), on the pixel
    profile the 8-connected free cells (the paper's point robot)."""
    if not config.metric:
        return reachable_free(gridmap, 8)
    return disc_reachable(gridmap.free, gridmap.start, inflation_kernel(config.robot_radius, config.resolution))


def lattice_spacing(shape: tuple[int, int], config: SimConfig) -> float:
    """The larger distance in cells between neighbouring lattice lines on a map of ``shape``."""
    if config.node_spacing is not None:
        return float(config.node_spacing)
    (h, w), (nx, ny) = shape, config.node_grid
    return max((w - 1) / max(1, nx - 1), (h - 1) / max(1, ny - 1))


START_SNAP_M = 1.0  # how far (metres) a start may move to the nearest free cell after resampling


def fit_to_profile(gridmap: GridMap, config: SimConfig) -> GridMap:
    """``gridmap`` at the profile's planning cell for it (``config.for_map``: a metric profile
    plans on a cell chosen from the map's resolution and the robot's radius): the same object
    when it already is (or when the profile counts in cells, ``config.units``, as the
    small profile does), else its ground truth resampled onto that cell, the lattice of cells
    starting at the map's origin (lower-left corner).

    The resampling is conservative, so a wall never opens: a coarse cell is free only if
    every fine cell it overlaps (by a positive area) is free; a coarse cell reaching past the
    map's edge is occupied. It is :func:`deepexplore.sensing.occupancy.resample` with
    ``free_fraction=1``, the rule the robot engine plans with. The start becomes a free coarse
    cell within :data:`START_SNAP_M` metres of the start cell's centre, in the largest
    4-connected free area among them and nearest first (``_snap_start``; usually the cell
    holding the centre); with none, :class:`MapError`.
    ``meta["resampled_from"]`` of the result is the original resolution. A map in pixels
    (``GridMap.units``: Dungeon maps) has no metric size and is refused.
    """
    config = config.for_map(gridmap.resolution, gridmap.metric)
    R = float(config.resolution)
    r = float(gridmap.resolution)
    if not config.metric or (gridmap.metric and abs(r - R) <= 1e-6 * R):
        return gridmap
    if not gridmap.metric:
        raise MapError(
            f"map {gridmap.name!r} is in pixels (resolution 1), but the {config.name!r} profile is set "
            f"for {R:g} m cells; use a map with a metric resolution (office:SEED, forest:SEED, or a ROS "
            f"map at any m/cell, which is resampled to {R:g} m cells) or --profile small")
    ox, oy = float(gridmap.origin[0]), float(gridmap.origin[1])
    belief = np.where(gridmap.free, FREE, OCCUPIED).astype(np.uint8)
    fine = OccupancyGrid.from_belief(belief, r, (ox, oy, 0.0))
    frame = frame_covering(fine, R, (ox, oy))
    free = resample(fine, frame, free_fraction=1.0) == FREE
    sx, sy = gridmap.start
    x, y = ox + (sx + 0.5) * r, oy + (gridmap.height - sy - 0.5) * r
    col, row = frame.cell_of(x, y)
    hc, wc = free.shape
    col, row = min(max(col, 0), wc - 1), min(max(row, 0), hc - 1)
    col, row = _snap_start(free, frame, (x, y), (col, row), gridmap, config)
    meta = dict(gridmap.meta)
    meta["resampled_from"] = r
    return GridMap(free=free, start=(col, row), resolution=R, origin=frame.corner, name=gridmap.name, meta=meta,
                   units="metres")


def on_fine_cells(coarse_values: np.ndarray, coarse: GridMap, fine: GridMap) -> np.ndarray:
    """A boolean array of ``coarse``'s cells (a map resampled from ``fine`` by
    :func:`fit_to_profile`) seen on ``fine``'s cells: each fine cell takes the value of the
    coarse cell holding its centre (False outside the coarse map)."""
    if coarse is fine or coarse.shape == fine.shape and coarse.resolution == fine.resolution:
        return coarse_values.astype(bool)
    h, w = fine.free.shape
    r, R = float(fine.resolution), float(coarse.resolution)
    ox, oy = fine.origin[0], fine.origin[1]
    cx, cy = coarse.origin[0], coarse.origin[1]
    hc, wc = coarse_values.shape
    cols = np.floor((ox + (np.arange(w) + 0.5) * r - cx) / R).astype(np.int64)
    rows = hc - 1 - np.floor((oy + (h - np.arange(h) - 0.5) * r - cy) / R).astype(np.int64)
    ok_c, ok_r = (cols >= 0) & (cols < wc), (rows >= 0) & (rows < hc)
    out = np.zeros((h, w), dtype=bool)
    out[np.ix_(ok_r, ok_c)] = coarse_values[np.ix_(rows[ok_r], cols[ok_c])]
    return out


def planning_reachable(gridmap: GridMap, config: SimConfig) -> np.ndarray:
    """The cells of ``gridmap`` that lie in the robot-reachable area at the profile's planning
    resolution: the simulator's own (the map resampled conservatively, 4-connected free
    cells from the start; :func:`fit_to_profile`), seen at the map's cells. Planning on 0.4 m
    cells gives up gaps that a finer grid would keep (a 0.5 m gap between desks holds no whole
    0.4 m cell at most offsets), so this is smaller than what a disc could reach on the fine
    map (:func:`disc_reachable_on`); episodes report both."""
    coarse = fit_to_profile(gridmap, config)
    return on_fine_cells(robot_reachable(coarse, config.for_map(gridmap.resolution, gridmap.metric)), coarse,
                         gridmap)


def disc_reachable_on(gridmap: GridMap, robot_radius: float) -> np.ndarray:
    """What a disc of ``robot_radius`` metres can cover from the start on ``gridmap``'s own cells
    (the yardstick of ``explored_disc``: it does not depend on the planning cell)."""
    return disc_reachable(gridmap.free, gridmap.start, inflation_kernel(robot_radius, float(gridmap.resolution)))


#: The planning grid "closes gaps" when its reachable area (the yardstick of the explored share)
#: holds less than this share of what a disc of ``robot_radius`` reaches on the map's own cells.
#: A 0.1 m grid on a 0.05 m floor loses a few per cent along walls and corners (a 0.6 m maze
#: about 9 %); a corridor or door it closes loses everything behind it.
CLOSED_GAPS_SHARE = 0.9


@dataclass(frozen=True)
class ReachAreas:
    """The two yardsticks of a metric episode, in m² of the map's own cells: ``planning_m2``, the
    planning grid's reachable area (``explored``'s; :func:`fit_to_profile`, 4-connected from the
    start, disc of ``robot_radius``), and ``disc_m2``, what a disc of ``robot_radius`` reaches on
    the map's cells (``explored_disc``'s). ``closed``: the planning grid closed gaps the disc
    passes, so that an explored share of its area can read 100 % of a near-empty area."""

    planning_m2: float
    disc_m2: float
    planning_cell: float
    map_cell: float
    robot_radius: float

    @property
    def closed(self) -> bool:
        return self.planning_m2 < CLOSED_GAPS_SHARE * self.disc_m2

    def note(self) -> str:
        """Why the explored share of the planning grid says little here, and how to plan finer."""
        c, c0, r = self.planning_cell, self.map_cell, self.robot_radius
        return (f"the {c:g} m planning grid closes gaps that a {r:g} m disc passes on the map's {c0:g} m cells: "
                f"its reachable area, which the explored share and the coverage criterion are of, is "
                f"{self.planning_m2:.1f} m² of the {self.disc_m2:.1f} m² the disc reaches (corridors narrower than "
                f"2 x {r:g} m + 2 x {c:g} m = {2 * r + 2 * c:g} m may close); the share reported is of the disc's "
                f"area. Planning on the map's own {c0:g} m cells keeps gaps from {2 * r + 2 * c0:g} m open: "
                f"planning_cell={c0:g} (deepexplore plan --planning-cell {c0:g}; EngineConfig(planning_cell={c0:g}) "
                f"on the robot)")


def reach_areas(gridmap: GridMap, config: SimConfig) -> ReachAreas | None:
    """:class:`ReachAreas` of ``gridmap`` on the metric profile ``config`` (None on the pixel
    profile, which has no disc): the planning grid's reachable area seen on the map's cells
    (free cells only) beside the disc's."""
    if not config.metric or not gridmap.metric:
        return None
    planned = config.for_map(gridmap.resolution, gridmap.metric)
    plan = planning_reachable(gridmap, planned) & gridmap.free
    disc = disc_reachable_on(gridmap, planned.robot_radius)
    cell2 = float(gridmap.resolution) ** 2
    return ReachAreas(float(plan.sum() * cell2), float(disc.sum() * cell2), float(planned.resolution),
                      float(gridmap.resolution), float(planned.robot_radius))


def _snap_start(free: np.ndarray, frame, xy: tuple[float, float], cell: tuple[int, int],
                gridmap: GridMap, config: SimConfig) -> tuple[int, int]:
    """The coarse start: of the free cells within ``START_SNAP_M`` of the start's centre ``xy``
    (its own cell included), one in the largest 4-connected free area among them, nearest
    first. Clutter at a fine resolution can leave the start's own coarse cell free but sealed
    in a pocket a disc robot cannot leave; the largest area nearby is where it can drive."""
    R = float(config.resolution)
    n = int(np.ceil(START_SNAP_M / R)) + 1
    hc, wc = free.shape
    c0, c1 = max(0, cell[0] - n), min(wc, cell[0] + n + 1)
    r0, r1 = max(0, cell[1] - n), min(hc, cell[1] + n + 1)
    rows, cols = np.nonzero(free[r0:r1, c0:c1])
    rows, cols = rows + r0, cols + c0
    centres = frame.world_of_cells(np.stack([cols, rows], axis=1)) if rows.size else np.zeros((0, 2))
    d = np.hypot(centres[:, 0] - xy[0], centres[:, 1] - xy[1])
    near = d <= START_SNAP_M + 1e-9
    if free[cell[1], cell[0]]:
        near |= (cols == cell[0]) & (rows == cell[1])
    if not near.any():
        raise MapError(
            f"map {gridmap.name!r}: start {gridmap.start} (x {xy[0]:.2f} m, y {xy[1]:.2f} m) has no free "
            f"{R:g} m cell within {START_SNAP_M:g} m once the {gridmap.resolution:g} m map is resampled to the "
            f"{config.name!r} profile's {R:g} m cells (a wall never opens, so narrow free space "
            f"closes); choose a start in open space with --start X,Y (cells of the original map)")
    labels = free_components(free, 4)  # 4: the areas a disc robot drives in (sensing.reach)
    size = np.bincount(labels.ravel())[labels[rows, cols]]
    order = np.lexsort((d, -size))  # largest area first, then nearest
    i = int(order[near[order]][0])
    return int(cols[i]), int(rows[i])


def check_profile_fits(gridmap: GridMap, config: SimConfig) -> None:
    """Raise :class:`MapError` when the profile cannot explore the map at all.

    - Cell size: a profile's lengths are in cells of its own grid; a map at another
      resolution is resampled (:func:`fit_to_profile`) and checked as resampled, which
      fails when its start has no free cell nearby. The small profile is in pixels
      (``units == "cells"``) and takes maps of any cell size, as the paper's training does.
    - Map size: the small profile's lattice is a fixed 30 x 30 points spread over the whole
      map, so on a big map its nodes lie further apart than the sensor reaches; the first
      scan then holds no node to move to and the episode ends at once (``no_target``).
    """
    config = config.for_map(gridmap.resolution, gridmap.metric)
    gridmap = fit_to_profile(gridmap, config)
    spacing = lattice_spacing(gridmap.shape, config)
    if spacing > config.sensor_range:
        if config.node_spacing is not None:
            raise MapError(f"the {config.name!r} profile's node_spacing ({spacing:g} cells) exceeds its sensor range "
                           f"({config.sensor_range:g} cells): no node would ever be in view; lower node_spacing")
        nx, ny = config.node_grid
        side = int(config.sensor_range * (min(nx, ny) - 1)) + 1
        raise MapError(
            f"map {gridmap.name!r} is {gridmap.width} x {gridmap.height} cells: the {config.name!r} profile's "
            f"{nx} x {ny} node lattice would put nodes {spacing:.0f} cells apart, further than the sensor "
            f"range ({config.sensor_range:g} cells), so the robot would see no node to move to. Resample the "
            f"map to at most {side} cells a side (e.g. a coarser resolution), or use --profile large "
            f"(maps at any resolution; its nodes are a fixed 2 m apart)")


def check_start_not_sealed(sim: "Explorer") -> None:
    """Raise :class:`MapError` when the start is cut off from most of the map.

    Called once the first scan is in. If that scan already meets the done criterion and a
    larger free area of the map lies out of reach, the start sits in a sealed pocket (e.g. a
    start marker drawn inside a wall: the marker's own pixels read as free): an episode would
    report "100 % explored, done" with a path of 0 although nothing of the map was explored.
    A map that is simply small enough to be seen whole from its start stays a valid, done
    episode.
    """
    if sim.done:
        check_sealed_start(sim.map, sim.num_reachable)


def check_sealed_start(gridmap: GridMap, num_reachable: int) -> None:
    """Raise :class:`MapError` when a larger free area of ``gridmap`` lies out of reach of its
    start than the ``num_reachable`` cells the robot can reach; for a first scan that already
    met the done criterion (:func:`check_start_not_sealed`; the engine's loop asks the same)."""
    labels = free_components(gridmap.free, 8)  # 8, the loosest rule: sealed off for every robot
    n = int(labels.max())
    if n < 2:
        return
    x, y = gridmap.start
    own = labels[y, x]
    sizes = np.bincount(labels.ravel())
    sizes[0] = sizes[own] = 0
    biggest = int(np.argmax(sizes))
    if sizes[biggest] <= num_reachable:
        return
    ys, xs = np.nonzero(labels == biggest)
    i = int(np.argmin((xs - x) ** 2 + (ys - y) ** 2))  # the nearest cell of that area
    raise MapError(
        f"map {gridmap.name!r}: the start {gridmap.start} is sealed off: only {num_reachable} free cells "
        f"are reachable from it and the first scan already covers them, while a free area of "
        f"{int(sizes[biggest])} cells is out of reach (a start marker drawn inside a wall, or a closed "
        f"pocket), so nothing of the map could be explored; pass a start in the main free area, e.g. "
        f"--start {int(xs[i])},{int(ys[i])}")


class GroundTruth:
    """The one door to what only the simulator knows, for the privileged planners (those whose
    class says ``privileged = True``: the oracle, the rollout teacher): the true map, its
    reachable cells, the ground-truth graph, and forks of the episode to simulate ahead on. A
    robot has none; the engine's belief state refuses the door (``online.engine.BeliefState``).
    The privileged critic reads the ground-truth graph through it as well
    (:meth:`Explorer.critic_observation`)."""

    def __init__(self, sim: "Explorer") -> None:
        self._sim = sim

    @property
    def map(self) -> GridMap:
        """The true map, as the simulator plans on it (resampled to the profile's cell)."""
        return self._sim.map

    @property
    def reachable(self) -> np.ndarray:
        """The free cells the robot can reach (bool, the map's shape)."""
        return self._sim.reachable

    @property
    def graph(self) -> GroundTruthGraph:
        """The lattice laid over the true reachable space (built once per map)."""
        sim = self._sim
        if sim._gt_graph is None:
            sim._gt_graph = GroundTruthGraph(sim.reachable, sim.map.start, sim.config)
        return sim._gt_graph

    def fork(self) -> "Explorer":
        """A copy of the episode as it stands, to step ahead in (the true map shared, read-only)."""
        sim = self._sim
        return copy.deepcopy(sim, memo={id(sim.map): sim.map})


class Explorer:
    """One exploration episode on one map. Call ``reset`` to start (again)."""

    #: Whether planners may return any reachable node as the waypoint (the continuous sim
    #: routes to it along the dense graph) rather than only a neighbour of ``current``.
    far_waypoints: bool = False

    def __init__(self, gridmap: GridMap, config: SimConfig = SMALL) -> None:
        # A metric profile plans on the cell that the map and the robot's radius call for
        # (config.planning_cell); ``self.config`` is the profile at that cell.
        config = config.for_map(gridmap.resolution, gridmap.metric)
        self.source_map = gridmap  # as given, before resampling (explored_disc reads its cells)
        self._disc_reach: np.ndarray | None = None
        gridmap = fit_to_profile(gridmap, config)
        check_profile_fits(gridmap, config)
        self.map = gridmap
        self.config = config
        self.reachable = robot_reachable(gridmap, config)
        self.num_reachable = int(self.reachable.sum())
        self._gt_graph: GroundTruthGraph | None = None
        self.reset()
        check_start_not_sealed(self)

    # ------------------------------------------------------------------ episode
    def reset(self) -> None:
        cfg = self.config
        self.belief = new_belief(self.map.shape)
        self.position = self.map.start
        self.known_reachable = 0
        self.travel_distance = 0.0
        self.steps = 0
        self.trajectory: list[tuple[int, int]] = [self.position]
        self.anchor_rescues = 0  # times anchor_frontier found a frontier the graph had missed
        self.gap_anchors = 0  # anchor nodes join_gaps laid through doors and passages off the lattice
        self.graph = InformativeGraph(self.map.shape, self.position, cfg)
        self.current = 0
        self.frontiers: FrontierMap | None = None
        self._sense()

    def _sense(self) -> int:
        """Scan at the robot's position and update frontiers and graph; return frontiers observed."""
        cfg = self.config
        self.known_reachable += scan(self.belief, self.map.free, self.reachable, self.position,
                                     cfg.sensor_range, cfg.num_rays, cfg.max_wall_cells)
        box = scan_bounds(self.position, cfg.sensor_range, self.map.shape)
        if self.frontiers is None:
            self.frontiers = FrontierMap(self.belief, cfg.frontier_block)
            observed = 0
        else:
            b = self.frontiers.block
            # Frontier flags can change one block beyond the changed cells.
            bx0, bx1 = max(0, box[0] // b - 1), box[1] // b + 2
            by0, by1 = max(0, box[2] // b - 1), box[3] // b + 2
            before = self.frontiers.frontier[by0:by1, bx0:bx1].copy()
            self.frontiers.update(self.belief, box)
            observed = int((before & ~self.frontiers.frontier[by0:by1, bx0:bx1]).sum())
        self.graph.update_all(self.belief, self.frontiers, box)
        self.current = max(0, self.graph.node_at(*self.position))
        self.join_gaps()
        return observed

    def join_gaps(self) -> int:
        """Where the profile says so (``connect_gaps``), join to the graph every node the robot
        can reach on the grid but not on the graph (a door off the lattice:
        :func:`deepexplore.graph.anchors.connect_reachable`); the anchors added."""
        if not self.config.connect_gaps:
            return 0
        spacing = lattice_spacing(self.map.shape, self.config)
        added = connect_reachable(self.graph, self.belief, self.frontiers, self.position, self.current, spacing)
        self.gap_anchors += added
        return added

    def move_to(self, node: int) -> MoveResult:
        """Drive to neighbour ``node`` of the current node, scan, update; return what happened."""
        g = self.graph
        if not (0 <= node < g.n) or not g.is_neighbour(self.current, node):
            raise InvalidMoveError(
                f"node {node} is not a collision-free neighbour of the robot's node {self.current}; "
                f"valid waypoints: {self.neighbour_nodes().tolist()}"
            )
        target = (int(g.coords[node, 0]), int(g.coords[node, 1]))
        distance = float(np.hypot(target[0] - self.position[0], target[1] - self.position[1]))
        self.position = target
        self.travel_distance += distance
        self.steps += 1
        self.trajectory.append(target)
        known_before = self.known_reachable
        observed = self._sense()
        self.current = node
        g.mark_visited(node)
        return MoveResult(distance, observed, self.known_reachable - known_before, self.done)

    # ------------------------------------------------------------------ status
    @property
    def unknown_reachable(self) -> int:
        return self.num_reachable - self.known_reachable

    @property
    def explored_ratio(self) -> float:
        return self.known_reachable / max(1, self.num_reachable)

    @property
    def explored_disc(self) -> float | None:
        """Metric profiles: the known share (free or occupied, at the planning cell) of what a disc
        of ``robot_radius`` can reach on the map's own cells; None on the pixel profile. Beside
        ``explored_ratio`` (of the planning grid's own reachable area) it shows what planning on
        coarser cells gave up: space behind gaps that the planning grid closed."""
        if not self.config.metric:
            return None
        if self._disc_reach is None:
            self._disc_reach = disc_reachable_on(self.source_map, self.config.robot_radius)
        known = on_fine_cells(self.belief != UNKNOWN, self.map, self.source_map)
        reach = self._disc_reach
        return float((known & reach).sum() / max(1, reach.sum()))

    @property
    def done(self) -> bool:
        """The coverage criterion (:meth:`SimConfig.covered`) on the ground truth."""
        return self.config.covered(self.known_reachable, self.num_reachable)

    @property
    def exhausted(self) -> bool:
        """No node has utility left: nothing more can be learned by moving on the graph."""
        return not bool(self.graph.utility[: self.graph.n].any())

    @property
    def cell_size_m(self) -> float:
        """Metres per cell: the metric profile's, or the map's own in the small profile (which
        counts in cells of any map; 1 for Dungeon PNGs and generated maps, i.e. pixels)."""
        return self.config.resolution if self.config.metric else float(self.map.resolution)

    def frontier_candidates(self, reachable: np.ndarray | None = None) -> np.ndarray:
        """Nodes worth going to (:func:`deepexplore.graph.informative.frontier_candidates`):
        utility > 0, else any node still seeing a frontier; among ``reachable``, never the
        robot's own node."""
        return frontier_candidates(self.graph, self.current, reachable)

    def anchor_frontier(self) -> int | None:
        """The rescue when the planners find nothing on the graph: add anchor nodes up to the
        nearest frontier the robot can drive to (:func:`deepexplore.graph.anchors.anchor_frontier`)
        and return its node, or None when no such frontier is left. Call it at a node."""
        spacing = lattice_spacing(self.map.shape, self.config)
        node = anchor_frontier(self.graph, self.belief, self.frontiers, self.position, self.current, spacing)
        if node is not None:
            self.anchor_rescues += 1
        return node

    def rescue_step(self) -> int | None:
        """When the planner finds nothing on its graph: the first step towards the frontier that
        the graph missed (:meth:`anchor_frontier` adds the nodes), or None if none is left."""
        node = self.anchor_frontier()
        if node is None or node == self.current:
            return None
        _, pred = self.graph.shortest_paths(self.current)
        return first_step_towards(pred, self.current, node)

    def neighbour_nodes(self) -> np.ndarray:
        """Node indices of the collision-free neighbours of the robot's node (itself included)."""
        return self.graph.out_neighbours(self.current)

    # ------------------------------------------------------------------ observations
    def observation(self) -> GraphObs:
        """The informative graph as the policy reads it (N = number of nodes, no padding)."""
        g = self.graph
        n = g.n
        cfg = self.config
        neighbors, mask = g.neighbour_arrays()
        path_length = g.path_lengths(self.current)
        cost_to_go = frontier_cost_to_go(g, self.current, np.isfinite(path_length))
        feats = node_features(g.coords[:n], g.utility[:n], g.visited, path_length, cfg, cost_to_go)
        return GraphObs(node_features=feats, neighbors=neighbors, neighbor_mask=mask, current=self.current)

    @property
    def ground_truth(self) -> GroundTruth:
        """What only the simulator knows (:class:`GroundTruth`): for privileged planners only."""
        return GroundTruth(self)

    def critic_observation(self, obs: GraphObs) -> GraphObs:
        """The ground-truth graph observation matching informative observation ``obs``."""
        return self.ground_truth.graph.observation(self.graph, int(obs["current"]), obs["neighbors"],
                                                   obs["neighbor_mask"])

    def known_free(self) -> np.ndarray:
        return self.belief == FREE
