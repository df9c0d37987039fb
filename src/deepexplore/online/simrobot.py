"""A simulated robot for the engine: a ground truth at a robot's map resolution, a lidar on it,
and the OccupancyGrid its SLAM would publish.

The tests' closed loops and ``benchmarks/bench_engine.py`` drive the engine with it (the
planned ROS simulator bridge would publish the same grid). It stands in for a robot and its
SLAM only: it teleports to each waypoint it is given (which must be free) and scans there.
"""

from __future__ import annotations

import math

import numpy as np

from deepexplore.maps.gridmap import GridMap
from deepexplore.sensing.belief import FREE, OCCUPIED, UNKNOWN, new_belief
from deepexplore.sensing.lidar import scan
from deepexplore.sensing.occupancy import OccupancyGrid, inflation_kernel
from deepexplore.sensing.reach import disc_reachable


class SimRobot:
    """A robot on ``gridmap`` (ground truth) seen at ``1 / upsample`` of its cell size.

    ``pad`` (rows, columns) adds that many wall cells of the fine grid above and left of the
    map, so that the map's walls do not fall on the planning grid's cell boundaries (the
    engine anchors its planning grid at the first grid's origin). ``origin`` is the fine
    grid's lower-left corner in metres (default: the map's, moved left by the padding).
    ``robot_radius`` (m) sets the area ``explored`` counts: what a disc of that radius can
    cover (:func:`disc_reachable`); 0 counts the 4-connected free cells.
    """

    def __init__(self, gridmap: GridMap, upsample: int = 8, pad: tuple[int, int] = (0, 0),
                 origin: tuple[float, float] | None = None, sensor_range_m: float = 10.0, num_rays: int = 1440,
                 seed: int = 0, robot_radius: float = 0.0) -> None:
        k = int(upsample)
        self.resolution = float(gridmap.resolution) / k
        fine = np.repeat(np.repeat(gridmap.free, k, axis=0), k, axis=1)
        self.free = np.pad(fine, ((pad[0], 0), (pad[1], 0)))
        self.cell = (gridmap.start[0] * k + k // 2 + pad[1], gridmap.start[1] * k + k // 2 + pad[0])
        self.reachable = disc_reachable(self.free, self.cell, inflation_kernel(robot_radius, self.resolution))
        self.belief = new_belief(self.free.shape)
        if origin is None:
            origin = (gridmap.origin[0] - pad[1] * self.resolution, gridmap.origin[1])
        self.origin = (float(origin[0]), float(origin[1]))
        self.sensor_range = sensor_range_m / self.resolution
        self.num_rays = int(num_rays)
        self.rng = np.random.default_rng(seed)
        self.distance_m = 0.0

    @property
    def pose(self) -> tuple[float, float]:
        """The robot's position (x, y) in metres in the map frame (its cell's centre)."""
        h = self.free.shape[0]
        return (self.origin[0] + (self.cell[0] + 0.5) * self.resolution,
                self.origin[1] + (h - self.cell[1] - 0.5) * self.resolution)

    def scan(self) -> None:
        """One 360-degree lidar scan from the robot's cell into its belief."""
        scan(self.belief, self.free, self.reachable, self.cell, self.sensor_range, self.num_rays, 10)

    def grid(self, slam: bool = False, flip_fraction: float = 5e-4, chunk_m: float = 1.0,
             crop: bool = True) -> OccupancyGrid:
        """The robot's map: the whole belief, or (``slam``) as SLAM publishes it: cropped to
        the known part in ``chunk_m`` steps (so it grows, origin included; ``crop=False``:
        whole) with ``flip_fraction`` of its known cells flipped free <-> occupied (fresh
        each call)."""
        r = self.resolution
        if not slam:
            return OccupancyGrid.from_belief(self.belief, r, self.origin)
        h, w = self.belief.shape
        r0, r1, c0, c1 = 0, h, 0, w
        if crop:
            known = self.belief != UNKNOWN
            rows, cols = np.nonzero(known.any(axis=1))[0], np.nonzero(known.any(axis=0))[0]
            c = max(1, round(chunk_m / r))
            r0, r1 = max(0, (rows[0] // c - 1) * c), min(h, (rows[-1] // c + 2) * c)
            c0, c1 = max(0, (cols[0] // c - 1) * c), min(w, (cols[-1] // c + 2) * c)
        sub = self.belief[r0:r1, c0:c1].copy()
        cells = np.argwhere(sub != UNKNOWN)
        flip = cells[self.rng.choice(len(cells), size=max(1, int(len(cells) * flip_fraction)), replace=False)]
        was = sub[flip[:, 0], flip[:, 1]]
        sub[flip[:, 0], flip[:, 1]] = np.where(was == FREE, OCCUPIED, FREE)
        return OccupancyGrid.from_belief(sub, r, (self.origin[0] + c0 * r, self.origin[1] + (h - r1) * r))

    def move_to(self, xy: tuple[float, float]) -> None:
        """Teleport to the waypoint ``xy`` (metres); a ValueError if it is not free."""
        h, w = self.free.shape
        col = math.floor((xy[0] - self.origin[0]) / self.resolution)
        row = h - 1 - math.floor((xy[1] - self.origin[1]) / self.resolution)
        if not (0 <= row < h and 0 <= col < w and self.free[row, col]):
            raise ValueError(f"waypoint {tuple(xy)} is not in free space")
        before = self.pose
        self.cell = (col, row)
        self.distance_m += math.dist(before, self.pose)

    @property
    def explored(self) -> float:
        """Known free share of the area the robot can reach (see ``robot_radius``)."""
        return float(((self.belief == FREE) & self.reachable).sum() / self.reachable.sum())
