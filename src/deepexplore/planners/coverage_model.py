"""The coverage model: which reachable cells the robot would see, from where, at what cost.

The oracle plans against the ground truth, so it needs to predict exactly what a scan from
each ground-truth node reveals, and what a whole route reveals (the robot scans at every
node it passes, not only at its viewpoints). ``CoverageModel`` holds that prediction -- one
scan per node, taken with the simulator's own lidar kernel so that plan and execution agree
cell for cell -- together with the ground-truth shortest paths that price every move.

Cell sets are bitsets (uint64 words over the map's reachable cells): a route's coverage is
then a running bitwise OR and "how many new cells" a popcount, which keeps the many
coverage checks of the cover-tour search (``cover_tour``) cheap.
"""

from __future__ import annotations

import numba as nb
import numpy as np
from scipy.sparse.csgraph import dijkstra

from deepexplore.sensing.belief import FREE, UNKNOWN, new_belief
from deepexplore.sensing.lidar import scan, scan_bounds
from deepexplore.sim.explorer import Explorer


# ---------------------------------------------------------------------------- bitsets
def pack_bits(rows: np.ndarray) -> np.ndarray:
    """(..., R) bool -> (..., ceil(R / 64)) uint64 bitsets (padding bits zero)."""
    rows = np.asarray(rows, dtype=bool)
    pad = (-rows.shape[-1]) % 64
    if pad:
        rows = np.concatenate([rows, np.zeros(rows.shape[:-1] + (pad,), dtype=bool)], axis=-1)
    return np.ascontiguousarray(np.packbits(rows, axis=-1, bitorder="little")).view(np.uint64)


def popcount(bits: np.ndarray) -> np.ndarray | int:
    """Number of set bits along the last axis."""
    if bits.ndim == 1:
        return int(_count_bits(bits))
    return np.bitwise_count(bits).sum(axis=-1, dtype=np.int64)


# A hand-written SWAR bit count: np.bitwise_count is not available inside numba kernels.
@nb.njit(cache=True, nogil=True, inline="always")
def _pc64(x):
    x = x - ((x >> np.uint64(1)) & np.uint64(0x5555555555555555))
    x = (x & np.uint64(0x3333333333333333)) + ((x >> np.uint64(2)) & np.uint64(0x3333333333333333))
    x = (x + (x >> np.uint64(4))) & np.uint64(0x0F0F0F0F0F0F0F0F)
    return (x * np.uint64(0x0101010101010101)) >> np.uint64(56)


@nb.njit(cache=True, nogil=True)
def _count_bits(bits):
    c = np.uint64(0)
    for w in range(bits.shape[0]):
        c += _pc64(bits[w])
    return np.int64(c)


@nb.njit(cache=True, nogil=True)
def new_bits(vis: np.ndarray, rows: np.ndarray, covered: np.ndarray) -> np.ndarray:
    """For each row index r: number of bits of vis[rows[r]] not in ``covered``."""
    out = np.zeros(rows.shape[0], dtype=np.int64)
    for r in range(rows.shape[0]):
        i = rows[r]
        c = np.uint64(0)
        for w in range(vis.shape[1]):
            c += _pc64(vis[i, w] & ~covered[w])
        out[r] = np.int64(c)
    return out


# ---------------------------------------------------------------------------- the model
class CoverageModel:
    """Ground truth of one map as the oracle sees it.

    ``vis[i]``: bitset over the reachable free cells that a scan from ground-truth node ``i``
    sees (the simulator's own lidar kernel, so planned and real scans agree exactly);
    ``D``/``pred``: all-pairs shortest paths in the ground-truth graph (directed, as the graph).
    """

    def __init__(self, sim: Explorer, directed: bool = True) -> None:
        cfg = sim.config
        self.thr = int(cfg.done_unknown_cells)
        truth = sim.ground_truth
        self.gt = truth.graph.graph
        gt = self.gt
        n = gt.n
        h, w = truth.map.shape
        self.reach_flat = np.flatnonzero(truth.reachable)
        self.R = len(self.reach_flat)
        self.cell_of_flat = np.full(h * w, -1, dtype=np.int64)
        self.cell_of_flat[self.reach_flat] = np.arange(self.R)
        belief = new_belief(truth.map.shape)
        row = np.zeros(self.R, dtype=bool)
        vis = np.zeros((n, (self.R + 63) // 64), dtype=np.uint64)
        for i in range(n):
            p = (int(gt.coords[i, 0]), int(gt.coords[i, 1]))
            scan(belief, truth.map.free, truth.reachable, p, cfg.sensor_range, cfg.num_rays,
                 cfg.max_wall_cells)
            x0, x1, y0, y1 = scan_bounds(p, cfg.sensor_range, truth.map.shape)
            win = belief[y0:y1 + 1, x0:x1 + 1]
            ys, xs = np.nonzero((win == FREE) & truth.reachable[y0:y1 + 1, x0:x1 + 1])
            ids = self.cell_of_flat[(ys + y0) * w + xs + x0]
            row[ids] = True
            vis[i] = pack_bits(row)
            row[ids] = False
            win[:] = UNKNOWN
        self.vis = vis
        self.vis_count = popcount(vis)
        self.D, self.pred = dijkstra(gt.adjacency(), directed=directed, return_predecessors=True)
        self._seg: dict[tuple[int, int], np.ndarray] = {}
        self.full = np.zeros(vis.shape[1], dtype=np.uint64)
        self.full[:] = ~np.uint64(0)
        tail = self.R % 64
        if tail:
            self.full[-1] = np.uint64((1 << tail) - 1)

    # ------------------------------------------------------------ helpers
    def gt_index(self, key: int) -> int:
        return int(self.gt.index_of_key[key])

    def seen_bits(self, belief: np.ndarray) -> np.ndarray:
        """Bitset of the reachable cells known free in ``belief``."""
        return pack_bits(belief.ravel()[self.reach_flat] == FREE)

    def unseen(self, bits: np.ndarray) -> int:
        return self.R - int(popcount(bits))

    def path_nodes(self, a: int, b: int) -> list[int]:
        """Nodes of the ground-truth shortest path a -> b, both ends included."""
        out = [b]
        pr = self.pred[a]
        while out[-1] != a:
            p = pr[out[-1]]
            if p < 0:
                return [a, b]  # unreachable: pretend a jump (never taken as a real path)
            out.append(int(p))
        return out[::-1]

    def seg(self, a: int, b: int) -> np.ndarray:
        """Coverage of the scans at every node of the path a -> b."""
        k = (a, b)
        s = self._seg.get(k)
        if s is None:
            if len(self._seg) > 20000:
                self._seg.clear()
            s = np.bitwise_or.reduce(self.vis[self.path_nodes(a, b)], axis=0)
            self._seg[k] = s
        return s

    def route_cover(self, start: int, order, base: np.ndarray, path_aware: bool = True,
                    head: tuple[int, list[int]] | None = None) -> np.ndarray:
        """Cells seen after scanning along the route start -> order[0] -> order[1] ...

        ``head = (target, nodes)``: if ``order[0] == target`` the first leg is ``nodes`` (the
        path the robot has committed to) instead of the ground-truth shortest path.
        """
        bits = base | self.vis[start]
        prev = start
        for i, v in enumerate(order):
            if i == 0 and head is not None and head[0] == v and path_aware:
                leg = np.bitwise_or.reduce(self.vis[head[1]], axis=0) if head[1] else self.vis[v]
            else:
                leg = self.seg(prev, v) if path_aware else self.vis[v]
            bits = bits | leg
            prev = v
        return bits

    def route_unseen(self, start: int, order, base: np.ndarray, path_aware: bool = True,
                     head: tuple[int, list[int]] | None = None) -> int:
        return self.unseen(self.route_cover(start, order, base, path_aware, head))
