"""The 2-D RRT shared by the sampling planners (NBVP, DSVP): viewpoint gain, tree growth and
the mapping from a continuous tree vertex to a node of the informative graph.

Both planners grow a rapidly-exploring random tree (RRT) in *continuous* 2-D over the known
free cells of the belief, as nbvplanner (Bircher et al., ICRA 2016) and DSVP (Zhu et al.,
IROS 2021) grow theirs in the free voxels of an octomap:

- a sample is drawn, its nearest tree vertex found, and the new vertex put at most
  ``extension`` cells from it along the way to the sample (nbvplanner ``rrt.cpp``,
  ``RrtTree::iterate``; DSVP ``drrt.cpp``, ``Drrt::plannerIterate``, which also refuses
  extensions shorter than ``kMinExtensionRange``);
- the new edge must be collision-free: every cell of its Bresenham line, both ends included,
  known free. This is :func:`deepexplore.sensing.raycast.segment_clear` (the package's one rule
  for a free segment, the one the graph's edges and the simulator's motions are checked with)
  plus the end cell, which ``segment_clear`` leaves out. Unknown cells block, as
  ``getLineStatusBoundingBox`` returns non-free for unknown voxels;
- the vertex's **gain** is :func:`visible_unknown`: the unknown cells within ``gain_range``
  in line of sight of the vertex, where only occupied cells block a line (unknown cells do
  not). This is nbvplanner's ``RrtTree::gain`` (and DSVP's ``Drrt::gain``) with
  ``igUnmapped = 1``, free and occupied gains 0 (their defaults), in 2-D: the lidar is
  omnidirectional, so the camera frustum test disappears, and a cell stands for a voxel.
  nbvplanner shoots one ray per voxel of the ball; here the lines of sight are the profile's
  own lidar rays (``num_rays`` = 720 evenly spaced rays of length ``gain_range``, the rays of
  :func:`deepexplore.sensing.lidar.scan`), and a cell counts once however many rays reach it.
  The two agree except at the disc's rim: on an all-unknown belief the rays reach 99 % of the
  disc's cells at radius 80 and 50, 96-98 % at 17-27 (a ray's last cell is not reached, as
  in the lidar). One scan's rays cost 58 k cell steps where one ray per cell of an 80-cell
  disc costs about a million, which keeps NBVP's decision under 100 ms. (nbvplanner
  compares the distance with the *squared* range, ``dir.norm() > rangeSq``, a slip that
  widens its ball; the rays here have the intended length.)

The robot of this simulator moves on the informative graph, so a planner must answer with a
graph node: :func:`node_for_point` maps a tree vertex to the reachable graph node nearest to it
that it can see (see its docstring for why this is the match).

Random numbers are drawn by the caller's ``numpy.random.Generator`` and handed to the numba
kernel as an array, so a planner seeded in ``reset`` repeats its runs exactly.
"""

from __future__ import annotations

from typing import NamedTuple

import numba as nb
import numpy as np

from deepexplore.sensing.belief import FREE, OCCUPIED, UNKNOWN
from deepexplore.sensing.raycast import line_start, line_step, segment_clear

#: How a vertex's value is formed from its gain g and its tree distance d from the root.
#: NBVP: the branch's accumulated value, parent value + g * exp(-lam * d) (nbvplanner
#: ``newNode->gain_ = newParent->gain_ + gain(...) * exp(-degressiveCoeff * distance)``).
VALUE_BRANCH = 0
#: DSVP: the vertex's own discounted gain g * exp(-lam * d) (DSVP keeps the plain gain per
#: vertex and its graph picks the best vertex by gain discounted with ``kDegressiveCoeff``).
VALUE_VERTEX = 1


@nb.njit(cache=True, nogil=True)
def _visible(belief, xa, ya, xb, yb):
    """True iff no occupied cell lies on the Bresenham walk from (xa, ya) up to, not including,
    (xb, yb); unknown and free cells let the ray through (nbvplanner's ``getVisibility``
    with ``stop_at_unknown_cell = false``)."""
    error, x_inc, y_inc, dx2, dy2 = line_start(xa, ya, xb, yb)
    x = xa
    y = ya
    while not (x == xb and y == yb):
        if belief[y, x] == OCCUPIED:
            return False
        x, y, error = line_step(x, y, error, x_inc, y_inc, dx2, dy2)
    return True


@nb.njit(cache=True, nogil=True)
def _visible_unknown(belief, x, y, gain_range, num_rays, stamp, sid):
    """Distinct unknown cells on ``num_rays`` rays of length ``gain_range`` from (x, y), each ray
    stopping at the first occupied cell; ``stamp`` (map-shaped int32) marks the cells counted
    with ``sid`` (a fresh value per call)."""
    h, w = belief.shape
    xa = int(np.round(x))
    ya = int(np.round(y))
    count = 0
    for i in range(num_rays):
        angle = 2.0 * np.pi * i / num_rays
        xb = int(np.round(x + np.cos(angle) * gain_range))
        yb = int(np.round(y + np.sin(angle) * gain_range))
        error, x_inc, y_inc, dx2, dy2 = line_start(xa, ya, xb, yb)
        cx = xa
        cy = ya
        while 0 <= cx < w and 0 <= cy < h and not (cx == xb and cy == yb):
            v = belief[cy, cx]
            if v == OCCUPIED:
                break
            if v == UNKNOWN and stamp[cy, cx] != sid:
                stamp[cy, cx] = sid
                count += 1
            cx, cy, error = line_step(cx, cy, error, x_inc, y_inc, dx2, dy2)
    return count


def visible_unknown(belief: np.ndarray, x: float, y: float, gain_range: float, num_rays: int = 720) -> int:
    """The unknown cells a scan from (x, y) would reach if unknown cells let its rays through:
    distinct unknown cells on ``num_rays`` evenly spaced rays of length ``gain_range`` (the
    lidar's own rays, :func:`deepexplore.sensing.lidar.scan`: the end cell of a ray is not
    reached), each ray stopping at the first occupied cell."""
    stamp = np.zeros(belief.shape, dtype=np.int32)
    return int(_visible_unknown(belief, float(x), float(y), float(gain_range), int(num_rays), stamp, 1))


@nb.njit(cache=True, nogil=True)
def edge_free(belief: np.ndarray, x0: float, y0: float, x1: float, y1: float) -> bool:
    """Both end cells and every cell between them known free (``segment_clear`` + the end)."""
    h, w = belief.shape
    xb = int(np.round(x1))
    yb = int(np.round(y1))
    if not (0 <= xb < w and 0 <= yb < h) or belief[yb, xb] != FREE:
        return False
    return segment_clear(belief, x0, y0, x1, y1)


@nb.njit(cache=True, nogil=True)
def _nearest(xy, n, px, py):
    """Index of the vertex among the first ``n`` nearest to (px, py) (a linear scan: the trees
    hold a few hundred vertices at most)."""
    near = 0
    dmin = np.inf
    for j in range(n):
        d = (xy[j, 0] - px) ** 2 + (xy[j, 1] - py) ** 2
        if d < dmin:
            dmin = d
            near = j
    return near


@nb.njit(cache=True, nogil=True)
def _within(xy, n, px, py, radius):
    """Whether a vertex among the first ``n`` lies closer than ``radius`` to (px, py)."""
    for j in range(n):
        if (xy[j, 0] - px) ** 2 + (xy[j, 1] - py) ** 2 < radius * radius:
            return True
    return False


@nb.njit(cache=True, nogil=True)
def _grow(belief, xy, parent, dist, gain, value, n, points, extension, min_extension, box,
          gain_range, num_rays, stamp, min_gain, lam, mode, max_new, min_new, stop_at_gain, min_spacing):
    """Add vertices towards ``points`` in order (see :func:`grow`); returns (n, added, best)."""
    cap = xy.shape[0]
    added = 0
    best = -1
    best_value = 0.0
    for i in range(n):
        if value[i] > best_value:
            best_value = value[i]
            best = i
    x0, x1, y0, y1 = box[0], box[1], box[2], box[3]
    for s in range(points.shape[0]):
        if added >= max_new or n >= cap:
            break
        if stop_at_gain and added >= min_new and best >= 0:
            break
        px = points[s, 0]
        py = points[s, 1]
        near = _nearest(xy, n, px, py)
        dx = px - xy[near, 0]
        dy = py - xy[near, 1]
        length = np.sqrt(dx * dx + dy * dy)
        if length < 1e-9 or length < min_extension:
            continue
        if length > extension:
            dx *= extension / length
            dy *= extension / length
            length = extension
        nx = xy[near, 0] + dx
        ny = xy[near, 1] + dy
        if nx < x0 or nx > x1 or ny < y0 or ny > y1:
            continue
        if min_spacing > 0.0 and _within(xy, n, nx, ny, min_spacing):
            continue
        if not edge_free(belief, xy[near, 0], xy[near, 1], nx, ny):
            continue
        xy[n, 0] = nx
        xy[n, 1] = ny
        parent[n] = near
        dist[n] = dist[near] + length
        g = _visible_unknown(belief, nx, ny, gain_range, num_rays, stamp, n + 1)  # n: unique per tree
        if g < min_gain:
            g = 0
        gain[n] = g
        disc = g * np.exp(-lam * dist[n])
        if mode == 0:
            value[n] = value[near] + disc
        else:
            value[n] = disc
        if value[n] > best_value:
            best_value = value[n]
            best = n
        n += 1
        added += 1
    return n, added, best


class Tree(NamedTuple):
    """An RRT: vertex 0 is the root; ``parent[0] == -1``; lengths in cells."""

    xy: np.ndarray  # (n, 2) float x, y
    parent: np.ndarray  # (n,) int
    dist: np.ndarray  # (n,) path length from the root along the tree
    gain: np.ndarray  # (n,) visible unknown cells (0 below the planner's minimum)
    value: np.ndarray  # (n,) the value the planner ranks vertices by (see VALUE_*)
    best: int  # index of the best vertex by value (value > 0), or -1 when none has any gain
    added: int  # vertices added from random samples (the seed vertices not counted)

    @property
    def n(self) -> int:
        return len(self.parent)

    def branch(self, i: int) -> list[int]:
        """Vertex indices from the root's first child to vertex ``i`` (root excluded)."""
        out = []
        while i > 0:
            out.append(int(i))
            i = int(self.parent[i])
        return out[::-1]


def grow(belief: np.ndarray, root: tuple[float, float], seeds: np.ndarray, samples: np.ndarray, *,
         extension: float, gain_range: float, lam: float, mode: int, box: tuple[float, float, float, float],
         max_new: int, min_new: int = 0, stop_at_gain: bool = True, min_extension: float = 0.0,
         min_gain: int = 0, min_spacing: float = 0.0, count_seeds: bool = False, num_rays: int = 720) -> Tree:
    """Grow an RRT from ``root``: first towards the ``seeds`` (a remembered branch or pruned
    tree, each re-attached to its nearest vertex, clipped to ``extension`` and collision-checked
    as nbvplanner's ``RrtTree::initialize`` re-inserts the previous best branch), then towards
    the ``samples`` in order. Gains are :func:`visible_unknown` with ``num_rays`` rays.

    Growth stops after ``max_new`` added vertices (nbvplanner's ``cuttoff_iterations``), or,
    with ``stop_at_gain``, once ``min_new`` vertices were added and some vertex has a value
    > 0 (``initial_iterations`` and ``gainFound``), or when the samples run out (rejected
    samples add nothing, as a failed ``iterate`` does not raise the counter). ``count_seeds``:
    the re-inserted seed vertices count towards both limits (nbvplanner counts them;
    DSVP does not count its pruned tree). ``box`` (x0, x1, y0, y1) bounds every vertex;
    ``min_spacing`` refuses vertices closer than that to an existing one.
    """
    cap = 1 + len(seeds) + int(max_new)
    xy = np.zeros((cap, 2))
    parent = np.full(cap, -1, dtype=np.int64)
    dist = np.zeros(cap)
    gain = np.zeros(cap, dtype=np.int64)
    value = np.zeros(cap)
    xy[0] = root
    box_a = np.asarray(box, dtype=np.float64)
    stamp = np.zeros(belief.shape, dtype=np.int32)
    rays = int(num_rays)
    n, added_seeds, _ = _grow(belief, xy, parent, dist, gain, value, 1,
                              np.ascontiguousarray(seeds, dtype=np.float64).reshape(-1, 2),
                              float(extension), 0.0, box_a, float(gain_range), rays, stamp, int(min_gain),
                              float(lam), int(mode), len(seeds), 0, False, 0.0)
    done = added_seeds if count_seeds else 0
    n, added, best = _grow(belief, xy, parent, dist, gain, value, n,
                           np.ascontiguousarray(samples, dtype=np.float64).reshape(-1, 2),
                           float(extension), float(min_extension), box_a, float(gain_range), rays, stamp,
                           int(min_gain), float(lam), int(mode), max(0, int(max_new) - done),
                           max(0, int(min_new) - done), bool(stop_at_gain), float(min_spacing))
    return Tree(xy[:n].copy(), parent[:n].copy(), dist[:n].copy(), gain[:n].copy(), value[:n].copy(),
                int(best), int(added))


def node_for_point(sim, point: tuple[float, float], dist: np.ndarray, exclude: int | None = None) -> int | None:
    """The graph node that stands for the tree vertex at ``point``: the reachable node nearest to
    it (Euclidean) whose straight segment to it is known free, else the nearest reachable node.

    Why this match: the vertex and the node then see nearly the same cells (the node lies in
    line of sight of the vertex, at most about half a lattice spacing away when the lattice
    covers the place), and the robot, which can only drive along graph edges, gets as close to
    the vertex as the graph allows. ``dist`` are graph distances from the robot's node
    (reachable: finite); ``exclude`` (the robot's own node) is never returned. None when no
    other node is reachable.
    """
    g = sim.graph
    n = g.n
    ok = np.isfinite(dist[:n])
    if exclude is not None:
        ok[exclude] = False
    idx = np.nonzero(ok)[0]
    if len(idx) == 0:
        return None
    c = g.coords[idx].astype(np.float64)
    d2 = (c[:, 0] - point[0]) ** 2 + (c[:, 1] - point[1]) ** 2
    order = idx[np.lexsort((idx, d2))]
    for i in order[:16]:
        if segment_clear(sim.belief, float(g.coords[i, 0]), float(g.coords[i, 1]), float(point[0]), float(point[1])):
            return int(i)
    return int(order[0])


def check_positive(name: str, value, *, integer: bool = False, allow_zero: bool = False) -> None:
    """A ValueError naming the setting and its valid range when ``value`` is out of it."""
    bound = ">= 0" if allow_zero else "> 0"
    kind = "a whole number" if integer else "a finite number"
    ok = isinstance(value, (int, np.integer)) if integer else isinstance(value, (int, float, np.number))
    if isinstance(value, bool):
        ok = False
    if ok:
        v = float(value)
        ok = np.isfinite(v) and (v >= 0 if allow_zero else v > 0)
    if not ok:
        raise ValueError(f"{name} must be {kind} {bound}, got {value!r}")


__all__ = ["Tree", "VALUE_BRANCH", "VALUE_VERTEX", "check_positive", "edge_free", "grow", "node_for_point",
           "visible_unknown"]
