"""ROS messages <-> deepexplore values, without ROS: pure functions on duck-typed messages.

Every function reads or returns plain attributes as the ROS messages carry them
(``msg.info.width``, ``msg.data``...), so the tests drive them with simple namespaces and the
nodes with real ``nav_msgs`` / ``map_msgs`` messages. Grids stay in ROS row order (row 0 at the
origin's y), as :class:`~deepexplore.sensing.occupancy.OccupancyGrid` keeps them.

- :func:`grid_from_msg`: a ``nav_msgs/OccupancyGrid`` -> an ``OccupancyGrid``;
- :class:`MapState`: the latest ``/map`` with ``map_msgs/OccupancyGridUpdate`` patches applied
  (:func:`apply_patch`), the way explore_lite's costmap client applies them;
- :func:`grid_fields` / :func:`changed_box`: what the simulator bridge puts in its messages;
- :func:`plan_status`: the JSON of a :class:`~deepexplore.online.engine.Plan` for ``~status``;
- :func:`map_change_m2`: how much a map has really changed since an earlier one (the node's
  done is final until it has).
"""

from __future__ import annotations

import json
import math
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from deepexplore.sensing.occupancy import GridError, OccupancyGrid


def yaw_of_quaternion(x: float, y: float, z: float, w: float) -> float:
    """The rotation about z (radians) of a quaternion (the yaw of a 2-D pose)."""
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def quaternion_of_yaw(yaw: float) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation by ``yaw`` about z."""
    return 0.0, 0.0, math.sin(yaw / 2.0), math.cos(yaw / 2.0)


def pose2d(pose: Any) -> tuple[float, float, float]:
    """(x, y, yaw) of a ``geometry_msgs/Pose`` (or anything with ``position`` / ``orientation``)."""
    p, q = pose.position, pose.orientation
    return float(p.x), float(p.y), yaw_of_quaternion(q.x, q.y, q.z, q.w)


def grid_from_msg(msg: Any, free_thresh: float = 0.196, occupied_thresh: float = 0.65) -> OccupancyGrid:
    """The :class:`OccupancyGrid` of a ``nav_msgs/OccupancyGrid`` message; a :class:`GridError`
    names what is wrong (data size, a rotated origin, a bad resolution)."""
    info = msg.info
    origin = pose2d(info.origin)
    data = msg.data
    if isinstance(data, (bytes, bytearray)):
        data = np.frombuffer(data, dtype=np.int8)
    return OccupancyGrid.from_flat(data, int(info.width), int(info.height), float(info.resolution), origin,
                                   free_thresh=free_thresh, occupied_thresh=occupied_thresh)


def apply_patch(data: np.ndarray, x: int, y: int, width: int, height: int,
                values: Sequence[int] | np.ndarray) -> tuple[np.ndarray, int]:
    """A copy of ``data`` ((H, W) int8, ROS row order) with the ``width`` x ``height`` patch
    ``values`` (row-major) written at column ``x``, row ``y``, as ``map_msgs/OccupancyGridUpdate``
    defines it; the part outside the grid is dropped (explore_lite does the same). Returns the
    new array and the number of patch cells dropped."""
    w, h = int(width), int(height)
    patch = np.asarray(values, dtype=np.int8).ravel()
    if patch.size != w * h:
        raise GridError(f"map update has {patch.size} values, but width x height is {w} x {h}")
    patch = patch.reshape(h, w)
    H, W = data.shape
    x0, y0 = max(0, int(x)), max(0, int(y))
    x1, y1 = min(W, int(x) + w), min(H, int(y) + h)
    out = data.copy()
    if x0 < x1 and y0 < y1:
        out[y0:y1, x0:x1] = patch[y0 - int(y):y1 - int(y), x0 - int(x):x1 - int(x)]
        kept = (x1 - x0) * (y1 - y0)
    else:
        kept = 0
    return out, w * h - kept


@dataclass
class MapInfo:
    """Where the latest map came from: its frame, stamp (seconds) and what was applied."""

    frame_id: str = ""
    stamp: float = 0.0
    maps: int = 0
    updates: int = 0
    updates_dropped: int = 0
    cells_dropped: int = 0
    rejected: int = 0           # maps and updates refused (a GridError: bad size, resolution, rotated origin)
    last_rejection: str = ""    # why the last one was refused
    rejected_last: bool = False  # the newest map message was refused: the grid in use is an older one


class MapState:
    """The latest map the node has: a full ``/map`` and the ``/map_updates`` patches since.

    Thread-safe (ROS callbacks run on their own threads). :meth:`grid` returns the same
    :class:`OccupancyGrid` object until the map changes, and a patched map is a new array: a
    grid once handed out never changes under its reader.
    """

    def __init__(self, free_thresh: float = 0.196, occupied_thresh: float = 0.65) -> None:
        self.free_thresh = float(free_thresh)
        self.occupied_thresh = float(occupied_thresh)
        self.info = MapInfo()
        self.version = 0
        self._grid: OccupancyGrid | None = None
        self._lock = threading.Lock()

    def set_map(self, msg: Any) -> OccupancyGrid:
        """Take a full ``nav_msgs/OccupancyGrid``; a bad one raises GridError, is counted in
        ``info.rejected`` (with ``info.last_rejection``) and changes nothing else."""
        try:
            grid = grid_from_msg(msg, self.free_thresh, self.occupied_thresh)
        except ValueError as exc:
            self._reject(f"map: {exc}")
            raise
        with self._lock:
            self.info.rejected_last = False
            self._grid = grid
            self.info.frame_id = str(getattr(msg.header, "frame_id", ""))
            self.info.stamp = _seconds(getattr(msg.header, "stamp", None))
            self.info.maps += 1
            self.version += 1
        return grid

    def apply_update(self, msg: Any) -> bool:
        """Apply one ``map_msgs/OccupancyGridUpdate`` (``x``, ``y``, ``width``, ``height``,
        ``data``) to the current map. False (and counted in ``info.updates_dropped``) when no
        full map has arrived yet; patch cells outside the map count in ``info.cells_dropped``."""
        with self._lock:
            grid = self._grid
            if grid is None:
                self.info.updates_dropped += 1
                return False
            try:
                data, dropped = apply_patch(grid.data, msg.x, msg.y, msg.width, msg.height, msg.data)
            except ValueError as exc:
                self._reject_locked(f"map update: {exc}")
                raise
            self._grid = OccupancyGrid(data, grid.resolution, grid.origin, grid.free_thresh, grid.occupied_thresh)
            self.info.updates += 1
            self.info.cells_dropped += dropped
            stamp = _seconds(getattr(getattr(msg, "header", None), "stamp", None))
            self.info.stamp = max(self.info.stamp, stamp)
            self.version += 1
            return True

    def _reject(self, why: str) -> None:
        with self._lock:
            self._reject_locked(why)

    def _reject_locked(self, why: str) -> None:
        self.info.rejected += 1
        self.info.last_rejection = why
        self.info.rejected_last = True

    def grid(self) -> OccupancyGrid | None:
        """The current map (None before the first ``/map``)."""
        with self._lock:
            return self._grid


def _seconds(stamp: Any) -> float:
    """Seconds of a ROS 1 ``rospy.Time`` (``to_sec``, or ``secs`` / ``nsecs``), a ROS 2
    ``builtin_interfaces/Time`` (``sec`` / ``nanosec``) or a number; 0 for None."""
    if stamp is None:
        return 0.0
    if hasattr(stamp, "to_sec"):
        return float(stamp.to_sec())
    for s, ns in (("secs", "nsecs"), ("sec", "nanosec")):
        if hasattr(stamp, s):
            return float(getattr(stamp, s)) + 1e-9 * float(getattr(stamp, ns, 0))
    return float(stamp)


def _classes(grid: OccupancyGrid) -> np.ndarray:
    """0 unknown, 1 free, 2 occupied for every cell of ``grid`` under its own thresholds."""
    free_v, occ_v = grid.thresholds
    d = grid.data
    out = np.zeros(d.shape, dtype=np.int8)
    out[(d >= 0) & (d <= free_v)] = 1
    out[d >= occ_v] = 2
    return out


def map_change_m2(old: OccupancyGrid, new: OccupancyGrid) -> float:
    """The area (m^2) of ``new`` that is new knowledge since ``old``: cells unknown (or outside)
    in ``old`` and known in ``new``, and cells occupied in ``old`` and free in ``new`` (a door that
    opened). A free cell turning occupied does not count (it cannot add a frontier), nor does a
    cell going back to unknown. A grid of another resolution, or one not aligned to the old
    grid's cells, counts as a whole new map (``inf``)."""
    res = old.resolution
    if abs(new.resolution - res) > 1e-9 * max(1.0, res):
        return math.inf
    dx, dy = (new.origin[0] - old.origin[0]) / res, (new.origin[1] - old.origin[1]) / res
    ox, oy = round(dx), round(dy)
    if abs(dx - ox) > 1e-3 or abs(dy - oy) > 1e-3:
        return math.inf
    before = np.zeros(new.data.shape, dtype=np.int8)  # old classes on new's cells; outside: unknown
    # new cell (r, c) lies on old cell (r + oy, c + ox)
    r0, c0 = max(0, -oy), max(0, -ox)
    r1, c1 = min(new.height, old.height - oy), min(new.width, old.width - ox)
    if r0 < r1 and c0 < c1:
        before[r0:r1, c0:c1] = _classes(old)[r0 + oy:r1 + oy, c0 + ox:c1 + ox]
    now = _classes(new)
    gained = ((before == 0) & (now != 0)) | ((before == 2) & (now == 1))
    return float(np.count_nonzero(gained)) * res * res


def grid_fields(grid: OccupancyGrid) -> dict[str, Any]:
    """The fields of a ``nav_msgs/OccupancyGrid`` for ``grid``: ``width``, ``height``,
    ``resolution``, ``origin`` (x, y, yaw) and ``data`` (a flat list of ints, row-major in ROS
    order, as genpy serialises ``int8[]``)."""
    return {"width": grid.width, "height": grid.height, "resolution": grid.resolution,
            "origin": tuple(grid.origin), "data": grid.data.ravel().tolist()}


def changed_box(old: np.ndarray, new: np.ndarray) -> tuple[int, int, int, int] | None:
    """(x, y, width, height) of the smallest box holding every cell where the two grids (same
    shape) differ, in the grids' own row order; None when they are equal."""
    if old.shape != new.shape:
        raise ValueError(f"grids of different shapes {old.shape} and {new.shape} have no changed box")
    diff = old != new
    rows = np.nonzero(diff.any(axis=1))[0]
    if len(rows) == 0:
        return None
    cols = np.nonzero(diff.any(axis=0))[0]
    return int(cols[0]), int(rows[0]), int(cols[-1] - cols[0] + 1), int(rows[-1] - rows[0] + 1)


def plan_status(plan: Any | None, **extra: Any) -> str:
    """One JSON object for ``~status``: the plan's fields without its path (``path_points``
    counts them), times in seconds, plus ``extra`` (the node's own state)."""
    doc: dict[str, Any] = {}
    if plan is not None:
        doc = plan.to_dict()
        doc["path_points"] = len(doc.pop("path", []))
    doc.update(extra)
    return json.dumps(doc, default=_json_default, allow_nan=False)


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")
