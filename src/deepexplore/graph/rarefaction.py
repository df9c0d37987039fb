"""Graph rarefaction (paper §IV-D, Alg. 1): a sparse informative graph for large maps.

On a large map the dense informative graph has thousands of nodes, most of them with zero
utility, and far frontiers are many edges apart: more than the policy's encoder layers can
propagate over. ``rarefy`` keeps a small node set that still reaches all the information:

1. ``U``: the nodes with non-zero utility that the dense graph can reach from the robot.
2. Grouping (Alg. 1, lines 3-7): visit ``U`` by utility descending, then node key (so the
   result does not depend on the order in which nodes were discovered); a node not yet covered
   becomes a group *centre* and covers every uncovered node of ``U`` closer than ``radius``
   with a collision-free line from the centre.
3. Line-of-sight break points (lines 8-11): for each centre ``v``, the dense shortest path
   ``zeta`` from the robot to ``v`` is walked from the robot end with a reference node
   ``ref = zeta_0`` (the robot); when the segment ``ref -> zeta_i`` is blocked or at least
   ``radius`` long, ``zeta_{i-1}`` is kept and becomes the reference. Consecutive kept nodes
   (robot, break points, ``v``) form a chain of clear segments shorter than ``radius`` (or
   single dense edges), the *chain edges*.
4. ``V_s`` = robot + ``U`` (``keep_covered=True``, Alg. 1's ``V_s <- U``) or robot + centres
   (``keep_covered=False``) + break points. Edges (line 12), as in the dense graph: each
   sparse node's ``k_sparse`` nearest sparse nodes (itself first, ties by node key), those
   whose segment is collision-free. Plus the chain edges (``chain_edges="all"``: every one;
   ``"needed"``: only those needed for reachability) and, only where a covered node would
   otherwise be unreachable, the grouping edge centre -> node. So every sparse node is
   reachable from the robot even where its k nearest are blocked.

The walk is memoised on the shortest-path tree: starting at the robot end, the reference
after ``zeta_i`` depends only on the prefix ``zeta_0..zeta_i``, which is the tree path to
``zeta_i``; so each tree node is processed once however many paths pass through it, and the
result equals running Alg. 1's loop on every path independently.

Complexity (N dense nodes with k slots, U utility nodes in G groups, M sparse nodes, D =
radius, L = longest sparse edge, all in cells): Dijkstra ``O(N k log N)`` (skipped when the
caller passes ``paths``); grouping ``O(G U)`` compiled distance tests plus one line-of-sight
walk (``O(D)``) per node within ``radius``; the walk ``O(P D)`` for the ``P <= N`` tree nodes
on the union of the paths; sparse k-NN ``O(M k log M)`` (k-d tree) plus ``O(M k L)`` for the
segment checks; edge assembly ``O(M (k + c)^2)`` (compiled, per-row insertion sort; c =
chain edges in the row); reachability repair ``O(M k + A M)`` for A added edges (compiled).
Nothing is quadratic in N and nothing loops in Python.

Edges are directed (``i -> j`` checked with ``segment_clear`` from i to j), like the dense
graph's. The neighbour arrays have ``k_sparse`` columns, more (``SparseGraph.width``) where a
row's chain / fallback edges are not among its k nearest: the robot's row typically, which
gets an edge to the first break point towards each group.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba as nb
import numpy as np
from scipy.spatial import cKDTree

from deepexplore.config import SimConfig
from deepexplore.graph.informative import InformativeGraph, frontier_cost_to_go, node_features
from deepexplore.graph.observation import GraphObs
from deepexplore.sensing.raycast import segment_clear, segments_clear

# ---------------------------------------------------------------------------------- kernels


@nb.njit(cache=True, nogil=True)
def _group(belief, coords, order, r2):
    """Alg. 1 lines 3-7 on the utility nodes (local indices): centres and who covers whom.

    ``centre_of[j]`` is the centre that covered node j (a centre covers itself).
    """
    m = order.shape[0]
    centre_of = np.full(m, -1, dtype=np.int64)
    centres = np.empty(m, dtype=np.int64)
    c = 0
    for t in range(m):
        v = order[t]
        if centre_of[v] >= 0:
            continue
        centre_of[v] = v
        centres[c] = v
        c += 1
        xv = coords[v, 0]
        yv = coords[v, 1]
        for j in range(m):
            if centre_of[j] >= 0:
                continue
            dx = coords[j, 0] - xv
            dy = coords[j, 1] - yv
            if dx * dx + dy * dy < r2 and segment_clear(belief, xv, yv, coords[j, 0], coords[j, 1]):
                centre_of[j] = v
    return centres[:c], centre_of


@nb.njit(cache=True, nogil=True)
def _walk(belief, coords, pred, source, targets, r2):
    """Alg. 1 lines 8-11 for every target, memoised on the shortest-path tree ``pred``.

    Returns the kept flags (dense indices; the source and the break points) and the chain
    edges (src, dst) in dense indices. ``ref_after[u]`` is the reference node once the walk
    has processed ``u``; -1 where not yet computed.
    """
    n = pred.shape[0]
    ref_after = np.full(n, -1, dtype=np.int64)
    ref_after[source] = source
    kept = np.zeros(n, dtype=np.bool_)
    kept[source] = True
    cap = n + targets.shape[0]  # one edge into each break point, one into each target
    esrc = np.empty(cap, dtype=np.int64)
    edst = np.empty(cap, dtype=np.int64)
    ne = 0
    stack = np.empty(n, dtype=np.int64)
    for t in range(targets.shape[0]):
        v = targets[t]
        if v == source:
            continue
        top = 0
        u = v
        while ref_after[u] < 0:  # climb to the nearest processed ancestor (the source at worst)
            stack[top] = u
            top += 1
            u = pred[u]
        while top > 0:  # and walk back down, robot end first
            top -= 1
            u = stack[top]
            p = pred[u]
            r = ref_after[p]
            dx = coords[u, 0] - coords[r, 0]
            dy = coords[u, 1] - coords[r, 1]
            if dx * dx + dy * dy >= r2 or not segment_clear(belief, coords[r, 0], coords[r, 1],
                                                             coords[u, 0], coords[u, 1]):
                # ref -> zeta_{i-1} passed the test at step i-1 (or is the dense edge into it)
                if not kept[p]:
                    kept[p] = True
                    if r != p:
                        esrc[ne] = r
                        edst[ne] = p
                        ne += 1
                ref_after[u] = p
            else:
                ref_after[u] = r
        r = ref_after[v]
        if r != v:
            esrc[ne] = r
            edst[ne] = v
            ne += 1
    return kept, esrc[:ne], edst[:ne]


# ---------------------------------------------------------------------------------- helpers


def _knn_by_key(coords: np.ndarray, keys: np.ndarray, k: int) -> np.ndarray:
    """(M, min(k, M)) nearest nodes of every node, by squared distance then key (self first)."""
    m = len(coords)
    k = min(k, m)
    tree = cKDTree(coords)
    out = np.empty((m, k), dtype=np.int64)
    pending = np.arange(m)
    q = min(m, k + 8)
    big = int(keys.max()) + 1
    while len(pending):
        _, idx = tree.query(coords[pending], k=q)
        idx = np.asarray(idx, dtype=np.int64).reshape(len(pending), q)
        diff = coords[idx] - coords[pending][:, None, :]
        d2 = (diff * diff).sum(-1)
        order = np.argsort(d2 * big + keys[idx], axis=1)  # int64: exact, unique per row
        d2s = np.take_along_axis(d2, order, 1)
        chosen = np.take_along_axis(idx, order, 1)[:, :k]
        # Ties at the k-th distance may reach past the q returned; ask for more then.
        ambiguous = (q < m) & (d2s[:, k - 1] >= d2.max(axis=1))
        out[pending[~ambiguous]] = chosen[~ambiguous]
        pending = pending[ambiguous]
        q = min(m, 2 * q)
    return out


@nb.njit(cache=True, nogil=True)
def _assemble(k_sparse, coords, keys, knn, knn_ok, req_ptr, req_dst):
    """Neighbour rows: the clear slots of the k nearest (self first), plus the extra edges.

    ``knn`` rows are the k nearest in (distance, key) order, ``knn_ok`` their collision flags;
    ``req_dst[req_ptr[i]:req_ptr[i+1]]`` are row i's extra neighbours (chain / fallback edges,
    clear by construction). Each output row is in (distance, key) order, itself first.
    Returns (M, W) indices and mask, W = max(k_sparse, largest row).
    """
    m = knn.shape[0]
    q = knn.shape[1]
    extra = 0
    for i in range(m):
        extra = max(extra, req_ptr[i + 1] - req_ptr[i])
    cap = 1 + q + extra
    mark = np.full(m, -1, dtype=np.int64)  # mark[j] == i: j already in row i
    rows = np.zeros((m, cap), dtype=np.int64)
    counts = np.zeros(m, dtype=np.int64)
    for i in range(m):
        c = 1
        rows[i, 0] = i
        mark[i] = i
        for s in range(q):
            j = knn[i, s]
            if knn_ok[i, s] and mark[j] != i:
                mark[j] = i
                rows[i, c] = j
                c += 1
        for t in range(req_ptr[i], req_ptr[i + 1]):
            j = req_dst[t]
            if mark[j] != i:
                mark[j] = i
                rows[i, c] = j
                c += 1
        # Insertion sort by (d2, key); self (d2 = 0, coordinates unique) stays first.
        xi = coords[i, 0]
        yi = coords[i, 1]
        for a in range(2, c):
            j = rows[i, a]
            dj = (coords[j, 0] - xi) ** 2 + (coords[j, 1] - yi) ** 2
            b = a - 1
            while b >= 1:
                o = rows[i, b]
                do = (coords[o, 0] - xi) ** 2 + (coords[o, 1] - yi) ** 2
                if do < dj or (do == dj and keys[o] < keys[j]):
                    break
                rows[i, b + 1] = o
                b -= 1
            rows[i, b + 1] = j
        counts[i] = c
    width = k_sparse
    for i in range(m):
        width = max(width, counts[i])
    neighbors = np.zeros((m, width), dtype=np.int64)
    mask = np.zeros((m, width), dtype=np.bool_)
    for i in range(m):
        for s in range(counts[i]):
            neighbors[i, s] = rows[i, s]
            mask[i, s] = True
    return neighbors, mask


@nb.njit(cache=True, nogil=True)
def _repair(neighbors, mask, parent, start):
    """Make every node reachable from ``start`` by adding as few ``parent[w] -> w`` edges as this
    greedy finds: BFS along the rows; while some node is unreachable, add the edge into the
    lowest-index unreachable node whose parent is reached, and continue the BFS from it.

    ``parent`` (-1: none) must form a tree rooted at ``start`` over the nodes to connect.
    Returns the added edges (src, dst) and the final reachable flags.
    """
    m = neighbors.shape[0]
    seen = np.zeros(m, dtype=np.bool_)
    queue = np.empty(m, dtype=np.int64)
    add_src = np.empty(m, dtype=np.int64)
    add_dst = np.empty(m, dtype=np.int64)
    na = 0
    seen[start] = True
    queue[0] = start
    head = 0
    tail = 1
    while True:
        while head < tail:
            i = queue[head]
            head += 1
            for s in range(neighbors.shape[1]):
                if mask[i, s]:
                    j = neighbors[i, s]
                    if not seen[j]:
                        seen[j] = True
                        queue[tail] = j
                        tail += 1
        if tail == m:
            break
        w = -1
        for v in range(m):
            if not seen[v] and parent[v] >= 0 and seen[parent[v]]:
                w = v
                break
        if w < 0:
            break
        add_src[na] = parent[w]
        add_dst[na] = w
        na += 1
        seen[w] = True
        queue[tail] = w
        tail += 1
    return add_src[:na], add_dst[:na], seen


def _csr(m: int, src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    order = np.argsort(src, kind="stable")
    ptr = np.zeros(m + 1, dtype=np.int64)
    np.cumsum(np.bincount(src, minlength=m), out=ptr[1:])
    return ptr, np.ascontiguousarray(dst[order], dtype=np.int64)


# ---------------------------------------------------------------------------------- result


@dataclass
class SparseGraph:
    """The rarefied graph: the policy's input. The dense graph stays the one to drive on.

    Indices into the sparse graph are ``0..M-1`` (nodes ordered by dense-graph key);
    ``nodes[i]`` is the dense index of sparse node i. Valid for the dense graph state it was
    built from (``dense_pred`` is that state's shortest-path tree from the robot).
    """

    nodes: np.ndarray          # (M,) dense indices
    coords: np.ndarray         # (M, 2) cells
    neighbors: np.ndarray      # (M, W) sparse indices, self first, distance order, 0-padded
    neighbor_mask: np.ndarray  # (M, W)
    current: int               # the robot's node, sparse index
    centres: np.ndarray        # sparse indices of the group centres (paths were found to them)
    dense_current: int
    dense_pred: np.ndarray     # (N,) shortest-path tree of the dense graph from the robot
    dense_dist: np.ndarray     # (N,) its distances (inf: unreachable)
    n_dense: int
    radius: float
    k_sparse: int

    def __len__(self) -> int:
        return len(self.nodes)

    @property
    def width(self) -> int:
        """Neighbour columns: k_sparse, more where a row's chain / fallback edges do not fit."""
        return int(self.neighbors.shape[1])

    def index_of(self, dense_index: int) -> int:
        """Sparse index of a dense node, -1 if the node was rarefied away."""
        hit = np.nonzero(self.nodes == dense_index)[0]
        return int(hit[0]) if len(hit) else -1

    def edges(self) -> np.ndarray:
        """(E, 2) directed sparse edges (i, j), self-loops excluded."""
        rows, slots = np.nonzero(self.neighbor_mask)
        j = self.neighbors[rows, slots]
        keep = rows != j
        return np.stack([rows[keep], j[keep]], axis=1)

    def observation(self, graph: InformativeGraph, config: SimConfig | None = None) -> GraphObs:
        """The same observation as ``Explorer.observation()``, over the sparse nodes.

        Features come from the dense graph the sparse one was built from: coordinates,
        utility, guidepost, dense-graph path length and frontier cost-to-go of the kept nodes,
        normalised as in the dense observation.
        """
        cfg = config if config is not None else graph.config
        idx = self.nodes
        cost_to_go = frontier_cost_to_go(graph, self.dense_current, np.isfinite(self.dense_dist))
        feats = node_features(graph.coords[idx], graph.utility[idx], graph.visited_keys[graph.keys[idx]],
                              self.dense_dist[idx], cfg, cost_to_go[idx])
        return GraphObs(node_features=feats, neighbors=self.neighbors, neighbor_mask=self.neighbor_mask,
                        current=self.current)

    def dense_path_to(self, sparse_index: int) -> np.ndarray:
        """Dense node indices from the robot's node to sparse node ``sparse_index`` (both included).

        Consecutive entries are collision-free dense edges: the path to drive along.
        """
        target = int(self.nodes[sparse_index])
        if not np.isfinite(self.dense_dist[target]):
            raise ValueError(f"sparse node {sparse_index} (dense {target}) is not reachable")
        path = [target]
        node = target
        while node != self.dense_current:
            node = int(self.dense_pred[node])
            path.append(node)
        return np.array(path[::-1], dtype=np.int64)


# ---------------------------------------------------------------------------------- rarefy


def rarefy(graph: InformativeGraph, belief: np.ndarray, current: int, radius: float, k_sparse: int,
           *, paths: tuple[np.ndarray, np.ndarray] | None = None,
           keep_covered: bool = True, chain_edges: str = "all") -> SparseGraph:
    """The sparse informative graph of Alg. 1 (see the module docstring).

    ``current``: the robot's dense node; ``radius``: D_th in cells; ``k_sparse``: neighbours
    per sparse node. ``paths``: the dense ``(dist, pred)`` from ``graph.shortest_paths(current)``
    if the caller has it already. ``keep_covered``: Alg. 1 keeps every utility node
    (``V_s <- U``); False keeps only the group centres of ``U`` (a smaller graph, the covered
    nodes being within ``radius`` and line of sight of their centre). ``chain_edges``:
    ``"all"`` adds every chain edge to the k-NN edges; ``"needed"`` only those a greedy repair
    needs for every sparse node to be reachable from the robot (the paper's plain k-NN edge
    set wherever that already connects everything).

    Utility nodes the dense graph cannot reach from ``current`` are left out (no path, so
    nothing to drive to).
    """
    if radius <= 0:
        raise ValueError(f"radius must be > 0 cells, got {radius}")
    if k_sparse < 1:
        raise ValueError(f"k_sparse must be >= 1, got {k_sparse}")
    if chain_edges not in ("all", "needed"):
        raise ValueError(f"chain_edges must be 'all' or 'needed', not {chain_edges!r}")
    n = graph.n
    current = int(current)
    coords = graph.coords[:n]
    keys = graph.keys[:n]
    util = graph.utility[:n]
    dist, pred = paths if paths is not None else graph.shortest_paths(current)
    dist = np.asarray(dist)
    pred = np.ascontiguousarray(pred, dtype=np.int64)
    r2 = float(radius) ** 2

    # U: reachable utility nodes, in the visiting order (utility desc, key asc).
    u = np.nonzero((util > 0) & np.isfinite(dist))[0]
    u = u[u != current]
    u = u[np.lexsort((keys[u], -util[u]))]
    centres_l, centre_of_l = _group(belief, coords[u], np.arange(len(u), dtype=np.int64), r2)
    centres = u[centres_l]
    kept, csrc, cdst = _walk(belief, coords, pred, current, centres, r2)

    member = kept
    member[centres] = True
    if keep_covered:
        member[u] = True
    nodes = np.nonzero(member)[0]
    nodes = nodes[np.argsort(keys[nodes], kind="stable")]
    m = len(nodes)
    sparse_of = np.full(n, -1, dtype=np.int64)
    sparse_of[nodes] = np.arange(m)
    s_coords = coords[nodes]
    s_keys = keys[nodes]

    # The k nearest sparse nodes of each node, collision-checked from the node to its neighbour.
    knn = _knn_by_key(s_coords, s_keys, k_sparse)
    rows = np.repeat(np.arange(m, dtype=np.int64), knn.shape[1])
    knn_ok = segments_clear(belief, s_coords[rows], s_coords[knn.ravel()]).reshape(knn.shape)

    cur_s = int(sparse_of[current])
    chain_src, chain_dst = sparse_of[csrc], sparse_of[cdst]
    # Who connects each node if it must: its chain predecessor (first chain edge into it),
    # else (a covered node) the centre that covered it. A tree rooted at the robot.
    parent = np.full(m, -1, dtype=np.int64)
    if keep_covered:
        cov = np.nonzero(centre_of_l != np.arange(len(u)))[0]
        parent[sparse_of[u[cov]]] = sparse_of[u[centre_of_l[cov]]]
    first = np.unique(chain_dst, return_index=True)[1]
    parent[chain_dst[first]] = chain_src[first]
    parent[cur_s] = -1
    if chain_edges == "all":
        base_src, base_dst = chain_src, chain_dst
    else:
        base_src = base_dst = np.zeros(0, dtype=np.int64)
    ptr, dst = _csr(m, base_src, base_dst)
    neighbors, mask = _assemble(int(k_sparse), s_coords, s_keys, knn, knn_ok, ptr, dst)
    add_src, add_dst, _ = _repair(neighbors, mask, parent, cur_s)
    if len(add_src):
        ptr, dst = _csr(m, np.concatenate([base_src, add_src]), np.concatenate([base_dst, add_dst]))
        neighbors, mask = _assemble(int(k_sparse), s_coords, s_keys, knn, knn_ok, ptr, dst)

    return SparseGraph(
        nodes=nodes, coords=s_coords.copy(), neighbors=neighbors, neighbor_mask=mask,
        current=cur_s, centres=np.sort(sparse_of[centres]), dense_current=current,
        dense_pred=pred, dense_dist=dist, n_dense=n, radius=float(radius), k_sparse=int(k_sparse),
    )
