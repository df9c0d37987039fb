"""The CNN planner's observation: the belief as images, and candidate waypoints to choose from.

The CNN-based DRL planners the paper compares against (its reference chen2019self) read an
image of the robot's belief and pick the next waypoint among candidate locations. Here the
candidates are the frontier nodes of the informative graph (``frontier_candidates``, the nodes
every frontier planner chooses among), so the CNN drives the same kind of paths as the other
planners and differs only in how it chooses.

An observation (a plain dict of arrays, as the DAgger shards store it) holds:

- ``local`` uint8 (4, S, S): a window of ``LOCAL_WINDOW`` sensor ranges centred on the robot;
- ``global`` uint8 (4, S, S): the whole belief, centred in a square;

  each pooled to S × S (``IMAGE_SIZE``) as shares of 255 per pixel: free, occupied, visited
  (the nodes the robot has been at: its path) and the robot itself. Unknown is what free and
  occupied leave (the network derives it), so four channels are stored, not five.
- ``cand_local`` / ``cand_global`` float32 (M, 2): each candidate's position in each image, in
  the [-1, 1] coordinates of ``torch.nn.functional.grid_sample`` (x right, y down);
- ``cand_features`` float32 (M, F): per candidate, :data:`CANDIDATE_FEATURES`;
- ``cand_mask`` bool (M,): True for real candidates (the first ones), M = ``MAX_CANDIDATES``.

Windows are in sensor ranges, lengths in the profile's ``coord_scale``, so one network reads
both profiles' maps at any planning cell.
"""

from __future__ import annotations

import numpy as np

from deepexplore.graph.informative import PATH_DISTANCE_CAP
from deepexplore.sensing.belief import FREE, OCCUPIED

IMAGE_SIZE = 64
#: The local window's side in sensor ranges: the robot sees one range around it, and the
#: window shows as far again beyond, where its next choices lie.
LOCAL_WINDOW = 4.0
IMAGE_CHANNELS = ("free", "occupied", "visited", "robot")
#: path length from the robot (coord_scale units, capped like the graph's), utility
#: (utility_scale units), frontier cells in view (utility_scale units), straight offset from
#: the robot (local half-windows), and whether the candidate was the previous decision's goal
#: (so that a policy asked at every node can keep its choice, as the frontier planners do).
CANDIDATE_FEATURES = ("path_length", "utility", "visible_frontiers", "dx", "dy", "was_goal")
#: The nearest candidates by path length that the policy chooses among.
MAX_CANDIDATES = 48
IMAGE_KEYS = ("local", "global", "cand_local", "cand_global", "cand_features", "cand_mask")


def _pooled(belief: np.ndarray, x0: int, y0: int, side: int, size: int) -> tuple[np.ndarray, np.ndarray]:
    """(free, occupied) shares of 255 in a ``size`` × ``size`` pooling of the ``side``-cell square
    whose top-left cell is (x0, y0); cells outside the map count as unknown."""
    factor = side // size
    h, w = belief.shape
    crop = np.zeros((side, side), dtype=np.uint8)  # 0: neither free nor occupied
    xa, ya, xb, yb = max(x0, 0), max(y0, 0), min(x0 + side, w), min(y0 + side, h)
    if xa < xb and ya < yb:
        crop[ya - y0:yb - y0, xa - x0:xb - x0] = belief[ya:yb, xa:xb]
    blocks = (size, factor, size, factor)
    free = (crop == FREE).reshape(blocks).sum(axis=(1, 3), dtype=np.int32)
    occupied = (crop == OCCUPIED).reshape(blocks).sum(axis=(1, 3), dtype=np.int32)
    scale = 255.0 / (factor * factor)
    return (free * scale + 0.5).astype(np.uint8), (occupied * scale + 0.5).astype(np.uint8)


def _marks(xy: np.ndarray, x0: int, y0: int, side: int, size: int) -> np.ndarray:
    """A size × size uint8 image, 255 at the pixels holding any of the points ``xy`` (n, 2)."""
    out = np.zeros((size, size), dtype=np.uint8)
    if len(xy):
        px = ((xy[:, 0] - x0) * size) // side
        py = ((xy[:, 1] - y0) * size) // side
        inside = (px >= 0) & (px < size) & (py >= 0) & (py < size)
        out[py[inside], px[inside]] = 255
    return out


def _image(belief: np.ndarray, visited_xy: np.ndarray, robot_xy: np.ndarray, x0: int, y0: int, side: int,
           size: int) -> np.ndarray:
    free, occupied = _pooled(belief, x0, y0, side, size)
    return np.stack([free, occupied, _marks(visited_xy, x0, y0, side, size),
                     _marks(robot_xy[None], x0, y0, side, size)])


def _in_image(xy: np.ndarray, x0: int, y0: int, side: int) -> np.ndarray:
    """Cell centres ``xy`` (n, 2) in grid_sample's [-1, 1] coordinates of the square."""
    return ((xy + 0.5 - np.array([x0, y0])) * (2.0 / side) - 1.0).astype(np.float32)


def windows(shape: tuple[int, int], robot: tuple[int, int], sensor_range: float,
            size: int = IMAGE_SIZE) -> tuple[tuple[int, int, int], tuple[int, int, int]]:
    """The (x0, y0, side) squares of the local and global images, sides multiples of ``size``."""
    h, w = shape
    local = max(size, int(np.ceil(LOCAL_WINDOW * sensor_range / size)) * size)
    glob = max(size, int(np.ceil(max(h, w) / size)) * size)
    return ((int(robot[0]) - local // 2, int(robot[1]) - local // 2, local),
            ((w - glob) // 2, (h - glob) // 2, glob))


def candidate_order(dist: np.ndarray, candidates: np.ndarray, limit: int = MAX_CANDIDATES) -> np.ndarray:
    """The ``limit`` candidates nearest by path length, nearest first (ties by node index)."""
    order = np.lexsort((candidates, dist[candidates]))
    return candidates[order[:limit]]


def belief_image_observation(sim, dist: np.ndarray, goal: int | None = None,
                             size: int = IMAGE_SIZE) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """The CNN's observation of ``sim`` (the simulator or the engine's belief state) and the
    candidate nodes its slots stand for (M,), nearest first; no candidate gives an observation
    whose mask is all False. ``dist`` holds the graph's path lengths from the robot's node;
    ``goal`` is the previous decision's node (None at the first)."""
    g, cfg = sim.graph, sim.config
    reachable = np.isfinite(dist)
    cand = candidate_order(dist, sim.frontier_candidates(reachable))
    robot = np.asarray(sim.position, dtype=np.int64)
    (lx, ly, lside), (gx, gy, gside) = windows(sim.belief.shape, robot, cfg.sensor_range, size)
    visited = g.coords[: g.n][g.visited[: g.n].astype(bool)]
    m = len(cand)
    xy = g.coords[cand].astype(np.float64)
    feats = np.zeros((MAX_CANDIDATES, len(CANDIDATE_FEATURES)), dtype=np.float32)
    feats[:m, 0] = np.minimum(dist[cand] / cfg.coord_scale, PATH_DISTANCE_CAP)
    feats[:m, 1] = g.utility[cand] / cfg.utility_scale
    feats[:m, 2] = g.visible_frontiers[cand] / cfg.utility_scale
    feats[:m, 3:5] = (xy - robot) / (lside / 2)
    feats[:m, 5] = cand == goal if goal is not None else 0.0
    cand_local = np.zeros((MAX_CANDIDATES, 2), dtype=np.float32)
    cand_global = np.zeros((MAX_CANDIDATES, 2), dtype=np.float32)
    cand_local[:m] = _in_image(xy, lx, ly, lside)
    cand_global[:m] = _in_image(xy, gx, gy, gside)
    mask = np.zeros(MAX_CANDIDATES, dtype=bool)
    mask[:m] = True
    obs = {"local": _image(sim.belief, visited, robot, lx, ly, lside, size),
           "global": _image(sim.belief, visited, robot, gx, gy, gside, size),
           "cand_local": cand_local, "cand_global": cand_global, "cand_features": feats, "cand_mask": mask}
    return obs, cand
