"""The ground-truth map type shared by every module."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


class MapError(ValueError):
    """A map file or map specification that cannot be used; the message names the fix."""


#: What a map's cells are (``GridMap.units``).
MAP_UNITS = ("metres", "pixels")


@dataclass(frozen=True, eq=False)
class GridMap:
    """A 2-D ground-truth occupancy grid.

    ``free[y, x]`` is True where the robot may be and the lidar sees through. Cells are indexed
    ``[row, column]``; every public coordinate in deepexplore is ``(x, y) = (column, row)`` in
    cells. ``resolution`` (metres per cell) and ``origin`` (world position of the lower-left
    corner, as in ROS map_server) matter only for reporting metres and for saving maps.
    ``units`` says whether the cells have a size: ``"metres"`` (ROS maps, ``office:``,
    ``forest:``; a 1 m cell included) or ``"pixels"`` (Dungeon PNGs, ``generated:``, whose
    ``resolution`` is 1 and means nothing). Left out, a resolution of 1 reads as pixels and
    any other as metres.
    """

    free: np.ndarray
    start: tuple[int, int]
    resolution: float = 1.0
    origin: tuple[float, float] = (0.0, 0.0)
    name: str = ""
    meta: dict = field(default_factory=dict, compare=False)
    units: str | None = None

    def __post_init__(self) -> None:
        if self.units is None:
            object.__setattr__(self, "units", "pixels" if self.resolution == 1.0 else "metres")
        elif self.units not in MAP_UNITS:
            raise MapError(f"map {self.name!r}: units must be one of {', '.join(MAP_UNITS)}, got {self.units!r}")
        if self.units == "pixels" and self.resolution != 1.0:
            raise MapError(f"map {self.name!r}: a map in pixels has resolution 1, got {self.resolution!r}; "
                           "give units='metres' for cells of a size")
        free = np.ascontiguousarray(self.free, dtype=bool)
        if free.ndim != 2:
            raise MapError(f"map {self.name!r}: occupancy must be a 2-D array, got shape {free.shape}")
        object.__setattr__(self, "free", free)
        x, y = int(self.start[0]), int(self.start[1])
        object.__setattr__(self, "start", (x, y))
        h, w = free.shape
        if not (0 <= x < w and 0 <= y < h):
            raise MapError(
                f"map {self.name!r}: start {self.start} lies outside the {w} x {h} map; "
                "give a start (x, y) with 0 <= x < width and 0 <= y < height"
            )
        if not free[y, x]:
            raise MapError(
                f"map {self.name!r}: start {self.start} is in a wall; choose a free cell as start"
            )

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, GridMap):
            return NotImplemented
        return (self.start == other.start and self.resolution == other.resolution and self.units == other.units
                and tuple(self.origin) == tuple(other.origin) and self.free.shape == other.free.shape
                and bool(np.array_equal(self.free, other.free)))

    __hash__ = None  # mutable numpy payload: not hashable

    @property
    def metric(self) -> bool:
        """Whether the cells have a size in metres (``units``)."""
        return self.units == "metres"

    @property
    def height(self) -> int:
        return int(self.free.shape[0])

    @property
    def width(self) -> int:
        return int(self.free.shape[1])

    @property
    def shape(self) -> tuple[int, int]:
        return self.free.shape  # type: ignore[return-value]

    def metres_of(self, cells: np.ndarray) -> np.ndarray:
        """(N, 2) map-frame points (metres) of the (N, 2) cell coordinates (x, y), fractional
        allowed; a cell's integer coordinates are its centre."""
        c = np.asarray(cells, dtype=np.float64).reshape(-1, 2)
        r = float(self.resolution)
        return np.stack([self.origin[0] + (c[:, 0] + 0.5) * r,
                         self.origin[1] + (self.height - c[:, 1] - 0.5) * r], axis=1)

    def cells_of(self, points: np.ndarray) -> np.ndarray:
        """The inverse of :meth:`metres_of`: (N, 2) fractional cell coordinates (x, y)."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        r = float(self.resolution)
        return np.stack([(p[:, 0] - self.origin[0]) / r - 0.5,
                         self.height - (p[:, 1] - self.origin[1]) / r - 0.5], axis=1)
