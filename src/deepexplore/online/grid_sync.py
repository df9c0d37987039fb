"""The engine's planning grid, kept in step with the robot's grid: the resolution read as the
decimal it was sent as and the origin kept on the first grid's lattice, the planning frame and
its size limits, the robot snapped to a free cell, the frontiers and informative graph brought
up to date (incrementally or rebuilt, the old graph's anchors laid again), the robot's node, the
gaps joined, and the graph's marks (visited nodes, nodes near blacklisted goals) kept across
rebuilds. :class:`GridSync` owns the :class:`~deepexplore.online.belief_state.BeliefState` the
planners read.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial import cKDTree

from deepexplore.graph.anchors import connect_reachable
from deepexplore.graph.informative import InformativeGraph
from deepexplore.online.belief_state import BeliefState, _Graph
from deepexplore.online.engine_config import EngineConfig
from deepexplore.online.goal_watch import GoalWatch
from deepexplore.sensing.belief import FREE, UNKNOWN
from deepexplore.sensing.frontiers import FrontierMap
from deepexplore.sensing.occupancy import GridError, OccupancyGrid, PlanningFrame, frame_covering
from deepexplore.sensing.raycast import segment_clear
from deepexplore.sim.explorer import lattice_spacing

#: The most cells a planning grid may have (a 700 m x 700 m floor at 0.1 m cells); checked from
#: the grid's extent before the planning belief is allocated.
MAX_PLANNING_CELLS = 50_000_000
#: The widest inflation, in the grid's own cells (robot_radius / resolution): its kernel and the
#: per-cell disc test grow with it (500 cells: a 10 m robot on a 2 cm grid).
MAX_INFLATION_CELLS = 500


def _sent_decimal(value: float) -> float:
    """``value``, or where it is exactly a float32 (a ROS message's ``float32`` field: the
    OccupancyGrid's resolution), the shortest decimal that float32 stands for (0.03 for
    0.029999999329447746); a float64 that is no float32 (0.03 itself) is kept as it is."""
    single = np.float32(value)
    if not np.isfinite(single) or float(single) != value:
        return value
    return float(str(single))  # numpy prints a float32 as its shortest round-tripping decimal


#: How far (in the grid's cells) an origin may lie off the first grid's cell lattice and still
#: be taken as on it: float rounding of origins computed in float32, not a shifted map.
LATTICE_TOLERANCE = 1e-4


def _on_lattice(value: float, anchor: float, cell: float) -> float:
    """``value`` moved onto ``anchor + k * cell`` when it lies within LATTICE_TOLERANCE cells of it."""
    k = (value - anchor) / cell
    n = round(k)
    return anchor + n * cell if abs(k - n) <= LATTICE_TOLERANCE and k != n else value


class GridSync:
    """The planning grid of one exploration, kept in step with the robot's grids.

    ``state`` (the :class:`~deepexplore.online.belief_state.BeliefState`) and ``frame`` (the
    :class:`~deepexplore.sensing.occupancy.PlanningFrame`) are None until the first grid;
    ``sim_config`` is the profile at the planning cell the first grid chose. The blacklist it
    marks on the graph is ``goals``'.
    """

    def __init__(self, config: EngineConfig, goals: GoalWatch) -> None:
        self.config = config
        self.goals = goals
        self.sim_config = config.sim_config  # set to the planning cell's by the first grid
        self._align = 1
        self.reset()

    def reset(self) -> None:
        """Forget the grid: the next one starts a new planning frame."""
        self.state: BeliefState | None = None
        self.frame: PlanningFrame | None = None
        self._anchor: tuple[float, float] | None = None
        self._resolution = 0.0
        self._visited_m: set[tuple[float, float]] = set()
        self.cell_frontiers: FrontierMap | None = None

    def exact(self, grid: OccupancyGrid) -> OccupancyGrid:
        """``grid`` with its resolution as the decimal it was sent as, and its origin on the lattice
        of the first grid's cells where it lies within rounding of it.

        ``nav_msgs/OccupancyGrid`` carries the resolution as a float32: a 0.03 m map arrives as
        0.029999999329447746 m. Planning cells of three such cells, laid from the first grid's
        origin, then drift from the fine cells by 2e-8 of a cell per cell: 15 m from the origin
        every fine cell overlaps its neighbouring planning cell by a sliver, so walls grow by a
        planning cell (the conservative rule: any occupied share blocks), and the planning frame
        gains a row of unknown slivers beyond the map's edge whose free neighbours are frontiers
        no scan can clear (the warehouse map's bottom edge: 161 of them, and the robot drove
        between them for ever)."""
        r = _sent_decimal(grid.resolution)
        origin = grid.origin
        if self._anchor is not None:
            origin = tuple(_on_lattice(v, a, r) for v, a in zip(origin[:2], self._anchor, strict=True)) + origin[2:]
        if r == grid.resolution and origin == grid.origin:
            return grid
        return OccupancyGrid(grid.data, r, origin, grid.free_thresh, grid.occupied_thresh)

    def frame_for(self, grid: OccupancyGrid) -> PlanningFrame:
        if self._anchor is None:
            self._anchor = (grid.origin[0], grid.origin[1])
            # Metric profiles plan on the cell chosen from this grid and the robot (or planning_cell).
            self.sim_config = cfg = self.config.sim_config.for_map(grid.resolution)
            self._resolution = float(cfg.resolution) if cfg.metric else grid.resolution
            spacing = cfg.node_spacing
            self._align = int(spacing) if spacing is not None and float(spacing).is_integer() else 1
        self._check_size(grid)
        return frame_covering(grid, self._resolution, self._anchor, self._align)

    def _check_size(self, grid: OccupancyGrid) -> None:
        """Refuse (GridError) a planning grid or an inflation too large to hold, from the sizes,
        before anything of that size is allocated; the message names the limit."""
        R, r = self._resolution, grid.resolution
        cells = (grid.width * r / R + self._align + 2) * (grid.height * r / R + self._align + 2)
        if cells > MAX_PLANNING_CELLS:
            raise GridError(f"the {grid.width * r:g} m x {grid.height * r:g} m grid on {R:g} m planning cells would "
                            f"be {cells:,.0f} cells, more than MAX_PLANNING_CELLS = {MAX_PLANNING_CELLS:,}; plan on "
                            "coarser cells (planning_cell) or send a smaller map")
        inflation = self.config.robot_radius / min(r, R)
        if inflation > MAX_INFLATION_CELLS:
            raise GridError(f"robot_radius {self.config.robot_radius:g} m is {inflation:,.0f} cells of this "
                            f"{min(r, R):g} m grid, more than MAX_INFLATION_CELLS = {MAX_INFLATION_CELLS}")

    def snap(self, belief: np.ndarray, frame: PlanningFrame,
              xy: tuple[float, float]) -> tuple[tuple[int, int] | None, str]:
        """(free cell to plan from, note); (None, why) when there is none within snap_radius."""
        R = frame.resolution
        h, w = frame.shape
        reach = self.config.snap_radius + R
        x0, y0 = frame.corner
        if not (x0 - reach <= xy[0] <= x0 + w * R + reach and y0 - reach <= xy[1] <= y0 + h * R + reach):
            # Farther off the map than any snap (and, at 1e308 m, no cell index at all).
            return None, (f"the robot at ({xy[0]:.6g}, {xy[1]:.6g}) is outside the map (x {x0:.2f} to "
                          f"{x0 + w * R:.2f}, y {y0:.2f} to {y0 + h * R:.2f} m) by more than snap_radius "
                          f"{self.config.snap_radius:g} m")
        col, row = frame.cell_of(*xy)
        if frame.contains(col, row) and belief[row, col] == FREE:
            return (col, row), ""
        n = int(math.ceil(self.config.snap_radius / R)) + 1
        r0, r1, c0, c1 = max(0, row - n), min(h, row + n + 1), max(0, col - n), min(w, col + n + 1)
        rows, cols = np.nonzero(belief[r0:r1, c0:c1] == FREE) if r0 < r1 and c0 < c1 else ((), ())
        where = ("outside the map" if not frame.contains(col, row)
                 else "in an (inflated) obstacle" if belief[row, col] != UNKNOWN else "on unknown cells")
        if len(rows):
            centres = frame.world_of_cells(np.stack([cols + c0, rows + r0], axis=1))
            d = np.hypot(centres[:, 0] - xy[0], centres[:, 1] - xy[1])
            i = int(np.argmin(d))
            if d[i] <= self.config.snap_radius + 1e-9:
                cell = (int(cols[i] + c0), int(rows[i] + r0))
                return cell, (f"the robot at ({xy[0]:.2f}, {xy[1]:.2f}) is {where}: planning from the free cell "
                              f"at ({centres[i, 0]:.2f}, {centres[i, 1]:.2f}), {d[i]:.2f} m away")
        return None, (f"the robot at ({xy[0]:.2f}, {xy[1]:.2f}) is {where} and no free cell lies within "
                      f"snap_radius {self.config.snap_radius:g} m (robot radius {self.config.robot_radius:g} m)")

    def sync(self, frame: PlanningFrame, belief: np.ndarray, cell: tuple[int, int]) -> str:
        """Bring frontiers and graph up to ``belief``; return what was done."""
        st = self.state
        if st is None or frame != self.frame:
            kind = "init" if st is None else "rebuild: growth"
            self._rebuild(frame, belief, cell)
            return kind
        changed = belief != st.belief
        if not changed.any():
            return "unchanged"
        if (st.belief[changed] == FREE).any():
            # A free cell stopped being free: clear edges may now be blocked and nodes stand in
            # walls, which the incremental update (known cells never change) cannot undo.
            self._rebuild(frame, belief, cell)
            return "rebuild: flip"
        rows, cols = np.nonzero(changed.any(axis=1))[0], np.nonzero(changed.any(axis=0))[0]
        box = (int(cols[0]), int(cols[-1]), int(rows[0]), int(rows[-1]))
        st.belief = belief
        st.frontiers.update(belief, box)
        if self.cell_frontiers is not st.frontiers:
            self.cell_frontiers.update(belief, box)
        st.graph.update_all(belief, st.frontiers, box)
        self.mark_blacklisted()
        return "incremental"

    def _rebuild(self, frame: PlanningFrame, belief: np.ndarray, cell: tuple[int, int]) -> None:
        """Frontiers and graph from scratch, the robot's cell as the graph's extra node."""
        cfg = self.sim_config
        frontiers = FrontierMap(belief, cfg.frontier_block)
        # Done is decided on frontier cells (blocks of one cell), whatever blocks the planners use.
        self.cell_frontiers = frontiers if frontiers.block == 1 else FrontierMap(belief, 1)
        graph = _Graph(frame.shape, cell, cfg)
        h, w = frame.shape
        graph.update_all(belief, frontiers, (0, w - 1, 0, h - 1))
        self._keep_anchors(graph, belief, frontiers, frame)
        if self.state is None:
            self.state = BeliefState(cfg, belief, frontiers, graph)
        else:
            self.state.belief, self.state.frontiers, self.state.graph = belief, frontiers, graph
        self.frame = frame
        self._remark_visited()
        self.mark_blacklisted()

    def _keep_anchors(self, graph: InformativeGraph, belief: np.ndarray, frontiers: FrontierMap,
                      frame: PlanningFrame) -> None:
        """Lay the old graph's anchor nodes (doors joined, rescues) again in the rebuilt one, at
        the same places in metres where they are still free: a rebuild (SLAM flipped a cell, the
        grid grew) then changes the graph only where the map changed, not wherever the gaps
        would be joined again from the robot's new position."""
        old = self.state.graph if self.state is not None else None
        if old is None or not old.num_anchors:
            return
        anchors = old.coords[: old.n][old.keys[: old.n] > old.num_lattice]
        cells = np.asarray([frame.cell_of(x, y) for x, y in self.frame.world_of_cells(anchors)], dtype=np.int64)
        h, w = frame.shape
        inside = (cells[:, 0] >= 0) & (cells[:, 0] < w) & (cells[:, 1] >= 0) & (cells[:, 1] < h)
        cells = cells[inside]
        cells = cells[belief[cells[:, 1], cells[:, 0]] == FREE]
        if len(cells):
            graph.add_anchors_all(belief, frontiers, cells)

    def locate(self, cell: tuple[int, int], kind: str) -> str:
        """Set the robot's node: the nearest node a clear segment from the robot reaches,
        else the robot's own cell as the extra node of a rebuilt graph. Returns ``kind``, or
        ``rebuild: relocate`` when it rebuilt."""
        st = self.state
        node = self._nearest_clear_node(cell)
        if node is None:
            self._rebuild(self.frame, st.belief, cell)
            kind = "rebuild: relocate"
            node = self._nearest_clear_node(cell)
        g = st.graph
        st.current = int(node)
        st.position = cell
        st.at_node = bool(np.abs(g.coords[node] - np.asarray(cell)).max() <= 1)
        return kind

    def spacing(self) -> float:
        return lattice_spacing(self.frame.shape, self.sim_config)

    def join_gaps(self, cell: tuple[int, int]) -> int:
        """The simulator's rule (``Explorer.join_gaps``): nodes the robot reaches on the grid
        but not on the graph get anchors through the gap (a door off the lattice). Returns
        the anchors added (0 when the profile does not join gaps)."""
        added = 0
        if self.sim_config.connect_gaps:
            st = self.state
            added = connect_reachable(st.graph, st.belief, st.frontiers, cell, st.current, self.spacing())
            if added:
                self._remark_visited()  # anchors laid again after a rebuild keep their guidepost
        return added

    def _nearest_clear_node(self, cell: tuple[int, int]) -> int | None:
        st = self.state
        g = st.graph
        c = g.coords[: g.n]
        d2 = ((c - np.asarray(cell)) ** 2).sum(axis=1)
        xs = g.xs
        spacing = float(np.diff(xs).max()) if len(xs) > 1 else float(max(st.belief.shape))
        near = np.nonzero(d2 <= (2.0 * spacing) ** 2)[0]
        for i in near[np.argsort(d2[near], kind="stable")][:16]:
            if segment_clear(st.belief, cell[0], cell[1], c[i, 0], c[i, 1]):
                return int(i)
        return None

    # ------------------------------------------------------------------ guidepost, blacklist
    def mark_visited(self) -> None:
        st = self.state
        if st.at_node:
            st.graph.mark_visited(st.current)
            x, y = self.frame.world_of(*st.graph.coords[st.current])
            self._visited_m.add((round(x, 3), round(y, 3)))

    def _nodes_near(self, points_m: list[tuple[float, float]] | set, radius_cells: float) -> np.ndarray:
        """Indices of graph nodes within ``radius_cells`` of any of the map-frame points."""
        st = self.state
        g = st.graph
        if not points_m or g.n == 0:
            return np.zeros(0, dtype=np.int64)
        f = self.frame
        pts = np.asarray(sorted(points_m), dtype=np.float64)
        cells = np.stack([(pts[:, 0] - f.corner[0]) / f.resolution - 0.5,
                          f.shape[0] - 0.5 - (pts[:, 1] - f.corner[1]) / f.resolution], axis=1)
        hits = cKDTree(g.coords[: g.n]).query_ball_point(cells, radius_cells + 1e-9)
        return np.unique(np.concatenate([np.asarray(h, dtype=np.int64) for h in hits]))

    def _remark_visited(self) -> None:
        g = self.state.graph
        for i in self._nodes_near(self._visited_m, 1.0):
            g.mark_visited(int(i))

    def mark_blacklisted(self) -> None:
        g = self.state.graph
        for i in self._nodes_near(self.goals.blacklist_m, self.config.blacklist_radius / self.frame.resolution):
            if not g.visited_keys[g.keys[i]]:
                g.mark_visited(int(i))
