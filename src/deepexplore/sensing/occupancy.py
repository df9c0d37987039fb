"""The robot's own occupancy grid (ROS ``nav_msgs/OccupancyGrid`` semantics) and its
conservative resampling onto the planning grid.

**Row order.** A ROS OccupancyGrid is row-major with row 0 at the map origin's y and y
growing with the row (bottom-up: row ``i`` spans ``origin_y + i * res ... + res``). The
package's grids (``GridMap.free``, the belief) are in image order: row 0 is the *top* row
(largest y), ``(x, y) = (column, row)`` in cells. :class:`OccupancyGrid` keeps the ROS order
(what a message carries); :class:`PlanningFrame` and :func:`resample` produce image order,
and :meth:`PlanningFrame.cell_of` / :meth:`PlanningFrame.world_of` convert metres to cells and
back. :func:`ros_to_belief` and :meth:`OccupancyGrid.from_belief` convert at full resolution.

**Values.** -1 is unknown; 0..100 is an occupancy probability in percent, read as ROS
map_server reads probabilities: ``p <= free_thresh`` is free, ``p >= occupied_thresh`` is
occupied, anything between is unknown. Values above 100 count as occupied (a wall never
opens), other negative values as unknown. Values are read as numbers whatever the array's
integer type: an int16 or int64 200 is occupied (stored as 100), -5 unknown (stored as -1);
only an int8 array is taken as it is. A uint8 buffer holding a message's raw bytes is the
int8 data seen unsigned: view it as int8 first (``data.view(np.int8)``), or its 255 (unknown)
would read as occupied.

**Resampling rule** (:func:`resample`): a planning cell is

- *occupied* if any fine cell overlapping it (by a positive area) is occupied, so a wall
  never opens, whatever the two resolutions and however the grids are offset;
- *free* if no fine cell in it is occupied and at least ``free_fraction`` of its area is
  covered by known free fine cells (thin free streaks that a lidar leaves in unknown space
  do not make a free cell); the share must also be above zero, so however small
  ``free_fraction`` is, a cell with no known-free area is never free;
- *unknown* otherwise. Planning cells outside the fine grid count their area as unknown.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache

import numba as nb
import numpy as np
from scipy import ndimage

from deepexplore.maps.loaders import MAX_RESOLUTION
from deepexplore.sensing.belief import FREE, OCCUPIED, UNKNOWN

ROS_UNKNOWN = -1
ROS_FREE = 0
ROS_OCCUPIED = 100

# Overlaps and boundaries closer than this (in planning cells) are rounding, not geometry.
_EPS = 1e-6


class GridError(ValueError):
    """An occupancy grid that cannot be used; the message says what to fix."""


def _finite(value: float, what: str) -> float:
    v = float(value)
    if not math.isfinite(v):
        raise GridError(f"{what} must be a finite number, got {value!r}")
    return v


@dataclass(frozen=True, eq=False)
class OccupancyGrid:
    """One occupancy grid as ROS publishes it on ``/map``.

    ``data`` is the ``(height, width)`` int8 array in ROS row order (row 0 at ``origin``'s
    y, rows going up in y); ``resolution`` is metres per cell; ``origin`` is the map frame
    position ``(x, y[, yaw])`` of the corner of cell (0, 0) (ROS ``info.origin``). A rotated
    origin (yaw != 0) is refused: SLAM packages publish axis-aligned grids, and planning on a
    rotated one would need every metre converted through the rotation.
    """

    data: np.ndarray
    resolution: float
    origin: tuple[float, ...] = (0.0, 0.0, 0.0)
    free_thresh: float = 0.196
    occupied_thresh: float = 0.65

    def __post_init__(self) -> None:
        data = np.asarray(self.data)
        if data.ndim != 2 or data.shape[0] < 1 or data.shape[1] < 1:
            raise GridError(f"occupancy data must be a non-empty 2-D (height, width) array, got shape {data.shape}; "
                            f"a flat message array goes through OccupancyGrid.from_flat(data, width, height, ...)")
        if data.dtype != np.int8:
            if not np.issubdtype(data.dtype, np.integer):
                raise GridError(f"occupancy data must be integers (-1 unknown, 0..100), got dtype {data.dtype}")
            # Not astype(int8), which wraps: 200 would become -56 (unknown) and 356 100.
            data = np.where(data > ROS_OCCUPIED, ROS_OCCUPIED, np.where(data < 0, ROS_UNKNOWN, data)).astype(np.int8)
        object.__setattr__(self, "data", np.ascontiguousarray(data))
        res = _finite(self.resolution, "resolution")
        if res <= 0:
            raise GridError(f"resolution must be > 0 metres per cell, got {self.resolution!r}")
        if res > MAX_RESOLUTION:
            raise GridError(f"resolution {res:g} metres per cell is coarser than MAX_RESOLUTION = {MAX_RESOLUTION:g} m "
                            "(the large profile's node spacing: several graph nodes would share a cell); a grid's "
                            "resolution is in metres (0.05 is 5 cm)")
        object.__setattr__(self, "resolution", res)
        origin = tuple(_finite(v, "origin") for v in self.origin)
        if len(origin) not in (2, 3):
            raise GridError(f"origin must be (x, y) or (x, y, yaw), got {self.origin!r}")
        if len(origin) == 3 and abs(math.remainder(origin[2], 2 * math.pi)) > 1e-6:
            raise GridError(f"the grid's origin has yaw {origin[2]:g} rad; only axis-aligned grids (yaw 0) are "
                            f"supported: publish the map unrotated (gmapping, slam_toolbox and cartographer do)")
        object.__setattr__(self, "origin", origin[:2] + (0.0,))
        free_t, occ_t = _finite(self.free_thresh, "free_thresh"), _finite(self.occupied_thresh, "occupied_thresh")
        if not 0.0 <= free_t < occ_t <= 1.0:
            raise GridError(f"need 0 <= free_thresh ({free_t:g}) < occupied_thresh ({occ_t:g}) <= 1")

    @classmethod
    def from_flat(cls, data: Sequence[int] | np.ndarray, width: int, height: int, resolution: float,
                  origin: Sequence[float] = (0.0, 0.0, 0.0), **thresholds: float) -> OccupancyGrid:
        """A grid from a message's flat row-major ``data`` of ``width * height`` values: a sequence
        or array of integers (read as numbers, see the module's **Values**), or the message's raw
        bytes (``bytes`` / ``bytearray``, taken as int8)."""
        if isinstance(data, (bytes, bytearray, memoryview)):
            flat = np.frombuffer(data, dtype=np.int8)
        else:
            try:
                flat = np.asarray(data).ravel()
            except (TypeError, ValueError) as e:
                raise GridError(f"occupancy data must be a flat sequence of integers, got {type(data).__name__} "
                                f"({e})") from None
            if flat.size and flat.dtype.kind == "f" and np.isfinite(flat).all() and (flat == np.round(flat)).all():
                flat = flat.astype(np.int64)  # whole numbers written as floats
            elif flat.size and not np.issubdtype(flat.dtype, np.integer):
                raise GridError(f"occupancy data must be integers (-1 unknown, 0..100), got dtype {flat.dtype}")
        if flat.size != int(width) * int(height):
            raise GridError(f"occupancy data has {flat.size} values, but width x height is {width} x {height}")
        return cls(flat.reshape(int(height), int(width)), resolution, tuple(origin), **thresholds)

    @classmethod
    def from_belief(cls, belief: np.ndarray, resolution: float,
                    origin: Sequence[float] = (0.0, 0.0, 0.0)) -> OccupancyGrid:
        """The grid of a package belief (image row order; 1 occupied, 127 unknown, 255 free)."""
        b = np.asarray(belief)
        data = np.full(b.shape, ROS_UNKNOWN, dtype=np.int8)
        data[b == FREE] = ROS_FREE
        data[b == OCCUPIED] = ROS_OCCUPIED
        return cls(data[::-1], resolution, tuple(origin))

    @property
    def height(self) -> int:
        return int(self.data.shape[0])

    @property
    def width(self) -> int:
        return int(self.data.shape[1])

    @property
    def thresholds(self) -> tuple[int, int]:
        """(largest free value, smallest occupied value) of ``data``."""
        free_v = math.floor(100.0 * self.free_thresh + 1e-9)
        occ_v = math.ceil(100.0 * self.occupied_thresh - 1e-9)
        return free_v, max(occ_v, free_v + 1)


def ros_to_belief(grid: OccupancyGrid) -> np.ndarray:
    """The grid at its own resolution as a package belief, in image row order (row 0 on top)."""
    free_v, occ_v = grid.thresholds
    d = grid.data[::-1]
    out = np.full(d.shape, UNKNOWN, dtype=np.uint8)
    out[(d >= 0) & (d <= free_v)] = FREE
    out[d >= occ_v] = OCCUPIED
    return out


@dataclass(frozen=True)
class PlanningFrame:
    """Where the planning grid lies: ``corner`` (x, y) of its lower-left corner in metres,
    ``resolution`` (metres per cell) and ``shape`` (rows, columns), rows in image order."""

    corner: tuple[float, float]
    resolution: float
    shape: tuple[int, int]

    def cell_of(self, x: float, y: float) -> tuple[int, int]:
        """The planning cell ``(column, row)`` that holds the map-frame point (may lie outside)."""
        h = self.shape[0]
        col = math.floor((x - self.corner[0]) / self.resolution)
        up = math.floor((y - self.corner[1]) / self.resolution)
        return int(col), int(h - 1 - up)

    def world_of(self, col: float, row: float) -> tuple[float, float]:
        """The map-frame centre (x, y) in metres of planning cell ``(column, row)``."""
        h = self.shape[0]
        return (self.corner[0] + (float(col) + 0.5) * self.resolution,
                self.corner[1] + (h - float(row) - 0.5) * self.resolution)

    def world_of_cells(self, cells: np.ndarray) -> np.ndarray:
        """(M, 2) map-frame centres of (M, 2) ``(column, row)`` cells."""
        c = np.asarray(cells, dtype=np.float64).reshape(-1, 2)
        out = np.empty_like(c)
        out[:, 0] = self.corner[0] + (c[:, 0] + 0.5) * self.resolution
        out[:, 1] = self.corner[1] + (self.shape[0] - c[:, 1] - 0.5) * self.resolution
        return out

    def contains(self, col: int, row: int) -> bool:
        return 0 <= row < self.shape[0] and 0 <= col < self.shape[1]


def frame_covering(grid: OccupancyGrid, resolution: float, anchor: tuple[float, float],
                   align: int = 1) -> PlanningFrame:
    """The smallest planning frame on the lattice of ``resolution``-metre cells through
    ``anchor`` that covers ``grid``, its left and top edges on multiples of ``align`` cells.

    Keeping the left and top edges (where the node lattice starts) on multiples of the node
    spacing keeps every lattice node at the same map-frame position when the grid grows.
    """
    r, R = grid.resolution, float(resolution)
    x0 = math.floor((grid.origin[0] - anchor[0]) / R + _EPS)
    x1 = math.ceil((grid.origin[0] + grid.width * r - anchor[0]) / R - _EPS)
    y0 = math.floor((grid.origin[1] - anchor[1]) / R + _EPS)
    y1 = math.ceil((grid.origin[1] + grid.height * r - anchor[1]) / R - _EPS)
    a = max(1, int(align))
    x0 = (x0 // a) * a
    y1 = -((-y1) // a) * a
    return PlanningFrame((anchor[0] + x0 * R, anchor[1] + y0 * R), R, (max(1, y1 - y0), max(1, x1 - x0)))


@lru_cache(maxsize=16)
def _axis_table(n: int, start: float, step: float, nc: int, cstart: float, cstep: float):
    """CSR table (ptr, planning index, overlap as a fraction of a planning cell) of the
    planning cells that each of ``n`` fine cells overlaps along one axis."""
    s = (start + np.arange(n) * step - cstart) / cstep  # fine cell i spans [s_i, e_i) planning cells
    e = s + step / cstep
    lo = np.floor(s + _EPS).astype(np.int64)
    hi = np.ceil(e - _EPS).astype(np.int64) - 1
    span = int(max(1, (hi - lo).max() + 1)) if n else 1
    j = lo[:, None] + np.arange(span)[None, :]
    w = np.minimum(e[:, None], j + 1.0) - np.maximum(s[:, None], j.astype(np.float64))
    ok = (j <= hi[:, None]) & (j >= 0) & (j < nc) & (w > _EPS)
    ptr = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(ok.sum(axis=1), out=ptr[1:])
    return ptr, j[ok].astype(np.int64), w[ok].astype(np.float64)


@lru_cache(maxsize=16)
def _axis_pairs(n: int, start: float, step: float, nc: int, cstart: float, cstep: float):
    """The table of :func:`_axis_table` as two (index, weight) pairs per fine cell (index
    ``nc``, a spare slot, where a cell overlaps fewer than two): fine cells no larger than
    planning cells overlap at most two."""
    ptr, idx, wt = _axis_table(n, start, step, nc, cstart, cstep)
    count = np.diff(ptr)
    assert not n or count.max() <= 2, "fine cells larger than planning cells"
    j0, j1 = np.full(n, nc, dtype=np.int64), np.full(n, nc, dtype=np.int64)
    w0, w1 = np.zeros(n), np.zeros(n)
    one, two = count >= 1, count >= 2
    j0[one], w0[one] = idx[ptr[:-1][one]], wt[ptr[:-1][one]]
    j1[two], w1[two] = idx[ptr[:-1][two] + 1], wt[ptr[:-1][two] + 1]
    return j0, w0, j1, w1


def _classes(free_v: int, occ_v: int) -> np.ndarray:
    """(256,) uint8: 0 unknown, 1 free, 2 occupied, indexed by an int8 value's byte."""
    v = np.arange(256).astype(np.uint8).view(np.int8).astype(np.int64)
    return np.where(v >= occ_v, 2, np.where((v >= 0) & (v <= free_v), 1, 0)).astype(np.uint8)


@nb.njit(cache=True, nogil=True)
def _add_rows(occ, free, row_occ, row_free, yptr, yidx, ywt, y, wc):
    """Add one fine row's planning-column sums to the planning rows it overlaps."""
    for t in range(yptr[y], yptr[y + 1]):
        ry = yidx[t]
        wy = ywt[t]
        for c in range(wc):
            if row_occ[c]:
                occ[ry, c] = True
            free[ry, c] += wy * row_free[c]


@nb.njit(cache=True, nogil=True)
def _resample_pairs(data, classes, yptr, yidx, ywt, xj0, xw0, xj1, xw1, hc, wc):
    """(occupied flags, known-free area fraction) of every planning cell, each fine column
    overlapping at most two planning columns (``wc`` is the spare slot): the common case."""
    h, w = data.shape
    occ = np.zeros((hc, wc), dtype=np.bool_)
    free = np.zeros((hc, wc), dtype=np.float64)
    row_occ = np.zeros(wc + 1, dtype=np.bool_)
    row_free = np.zeros(wc + 1, dtype=np.float64)
    for y in range(h):
        if yptr[y] == yptr[y + 1]:
            continue
        row_occ[:] = False
        row_free[:] = 0.0
        for x in range(w):
            c = classes[np.uint8(data[y, x])]
            if c == 2:
                row_occ[xj0[x]] = True
                row_occ[xj1[x]] = True
            elif c == 1:
                row_free[xj0[x]] += xw0[x]
                row_free[xj1[x]] += xw1[x]
        _add_rows(occ, free, row_occ, row_free, yptr, yidx, ywt, y, wc)
    return occ, free


def resample(grid: OccupancyGrid, frame: PlanningFrame, free_fraction: float = 0.5) -> np.ndarray:
    """The belief (image row order, ``frame.shape``) of ``grid`` on the planning frame, by the
    conservative rule of the module docstring (occupied if any overlapping fine cell is)."""
    if not 0.0 < free_fraction <= 1.0:
        raise GridError(f"free_fraction must be in (0, 1], got {free_fraction!r}")
    hc, wc = frame.shape
    R = frame.resolution
    data, r = grid.data, grid.resolution
    if r > R * (1 + 1e-9):
        # A grid coarser than the planning grid: split its cells into m x m equal parts first,
        # so that each overlaps at most two planning cells a side (same areas, same rule).
        m = math.ceil(r / R - 1e-9)
        data, r = np.repeat(np.repeat(data, m, axis=0), m, axis=1), r / m
    h, w = data.shape
    yptr, yidx, ywt = _axis_table(h, grid.origin[1], r, hc, frame.corner[1], R)
    pairs = _axis_pairs(w, grid.origin[0], r, wc, frame.corner[0], R)
    # ROS rows go up in y, planning rows down: bottom-up planning row j is image row hc - 1 - j.
    occ, free = _resample_pairs(data, _classes(*grid.thresholds), yptr, hc - 1 - yidx, ywt, *pairs, hc, wc)
    out = np.full((hc, wc), UNKNOWN, dtype=np.uint8)
    # 1e-9 below the threshold is rounding; a share of zero (no known-free fine cell overlaps)
    # is never free, or a free_fraction under 1e-9 would make every unknown cell free.
    out[(free > 0.0) & (free >= free_fraction - 1e-9)] = FREE
    out[occ] = OCCUPIED
    return out


@nb.njit(cache=True, nogil=True)
def _clear_centres(cls, half_widths):
    """Known-free cells (``cls`` 1) from which a disc (rows ``-n..n`` of half-width
    ``half_widths[dy + n]`` cells) meets no *solid* occupied cell: an occupied cell with an
    occupied 8-neighbour (a lone one is speckle, see :func:`inflate`). Row prefix sums make
    each test one subtraction per disc row."""
    h, w = cls.shape
    n = (half_widths.shape[0] - 1) // 2
    pre = np.zeros((h, w + 1), dtype=np.int32)
    for y in range(h):
        for x in range(w):
            solid = 0
            if cls[y, x] == 2:
                for dy in range(-1, 2):
                    for dx in range(-1, 2):
                        yy, xx = y + dy, x + dx
                        if (dy or dx) and 0 <= yy < h and 0 <= xx < w and cls[yy, xx] == 2:
                            solid = 1
            pre[y, x + 1] = pre[y, x] + solid
    ok = np.zeros((h, w), dtype=np.bool_)
    for y in range(h):
        for x in range(w):
            if cls[y, x] != 1:
                continue
            good = True
            for dy in range(-n, n + 1):
                yy = y + dy
                if yy < 0 or yy >= h:
                    continue
                hw = half_widths[dy + n]
                a, b = max(0, x - hw), min(w, x + hw + 1)
                if pre[yy, b] - pre[yy, a] > 0:
                    good = False
                    break
            ok[y, x] = good
    return ok


@nb.njit(cache=True, nogil=True)
def _cells_holding(ok, yptr, yidx, xj0, xj1, hc, wc):
    """Planning cells (image order) that some ``True`` fine cell of ``ok`` overlaps."""
    h, w = ok.shape
    out = np.zeros((hc, wc + 1), dtype=np.bool_)
    for y in range(h):
        for t in range(yptr[y], yptr[y + 1]):
            ry = hc - 1 - yidx[t]
            for x in range(w):
                if ok[y, x]:
                    out[ry, xj0[x]] = True
                    out[ry, xj1[x]] = True
    return out[:, :wc]


def planning_belief(grid: OccupancyGrid, frame: PlanningFrame, free_fraction: float, robot_radius: float) -> np.ndarray:
    """The belief a disc robot of ``robot_radius`` plans on: :func:`resample`, then each free
    planning cell that holds no place where the robot's centre fits, judged on the grid's own
    cells, marked occupied.

    Inflating on the planning cells themselves (:func:`inflate`) counts each obstacle as
    the whole planning cell it touches and places centres only at planning-cell centres, so a
    gap loses up to two planning cells: at 0.1 m cells a 0.2 m robot needs 0.6 m where it
    fits through 0.45 m. Here a fine cell is a valid centre when it is known free and the
    robot's disc around it meets no occupied fine cell (lone occupied cells excepted, as in
    :func:`inflate`), and a planning cell stays free when any fine cell in it is one, so the
    planning grid keeps every gap that the robot fits through at the grid's resolution. A
    grid coarser than the planning cells is inflated on the planning cells."""
    out = resample(grid, frame, free_fraction)
    r = grid.resolution
    if r > frame.resolution * (1 + 1e-9):
        return inflate(out, inflation_kernel(robot_radius, frame.resolution))
    kernel = inflation_kernel(robot_radius, r)
    if kernel is None:
        return out
    half_widths = (kernel.sum(axis=1) // 2).astype(np.int64)
    cls = _classes(*grid.thresholds)[grid.data.view(np.uint8)]
    ok = _clear_centres(cls, half_widths)
    hc, wc = frame.shape
    h, w = grid.data.shape
    yptr, yidx, _ = _axis_table(h, grid.origin[1], r, hc, frame.corner[1], frame.resolution)
    xj0, _, xj1, _ = _axis_pairs(w, grid.origin[0], r, wc, frame.corner[0], frame.resolution)
    holds = _cells_holding(ok, yptr, yidx, xj0, xj1, hc, wc)
    out[(out == FREE) & ~holds] = OCCUPIED
    return out


def inflation_kernel(robot_radius: float, resolution: float) -> np.ndarray | None:
    """Boolean structuring element of the cells whose square comes closer than
    ``robot_radius`` to the centre cell's centre, or None when only the centre does.

    A free planning cell holds no occupied fine cell (the resampling rule), so a robot
    centred in it is at least half a cell from any obstacle outside it: radii up to half a
    cell need no inflation.
    """
    if robot_radius < 0:
        raise GridError(f"robot_radius must be >= 0 metres, got {robot_radius!r}")
    q = robot_radius / resolution
    n = max(0, int(math.ceil(q + 0.5 - 1e-9)) - 1)  # |offset| - 0.5 < q
    d = np.maximum(np.abs(np.arange(-n, n + 1)) - 0.5, 0.0)
    kernel = d[:, None] ** 2 + d[None, :] ** 2 < q * q - 1e-9
    kernel[n, n] = True
    return kernel if kernel.sum() > 1 else None


_EIGHT_U8 = np.ones((3, 3), dtype=np.uint8)


def inflate(belief: np.ndarray, kernel: np.ndarray | None) -> np.ndarray:
    """``belief`` with every free cell that a robot centred there would overlap an occupied
    cell from (``kernel``, see :func:`inflation_kernel`) marked occupied, lone occupied cells
    (no occupied 8-neighbour) left uninflated. Unknown cells stay unknown, so frontiers keep
    their place."""
    if kernel is None:
        return belief
    occupied = belief == OCCUPIED
    # A lone occupied cell (no occupied 8-neighbour) stays occupied but is not inflated: it is
    # SLAM speckle or a post thinner than a cell, and inflating it would let one noisy cell
    # close a corridor (at 0.1 m cells a 0.2 m robot's disc turns it into a 0.5 m block).
    # Walls and furniture are connected runs of cells and are inflated in full.
    count = ndimage.convolve(occupied.view(np.uint8), _EIGHT_U8, mode="constant")
    near = ndimage.binary_dilation(occupied & (count > 1), structure=kernel)
    out = belief.copy()
    out[near & (belief == FREE)] = OCCUPIED
    return out
