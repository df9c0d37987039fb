"""The simulator bridge's robot, without ROS: a :class:`~deepexplore.online.simrobot.SimRobot`
that drives to its waypoints at a given speed instead of teleporting.

:class:`DrivingRobot` plans a route to each waypoint over the cells its own belief knows to be
free (4-connected, as a conservative navigation stack would: it never drives into unknown
space), straightens it into segments whose every cell is known free, and moves along them at
``speed_mps``, scanning every ``scan_spacing_m`` metres and on arrival. A waypoint in a wall or
outside the map, or one it has no known free route to, is refused: the robot stops where it is
and ``last_refusal`` says why. A waypoint on cells it has not seen yet (a frontier cell) is
reached at the known free cell nearest to it within ``goal_tolerance_m``.

:func:`bridge_robot` builds one from the bridge's parameters (a map spec or a ROS YAML, a start
in metres, the published resolution).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from deepexplore.maps import load_map
from deepexplore.maps.gridmap import GridMap
from deepexplore.online.simrobot import SimRobot
from deepexplore.ros.params import BridgeParams, ParamError
from deepexplore.sensing.belief import FREE, OCCUPIED, UNKNOWN
from deepexplore.sensing.occupancy import OccupancyGrid
from deepexplore.sensing.raycast import segment_clear
from deepexplore.sensing.reach import grid_path, grid_reach

#: The most cells the bridge publishes (a 250 m x 250 m floor at 0.05 m).
MAX_CELLS = 25_000_000


class DrivingRobot(SimRobot):
    """A :class:`SimRobot` that drives (see the module docstring). Positions are in cells of
    the fine grid, ``(column, row)`` with the cell centre at whole numbers; ``pose`` and every
    argument are metres in the map frame."""

    def __init__(self, gridmap: GridMap, upsample: int = 8, pad: tuple[int, int] = (0, 0),
                 origin: tuple[float, float] | None = None, sensor_range_m: float = 10.0, num_rays: int = 1440,
                 seed: int = 0, robot_radius: float = 0.0, speed_mps: float = 2.0, scan_spacing_m: float = 0.2,
                 goal_tolerance_m: float = 0.4) -> None:
        super().__init__(gridmap, upsample=upsample, pad=pad, origin=origin, sensor_range_m=sensor_range_m,
                         num_rays=num_rays, seed=seed, robot_radius=robot_radius)
        if not speed_mps > 0:
            raise ValueError(f"speed_mps must be > 0, got {speed_mps!r}")
        self.speed_mps = float(speed_mps)
        self.scan_spacing_m = float(scan_spacing_m)
        self.goal_tolerance_m = float(goal_tolerance_m)
        self.position = np.asarray(self.cell, dtype=np.float64)
        self.yaw = 0.0
        self.route: list[tuple[int, int]] = []   # corners still to drive to, cells
        self.target: tuple[float, float] | None = None  # the waypoint (metres) being driven to
        self.state = "idle"                      # idle | driving | arrived | refused
        self.refusals = 0
        self.last_refusal = ""
        self.scans = 0
        self._since_scan = 0.0
        self.scan()

    # ------------------------------------------------------------------ frames
    @property
    def pose(self) -> tuple[float, float]:
        h = self.free.shape[0]
        return (float(self.origin[0] + (self.position[0] + 0.5) * self.resolution),
                float(self.origin[1] + (h - self.position[1] - 0.5) * self.resolution))

    def cell_of(self, xy: tuple[float, float]) -> tuple[int, int]:
        """(column, row) of the fine cell holding the map-frame point ``xy`` (may lie outside)."""
        h = self.free.shape[0]
        return (math.floor((xy[0] - self.origin[0]) / self.resolution),
                h - 1 - math.floor((xy[1] - self.origin[1]) / self.resolution))

    def scan(self) -> None:
        super().scan()
        self.scans += 1
        self._since_scan = 0.0

    # ------------------------------------------------------------------ commands
    def drive_to(self, xy: tuple[float, float]) -> str:
        """Start driving to the waypoint ``xy``; "" when accepted, else why it was refused (the
        robot then stops). The same waypoint again while driving or there changes nothing."""
        xy = (float(xy[0]), float(xy[1]))
        if self.target is not None and self.state in ("driving", "arrived") and \
                math.hypot(xy[0] - self.target[0], xy[1] - self.target[1]) < 1e-6:
            return ""
        reason = self._route_to(xy)
        if reason:
            self.stop()
            self.state = "refused"
            self.refusals += 1
            self.last_refusal = reason
            self.target = xy
            return reason
        self.target = xy
        self.state = "driving" if self.route else "arrived"
        return ""

    def stop(self) -> None:
        """Stop where the robot is (it stays on its current cell)."""
        self.route = []
        self.position = np.asarray(self.cell, dtype=np.float64)
        self.state = "idle"
        self.target = None

    def _route_to(self, xy: tuple[float, float]) -> str:
        col, row = self.cell_of(xy)
        h, w = self.free.shape
        if not (0 <= row < h and 0 <= col < w) or not self.free[row, col]:
            where = "outside the map" if not (0 <= row < h and 0 <= col < w) else "in a wall"
            return f"waypoint ({xy[0]:.2f}, {xy[1]:.2f}) is {where}: not in free space"
        known = self.belief == FREE
        dist, parent = grid_reach(self.belief, self.cell[0], self.cell[1])
        end = (col, row)
        if dist[row, col] < 0:  # unknown or cut off: the nearest reached known cell within tolerance
            n = int(math.ceil(self.goal_tolerance_m / self.resolution))
            r0, r1, c0, c1 = max(0, row - n), min(h, row + n + 1), max(0, col - n), min(w, col + n + 1)
            rows, cols = np.nonzero(dist[r0:r1, c0:c1] >= 0)
            d = np.hypot(rows + r0 - row, cols + c0 - col) * self.resolution
            ok = d <= self.goal_tolerance_m + 1e-9
            if not ok.any():
                return (f"waypoint ({xy[0]:.2f}, {xy[1]:.2f}) has no route over known free cells "
                        f"(nor a reachable known free cell within goal_tolerance {self.goal_tolerance_m:g} m)")
            i = int(np.argmin(np.where(ok, d, np.inf)))
            end = (int(cols[i] + c0), int(rows[i] + r0))
        path = [(int(x), int(y)) for x, y in grid_path(parent, self.free.shape, end)]
        self.route = self._straighten(path, known)
        return ""

    def _straighten(self, path: list[tuple[int, int]], known: np.ndarray) -> list[tuple[int, int]]:
        """Corners of ``path`` such that each segment between them crosses only known free cells."""
        belief = np.where(known, FREE, OCCUPIED).astype(np.uint8)
        corners: list[tuple[int, int]] = []
        i = 0
        while i < len(path) - 1:
            j = i + 1
            while j + 1 < len(path) and segment_clear(belief, *path[i], *path[j + 1]):
                j += 1
            corners.append(path[j])
            i = j
        return corners

    # ------------------------------------------------------------------ motion
    def advance(self, dt: float) -> float:
        """Drive for ``dt`` seconds along the route (scanning as it goes); the metres driven."""
        budget = self.speed_mps * max(0.0, float(dt)) / self.resolution  # cells
        moved = 0.0
        spacing = self.scan_spacing_m / self.resolution
        while budget > 1e-9 and self.route:
            goal = np.asarray(self.route[0], dtype=np.float64)
            delta = goal - self.position
            d = float(np.hypot(*delta))
            if d > 1e-9:
                self.yaw = math.atan2(-delta[1], delta[0])  # rows grow downwards, y upwards
            step = min(d, budget, max(spacing - self._since_scan, 1e-3))
            self.position = self.position + (delta / d * step if d > 1e-9 else 0.0)
            budget -= step
            moved += step
            self._since_scan += step
            if d - step <= 1e-9:
                self.position = goal
                self.route.pop(0)
            cell = (int(round(self.position[0])), int(round(self.position[1])))
            if self.free[cell[1], cell[0]]:  # a segment's corner may graze a wall cell: not entered
                self.cell = cell
            if self._since_scan >= spacing - 1e-9:
                self.scan()
        if not self.route and self.state == "driving":
            self.state = "arrived"
            self.scan()
        metres = moved * self.resolution
        self.distance_m += metres
        return metres

    # ------------------------------------------------------------------ what SLAM publishes
    def published_grid(self, grow: bool = False, chunk_m: float = 1.0, flip_fraction: float = 0.0) -> OccupancyGrid:
        """The belief as SLAM would publish it: whole, or (``grow``) cropped to its known part
        in ``chunk_m`` steps (so origin and size change as it grows), with ``flip_fraction`` of
        the known cells flipped free <-> occupied (fresh noise each call; 0: none)."""
        b = self.belief
        h, w = b.shape
        r = self.resolution
        r0, r1, c0, c1 = 0, h, 0, w
        if grow:
            known = b != UNKNOWN
            rows, cols = np.nonzero(known.any(axis=1))[0], np.nonzero(known.any(axis=0))[0]
            c = max(1, round(chunk_m / r))
            r0, r1 = max(0, (rows[0] // c - 1) * c), min(h, (rows[-1] // c + 2) * c)
            c0, c1 = max(0, (cols[0] // c - 1) * c), min(w, (cols[-1] // c + 2) * c)
        sub = b[r0:r1, c0:c1]
        if flip_fraction > 0:
            sub = sub.copy()
            cells = np.argwhere(sub != UNKNOWN)
            n = int(len(cells) * flip_fraction)
            if n:
                flip = cells[self.rng.choice(len(cells), size=n, replace=False)]
                was = sub[flip[:, 0], flip[:, 1]]
                sub[flip[:, 0], flip[:, 1]] = np.where(was == FREE, OCCUPIED, FREE)
        return OccupancyGrid.from_belief(sub, r, (self.origin[0] + c0 * r, self.origin[1] + (h - r1) * r))


#: The cell the bridge publishes at by default (``~resolution`` 0): the common SLAM resolution.
DEFAULT_PUBLISHED_CELL = 0.05


def upsampling(map_cell: float, resolution: float) -> int:
    """How many published cells the bridge lays along one cell of the map: ``resolution`` must
    divide ``map_cell`` (a ParamError names the fix); ``resolution`` 0 picks the whole fraction
    of the map's cell nearest to 0.05 m (0.05 m on 0.05, 0.1 or 0.4 m maps; the map's own cell
    on a 0.04491 m plan, which 0.05 m does not divide)."""
    if resolution <= 0:
        return max(1, round(map_cell / DEFAULT_PUBLISHED_CELL))
    k = map_cell / resolution
    if abs(k - round(k)) > 1e-6 or round(k) < 1:
        raise ParamError(f"~resolution {resolution:g} m must divide the map's cell of {map_cell:g} m "
                         f"a whole number of times; set ~resolution to {map_cell:g} or "
                         f"{map_cell:g} / N, or to 0 (the whole fraction of the map's cell nearest to "
                         f"{DEFAULT_PUBLISHED_CELL:g} m)")
    return int(round(k))


def bridge_robot(params: BridgeParams) -> DrivingRobot:
    """The bridge's robot for its parameters; a ParamError names the parameter to fix."""
    try:
        gm = load_map(params.map)
    except (ValueError, OSError) as exc:
        raise ParamError(f"~map {params.map!r}: {exc}") from None
    k = upsampling(gm.resolution, params.resolution)
    pad = params.pad_cells()
    cells = (gm.height * k + pad[0]) * (gm.width * k + pad[1])
    if cells > MAX_CELLS:
        raise ParamError(f"~map {params.map!r} at ~resolution {gm.resolution / k:g} m is {cells} cells "
                         f"(at most {MAX_CELLS}); use a smaller map or a coarser ~resolution")
    start = params.start_xy()
    if start is not None:
        col = math.floor((start[0] - gm.origin[0]) / gm.resolution)
        row = gm.height - 1 - math.floor((start[1] - gm.origin[1]) / gm.resolution)
        try:
            gm = dataclasses.replace(gm, start=(col, row))
        except ValueError as exc:
            raise ParamError(f"~start {params.start!r}: {exc}") from None
    return DrivingRobot(gm, upsample=k, pad=pad, sensor_range_m=params.sensor_range_m, num_rays=params.num_rays,
                        seed=params.seed, robot_radius=params.robot_radius, speed_mps=params.speed_mps,
                        scan_spacing_m=params.scan_spacing,
                        goal_tolerance_m=params.goal_tolerance)
