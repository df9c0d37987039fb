"""A k-nearest-neighbour collision-free graph on a node lattice over known free space.

Nodes are the lattice points lying in known free cells, one extra node (the robot's start) and
any *anchor* nodes the simulator adds at free cells the lattice misses (``add_anchors``: a
doorway narrower than the lattice spacing, a frontier that no lattice node sees; see
:mod:`deepexplore.graph.anchors`).
Each node keeps its k nearest nodes (ties broken by node key, so the graph does not depend on
the order in which nodes were discovered) and a flag per slot saying whether the straight
segment to that neighbour crosses only known free cells. Edges are therefore directed, as in
the paper's code, and the node itself is its own nearest neighbour (a self-loop means "stay").

``update`` is incremental but provably equal to ``rebuild``: known cells never change, so a
clear segment stays clear; a blocked segment can only open if it crosses the changed box; and
a node's k-NN set can only change if a new node is at least as close as its current k-th.
Anchors are part of the graph's definition, like the start: ``rebuild`` keeps them, and a
graph rebuilt from the same belief with the same anchors is the same graph.
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from deepexplore.config import SimConfig
from deepexplore.graph import kernels
from deepexplore.sensing.belief import FREE
from deepexplore.sensing.raycast import segments_clear

Box = tuple[int, int, int, int]  # inclusive (x0, x1, y0, y1) in cells


def lattice_axes(shape: tuple[int, int], config: SimConfig) -> tuple[np.ndarray, np.ndarray]:
    """Lattice x and y coordinates: ``node_spacing`` cells apart, else ``node_grid`` points."""
    h, w = shape
    if config.node_spacing is not None:
        if config.node_spacing <= 0:
            raise ValueError(f"node_spacing must be > 0 cells, got {config.node_spacing}")
        s = float(config.node_spacing)
        # floor(x + 0.5), not np.round: banker's rounding of 2.5, 7.5, 12.5, ... alternates
        # down and up and pairs the lattice lines, which splits a k = 5 graph into clusters.
        xs = np.floor(np.arange(s / 2, w, s) + 0.5).astype(np.int64)
        ys = np.floor(np.arange(s / 2, h, s) + 0.5).astype(np.int64)
        # A last point at w - 0.5 rounds to w, one past the map (widths 3 mod 5 at s = 5).
        xs, ys = xs[xs < w], ys[ys < h]
    else:
        nx, ny = config.node_grid
        if nx < 2 or ny < 2:
            raise ValueError(f"node_grid needs at least 2 x 2 points, got {config.node_grid}")
        # The paper's lattice: np.linspace over the whole map, rounded.
        xs = np.linspace(0, w - 1, nx).round().astype(np.int64)
        ys = np.linspace(0, h - 1, ny).round().astype(np.int64)
    return np.unique(xs), np.unique(ys)


class LatticeGraph:
    """Nodes, k-NN slots and collision flags; see the module docstring for the invariants."""

    def __init__(self, shape: tuple[int, int], extra_node: tuple[int, int], config: SimConfig):
        self.shape = shape
        self.k = int(config.k_neighbors)
        if self.k < 1:
            raise ValueError(f"k_neighbors must be >= 1, got {self.k}")
        self.xs, self.ys = lattice_axes(shape, config)
        nx, ny = len(self.xs), len(self.ys)
        # Lookup from a cell to its lattice key, -1 where no lattice point is.
        self._col_of_x = np.full(shape[1], -1, dtype=np.int64)
        self._col_of_x[self.xs] = np.arange(nx)
        self._row_of_y = np.full(shape[0], -1, dtype=np.int64)
        self._row_of_y[self.ys] = np.arange(ny)
        self.num_lattice = nx * ny
        ex, ey = int(extra_node[0]), int(extra_node[1])
        self.extra_key = self.key_of(ex, ey)
        if self.extra_key < 0:
            self.extra_key = self.num_lattice  # off-lattice start gets its own key
        # Keys: lattice points, then the start (when off the lattice), then one per cell for
        # anchors (anchor_key), so that every node has a key that says where it is.
        self.num_keys = self.num_lattice + 1 + shape[0] * shape[1]
        self.index_of_key = np.full(self.num_keys, -1, dtype=np.int64)

        cap = 64
        self.n = 0
        self.num_anchors = 0
        self.coords = np.zeros((cap, 2), dtype=np.int64)
        self.keys = np.zeros(cap, dtype=np.int64)
        self.knn = np.zeros((cap, self.k), dtype=np.int64)
        self.knn_count = np.zeros(cap, dtype=np.int64)
        self.edge_ok = np.zeros((cap, self.k), dtype=np.bool_)
        self._add_nodes(np.array([[ex, ey]], dtype=np.int64), np.array([self.extra_key]))
        # k-NN search buckets 3 lattice spacings a side: the k = 20 nearest of a full lattice lie
        # within ~2.5 spacings, so a row visits ~9 buckets
        spacing = int(self.xs[1] - self.xs[0]) if len(self.xs) > 1 else 1
        self._bucket = max(1, 3 * spacing)
        self._back = np.zeros((0, 2), dtype=np.int64)

    # ------------------------------------------------------------------ nodes
    def key_of(self, x: int, y: int) -> int:
        if not (0 <= x < self.shape[1] and 0 <= y < self.shape[0]):
            return -1
        c, r = self._col_of_x[x], self._row_of_y[y]
        return int(r * len(self.xs) + c) if c >= 0 and r >= 0 else -1

    def anchor_key(self, x: int, y: int) -> int:
        """The key of an anchor node at cell (x, y)."""
        return self.num_lattice + 1 + int(y) * self.shape[1] + int(x)

    def node_at(self, x: int, y: int) -> int:
        """Index of the node at cell (x, y) (lattice point, start or anchor), or -1."""
        if not (0 <= x < self.shape[1] and 0 <= y < self.shape[0]):
            return -1
        for key in (self.key_of(x, y), self.extra_key, self.anchor_key(x, y)):
            i = self.index_of_key[key] if key >= 0 else -1
            if i >= 0 and self.coords[i, 0] == x and self.coords[i, 1] == y:
                return int(i)
        return -1

    def _grow(self, need: int) -> None:
        cap = self.coords.shape[0]
        if need <= cap:
            return
        new = max(need, 2 * cap)
        for name in ("coords", "keys", "knn", "knn_count", "edge_ok"):
            old = getattr(self, name)
            arr = np.zeros((new,) + old.shape[1:], dtype=old.dtype)
            arr[: self.n] = old[: self.n]
            setattr(self, name, arr)

    def _add_nodes(self, coords: np.ndarray, keys: np.ndarray) -> np.ndarray:
        fresh = self.index_of_key[keys] < 0
        coords, keys = coords[fresh], keys[fresh]
        m = len(keys)
        self._grow(self.n + m)
        idx = np.arange(self.n, self.n + m)
        self.coords[idx] = coords
        self.keys[idx] = keys
        self.index_of_key[keys] = idx
        self.n += m
        self.num_anchors += int((keys > self.num_lattice).sum())
        return idx

    def _free_lattice_in(self, belief: np.ndarray, box: Box) -> tuple[np.ndarray, np.ndarray]:
        """(coords, keys) of the known-free lattice points in ``box``, keys sorted."""
        x0, x1, y0, y1 = box
        return kernels.free_lattice_in(belief, self.xs, self.ys, FREE, x0, x1, y0, y1)

    # ------------------------------------------------------------------ k-NN
    def _knn_rows(self, rows: np.ndarray) -> None:
        """Recompute the k-NN slots of ``rows``: lattice and start nodes choose among lattice and
        start nodes only (an anchor never displaces one of their neighbours, so adding anchors
        leaves every existing edge in place); anchors choose among all nodes. Nearest by
        squared distance, ties to the smaller key (``kernels.knn_rows``)."""
        if len(rows) == 0:
            return
        n = self.n
        anchor = self.keys[rows] > self.num_lattice
        base = self.keys[:n] <= self.num_lattice
        for chosen, pool in ((rows[~anchor], base), (rows[anchor], np.ones(n, dtype=np.bool_))):
            if len(chosen):
                kernels.knn_rows(self.coords, self.keys, n, chosen, pool, self.k, self.num_keys,
                                 self._bucket, self.knn, self.knn_count)

    # ------------------------------------------------------------------ update
    def update(self, belief: np.ndarray, box: Box) -> np.ndarray:
        """Bring the graph up to date after the cells in ``box`` changed; return new node indices."""
        n_old = self.n
        coords, keys = self._free_lattice_in(belief, box)
        new = self._add_nodes(coords, keys)
        self._link(belief, n_old, new)
        # Rows just redone are exact already; re-checking their blocked slots is harmless.
        x0, x1, y0, y1 = box
        kernels.recheck_blocked(belief, self.coords, self.knn, self.knn_count, self.edge_ok,
                                self.n, x0, x1, y0, y1)
        self._refresh_back(belief)
        return new

    def add_anchors(self, belief: np.ndarray, cells: np.ndarray) -> np.ndarray:
        """Add anchor nodes at the free cells ``cells`` ((M, 2) x, y) and link them; return the
        indices of the nodes added (a cell that already holds a node adds none)."""
        cells = np.asarray(cells, dtype=np.int64).reshape(-1, 2)
        h, w = self.shape
        if len(cells) and ((cells < 0).any() or (cells[:, 0] >= w).any() or (cells[:, 1] >= h).any()):
            raise ValueError(f"anchor cells must lie in the {w} x {h} map, got {cells.tolist()}")
        if len(cells) and (belief[cells[:, 1], cells[:, 0]] != FREE).any():
            raise ValueError("anchor nodes must lie in known free cells")
        fresh = np.asarray([self.node_at(int(x), int(y)) < 0 for x, y in cells], dtype=bool)
        cells = np.unique(cells[fresh], axis=0) if fresh.any() else cells[:0]
        keys = self.num_lattice + 1 + cells[:, 1] * w + cells[:, 0]
        n_old = self.n
        new = self._add_nodes(cells, keys)
        self._link(belief, n_old, new)
        self._refresh_back(belief)
        return new

    def _link(self, belief: np.ndarray, n_old: int, new: np.ndarray) -> None:
        """k-NN rows and collision flags after nodes ``new`` joined the ``n_old`` before them."""
        n = self.n
        if n_old == 0 or len(new) == n:
            redo = np.arange(n)
        else:
            # Old nodes whose k-NN set may change: a new node within their k-th distance.
            old = np.arange(n_old)
            full = self.knn_count[old] >= self.k
            kth = self.knn[old, np.maximum(self.knn_count[old] - 1, 0)]
            dk2 = ((self.coords[old] - self.coords[kth]) ** 2).sum(-1)
            if len(new):
                # (A superset for lattice rows when the new nodes are anchors: redoing a row
                # is exact whether or not its set changed.) Integer squared distances; "<="
                # keeps ties, which a smaller key may win.
                touched = ~full | (kernels.nearest_d2(self.coords, old, new) <= dk2)
            else:
                touched = ~full
            redo = np.concatenate([old[touched], new])
        self._knn_rows(redo)
        kernels.check_rows(belief, self.coords, self.knn, self.knn_count, redo, self.edge_ok)

    def rebuild(self, belief: np.ndarray) -> None:
        """Recompute every node, k-NN set and edge from ``belief`` (the reference for ``update``)."""
        h, w = self.shape
        self.update(belief, (0, w - 1, 0, h - 1))
        every = np.arange(self.n)
        self._knn_rows(every)
        kernels.check_rows(belief, self.coords, self.knn, self.knn_count, every, self.edge_ok)
        self._refresh_back(belief)

    # ------------------------------------------------------------------ queries
    def neighbour_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """(N, W) neighbour indices and mask, W >= k: the collision-free k-NN slots first, in
        distance order, then the anchors that a node reaches only by an anchor's reverse edge.

        Lattice nodes never choose anchors as k-NN (see ``_knn_rows``), so without the second
        part a policy at a lattice node could not pick the anchor in a door the lattice misses,
        which may be the one way through it. Such an anchor takes the row's first free slot;
        where the row's k slots are taken, the arrays grow columns past k (masked in every
        other row), so that every edge of the graph is a slot. Without anchors W = k and the
        arrays are the k-NN slots alone."""
        n = self.n
        out = np.zeros((n, self.k), dtype=np.int64)
        mask = np.zeros((n, self.k), dtype=np.bool_)
        kernels.compact_neighbours(self.knn, self.knn_count, self.edge_ok, n, out, mask)
        if not len(self._back):
            return out, mask
        rows, anchors = self._back[:, 0], self._back[:, 1]  # sorted by row, then anchor
        fresh = ~((out[rows] == anchors[:, None]) & mask[rows]).any(axis=1)
        rows, anchors = rows[fresh], anchors[fresh]
        # Each row's new anchors take the slots after its own, in order.
        first = np.searchsorted(rows, rows)  # where each row's run starts
        slots = mask.sum(axis=1)[rows] + np.arange(len(rows)) - first
        width = max(self.k, int(slots.max()) + 1 if len(slots) else 0)
        if width > self.k:
            out = np.concatenate([out, np.zeros((n, width - self.k), np.int64)], axis=1)
            mask = np.concatenate([mask, np.zeros((n, width - self.k), np.bool_)], axis=1)
        out[rows, slots], mask[rows, slots] = anchors, True
        return out, mask

    def _edge_endpoints(self) -> tuple[np.ndarray, np.ndarray]:
        """(sources, targets) of the directed edges, self-loops excluded: the k-NN slots in row
        order, then the reverse of each anchor's edges that its neighbour lacks."""
        rows, slots = np.nonzero(self.edge_ok[: self.n])
        cols = self.knn[rows, slots]
        keep = rows != cols
        rows, cols = rows[keep], cols[keep]
        back = self._back_edges(rows, cols)
        if len(back):
            rows, cols = np.concatenate([rows, back[:, 0]]), np.concatenate([cols, back[:, 1]])
            order = np.argsort(rows, kind="stable")
            rows, cols = rows[order], cols[order]
        return rows, cols

    def _back_edges(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """The reverse anchor edges that ``rows -> cols`` lacks (see ``_refresh_back``)."""
        back = self._back
        if len(back) == 0:
            return back
        have = set(zip(rows.tolist(), cols.tolist(), strict=True))
        keep = [i for i, (j, a) in enumerate(back.tolist()) if (j, a) not in have]
        return back[keep]

    def _refresh_back(self, belief: np.ndarray) -> None:
        """(B, 2) edges j -> a for each k-NN slot a -> j of an anchor a whose reverse segment
        is clear: lattice nodes never choose anchors (see ``_knn_rows``), so without these the
        graph could leave an anchor but never reach one. (The walk of ``segment_clear`` is not
        symmetric, so each direction is checked on its own.)"""
        if not self.num_anchors:
            self._back = np.zeros((0, 2), dtype=np.int64)
            return
        anchors = np.nonzero(self.keys[: self.n] > self.num_lattice)[0]
        slots = np.arange(self.k)[None, :] < self.knn_count[anchors][:, None]
        j = self.knn[anchors][slots]
        a = np.broadcast_to(anchors[:, None], slots.shape)[slots]
        keep = j != a
        code = np.unique(j[keep] * self.n + a[keep])  # (j, a) pairs, once each, sorted by j then a
        pairs = np.stack([code // self.n, code % self.n], axis=1)
        c = self.coords
        clear = segments_clear(belief, c[pairs[:, 0]], c[pairs[:, 1]]) if len(pairs) else np.zeros(0, bool)
        self._back = np.ascontiguousarray(pairs[clear], dtype=np.int64).reshape(-1, 2)

    def edges(self) -> np.ndarray:
        """(E, 2) array of directed edges (i, j), self-loops excluded."""
        return np.stack(self._edge_endpoints(), axis=1)

    def edge_set_by_key(self) -> set[tuple[int, int]]:
        e = self.edges()
        return set(zip(self.keys[e[:, 0]].tolist(), self.keys[e[:, 1]].tolist(), strict=True))

    def adjacency(self) -> csr_matrix:
        """Sparse matrix of Euclidean edge lengths, for shortest paths (the edges of
        :meth:`_edge_endpoints`, in that order: see ``kernels.edge_csr``)."""
        n = self.n
        indptr, indices, lengths = kernels.edge_csr(self.knn, self.edge_ok, self.coords, n, self._back)
        return csr_matrix((lengths, indices, indptr), shape=(n, n))

    def shortest_paths(self, source: int) -> tuple[np.ndarray, np.ndarray]:
        """Graph distances and predecessors from ``source`` (Dijkstra, directed edges)."""
        dist, pred = dijkstra(self.adjacency(), directed=True, indices=source, return_predecessors=True)
        return dist, pred

    def path_lengths(self, source: int) -> np.ndarray:
        """The distances of :meth:`shortest_paths`, bit for bit, without the predecessors
        (``kernels.path_lengths``: ~15x faster at 240 nodes, for callers that need no path)."""
        indptr, indices, lengths = kernels.edge_csr(self.knn, self.edge_ok, self.coords, self.n, self._back)
        return kernels.path_lengths(indptr, indices, lengths, source)

    def cost_to_go(self, start: np.ndarray) -> np.ndarray:
        """(n,) each node's least ``start[s] + d(node, s)`` over the nodes s with a finite
        ``start`` (``kernels.path_lengths_from``); inf where none is reachable."""
        indptr, indices, lengths = kernels.edge_csr(self.knn, self.edge_ok, self.coords, self.n, self._back)
        return kernels.path_lengths_from(indptr, indices, lengths, np.asarray(start, dtype=np.float64))

    def out_neighbours(self, i: int) -> np.ndarray:
        """Nodes that node ``i`` has an edge to (itself included: "stay"), in slot order, then
        the anchors whose reverse edges start at ``i``."""
        slots = self.edge_ok[i, : self.knn_count[i]]
        own = self.knn[i, : self.knn_count[i]][slots]
        if not self.num_anchors:
            return own
        rows, cols = self._edge_endpoints()
        extra = cols[(rows == i) & ~np.isin(cols, own)]
        return np.concatenate([own, extra])

    def is_neighbour(self, i: int, j: int) -> bool:
        s = np.nonzero(self.knn[i, : self.knn_count[i]] == j)[0]
        if len(s) and self.edge_ok[i, s[0]]:
            return True
        return bool(self.num_anchors and j in self.out_neighbours(i))

def first_step_towards(pred: np.ndarray, source: int, target: int) -> int:
    """The first node after ``source`` on the shortest-path tree path to ``target``
    (``pred``: the predecessors of :meth:`LatticeGraph.shortest_paths` from ``source``)."""
    node = target
    while pred[node] != source:
        node = pred[node]
        if node < 0:
            raise ValueError(f"node {target} is not reachable from {source}")
    return int(node)
