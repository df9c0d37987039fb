"""Numba kernels of the graph: edge collision checks, node utility, neighbour compaction."""

from __future__ import annotations

import numba as nb
import numpy as np

from deepexplore.sensing.raycast import segment_clear


@nb.njit(cache=True, nogil=True)
def check_rows(belief, coords, knn, knn_count, rows, edge_ok):
    """Collision-check every k-NN slot of the given rows."""
    for r in range(rows.shape[0]):
        i = rows[r]
        for s in range(knn.shape[1]):
            if s < knn_count[i]:
                j = knn[i, s]
                edge_ok[i, s] = segment_clear(belief, coords[i, 0], coords[i, 1], coords[j, 0], coords[j, 1])
            else:
                edge_ok[i, s] = False


@nb.njit(cache=True, nogil=True)
def recheck_blocked(belief, coords, knn, knn_count, edge_ok, n, x0, x1, y0, y1):
    """Re-check blocked slots whose segment's bounding box meets the changed box.

    Known cells never change, so a clear segment stays clear; only blocked ones can open,
    and only if one of their cells was in the changed box.
    """
    for i in range(n):
        xi = coords[i, 0]
        yi = coords[i, 1]
        for s in range(knn_count[i]):
            if edge_ok[i, s]:
                continue
            j = knn[i, s]
            xj = coords[j, 0]
            yj = coords[j, 1]
            if max(xi, xj) < x0 or min(xi, xj) > x1 or max(yi, yj) < y0 or min(yi, yj) > y1:
                continue
            edge_ok[i, s] = segment_clear(belief, xi, yi, xj, yj)


@nb.njit(cache=True, nogil=True)
def _frontier_window(frontier, block, coords, rows, reach):
    """The common window of the rows' disks, in blocks: (by_lo, by_hi, bx_lo, bx_hi), clipped."""
    hb, wb = frontier.shape
    by_lo, by_hi, bx_lo, bx_hi = hb, -1, wb, -1
    for r in range(rows.shape[0]):
        i = rows[r]
        by_lo = min(by_lo, coords[i, 1] // block - reach)
        by_hi = max(by_hi, coords[i, 1] // block + reach)
        bx_lo = min(bx_lo, coords[i, 0] // block - reach)
        bx_hi = max(bx_hi, coords[i, 0] // block + reach)
    by_lo, bx_lo = max(0, by_lo), max(0, bx_lo)
    by_hi, bx_hi = min(hb - 1, by_hi), min(wb - 1, bx_hi)
    return by_lo, by_hi, bx_lo, bx_hi


@nb.njit(cache=True, nogil=True)
def _frontier_rows(frontier, by_lo, by_hi, bx_lo, bx_hi):
    """Frontier blocks of the window, CSR by block row: columns of row by at ptr[by - by_lo] ..."""
    height = max(0, by_hi - by_lo + 1)
    ptr = np.zeros(height + 1, dtype=np.int64)
    for by in range(by_lo, by_hi + 1):
        c = 0
        for bx in range(bx_lo, bx_hi + 1):
            if frontier[by, bx]:
                c += 1
        ptr[by - by_lo + 1] = ptr[by - by_lo] + c
    cols = np.empty(ptr[height], dtype=np.int64)
    t = 0
    for by in range(by_lo, by_hi + 1):
        for bx in range(bx_lo, bx_hi + 1):
            if frontier[by, bx]:
                cols[t] = bx
                t += 1
    return ptr, cols


@nb.njit(cache=True, nogil=True)
def node_utility(belief, frontier, block, coords, keys, visited_keys, rows, radius, threshold,
                 utility, visible):
    """Frontiers within ``radius`` (strictly) in line of sight of each row's node.

    Counts ``<= threshold`` are zeroed: a handful of frontier blocks is sensor noise at a
    corner, not information worth a detour. Visited nodes have zero utility (as in the paper's
    code): the robot has scanned from there, and what it still "sees" from there are frontiers
    in lidar shadow that this viewpoint can never resolve. ``visible`` receives the count
    before thresholding, for planners that must finish off the last small frontiers.

    Why the frontier list: with the large profile's one-cell frontier blocks the disk around
    a node is ~90 x 90 blocks, of which a few dozen are frontiers; scanning the disk per node
    was most of the cost (the rollout teacher spent ~40 % of its time here). The frontier
    blocks of the rows' common window are listed once, by block row (``_frontier_window``,
    ``_frontier_rows``), and each node walks only the rows its disk meets.
    """
    m = rows.shape[0]
    if m == 0:
        return
    r2 = radius * radius
    reach = int(np.ceil(radius / block)) + 1
    by_lo, by_hi, bx_lo, bx_hi = _frontier_window(frontier, block, coords, rows, reach)
    ptr, cols = _frontier_rows(frontier, by_lo, by_hi, bx_lo, bx_hi)
    for r in range(m):
        i = rows[r]
        if visited_keys[keys[i]]:
            utility[i] = 0
            visible[i] = 0
            continue
        x = coords[i, 0]
        y = coords[i, 1]
        by_c = y // block
        count = 0
        for by in range(max(by_lo, by_c - reach), min(by_hi, by_c + reach) + 1):
            fy = by * block
            dy2 = (fy - y) * (fy - y)
            if dy2 >= r2:
                continue
            for t in range(ptr[by - by_lo], ptr[by - by_lo + 1]):
                fx = cols[t] * block
                if (fx - x) * (fx - x) + dy2 >= r2:
                    continue
                if segment_clear(belief, x, y, fx, fy):
                    count += 1
        visible[i] = count
        utility[i] = count if count > threshold else 0


@nb.njit(cache=True, nogil=True)
def compact_neighbours(knn, knn_count, edge_ok, n, out, out_mask):
    """Pack each node's collision-free k-NN slots to the front, keeping distance order."""
    for i in range(n):
        c = 0
        for s in range(knn_count[i]):
            if edge_ok[i, s]:
                out[i, c] = knn[i, s]
                out_mask[i, c] = True
                c += 1
        for s in range(c, out.shape[1]):
            out[i, s] = 0
            out_mask[i, s] = False


@nb.njit(cache=True, nogil=True)
def edge_csr(knn, edge_ok, coords, n, back):
    """(indptr, indices, lengths) of the directed edge-length matrix, CSR, rows in order.

    The same entries in the same order as ``LatticeGraph._edge_endpoints`` gives them: each
    row's collision-free k-NN slots in slot order (self-loops left out), then its reverse
    anchor edges (``back``, (B, 2) sorted by source) that the slots lack. Lengths are
    ``hypot`` of the float64 coordinate differences. One pass, no temporaries: building this
    with numpy and scipy's checks cost more than the Dijkstra it feeds.
    """
    k = knn.shape[1]
    n_back = back.shape[0]
    indptr = np.zeros(n + 1, dtype=np.int32)
    cap = 0
    for i in range(n):
        for s in range(k):
            if edge_ok[i, s]:
                cap += 1
    cap += n_back
    indices = np.empty(cap, dtype=np.int32)
    lengths = np.empty(cap, dtype=np.float64)
    e = 0
    b = 0
    for i in range(n):
        start = e
        xi = np.float64(coords[i, 0])
        yi = np.float64(coords[i, 1])
        for s in range(k):
            if edge_ok[i, s]:
                j = knn[i, s]
                if j != i:
                    indices[e] = j
                    lengths[e] = np.hypot(xi - np.float64(coords[j, 0]), yi - np.float64(coords[j, 1]))
                    e += 1
        while b < n_back and back[b, 0] < i:
            b += 1
        while b < n_back and back[b, 0] == i:
            a = back[b, 1]
            present = False
            for t in range(start, e):
                if indices[t] == a:
                    present = True
                    break
            if not present:
                indices[e] = a
                lengths[e] = np.hypot(xi - np.float64(coords[a, 0]), yi - np.float64(coords[a, 1]))
                e += 1
            b += 1
        indptr[i + 1] = e
    return indptr, indices[:e], lengths[:e]


@nb.njit(cache=True, nogil=True, inline="always")
def _heap_push(heap_d, heap_v, size, d, v):
    """Push (d, v) onto the binary min-heap of its first ``size`` entries; returns the new size."""
    i = size
    while i > 0:
        p = (i - 1) // 2
        if heap_d[p] <= d:
            break
        heap_d[i] = heap_d[p]
        heap_v[i] = heap_v[p]
        i = p
    heap_d[i] = d
    heap_v[i] = v
    return size + 1


@nb.njit(cache=True, nogil=True, inline="always")
def _heap_pop(heap_d, heap_v, size):
    """(d, v, new size): the heap's smallest entry, removed (the last one sifts down from the root)."""
    d = heap_d[0]
    v = heap_v[0]
    size -= 1
    if size > 0:
        ld = heap_d[size]
        lv = heap_v[size]
        i = 0
        while True:
            c = 2 * i + 1
            if c >= size:
                break
            if c + 1 < size and heap_d[c + 1] < heap_d[c]:
                c += 1
            if heap_d[c] >= ld:
                break
            heap_d[i] = heap_d[c]
            heap_v[i] = heap_v[c]
            i = c
        heap_d[i] = ld
        heap_v[i] = lv
    return d, v, size


@nb.njit(cache=True, nogil=True)
def path_lengths(indptr, indices, lengths, source):
    """Graph distances from ``source`` over a CSR edge-length matrix (Dijkstra, binary heap).

    The distances equal scipy's ``dijkstra`` bit for bit: with positive edge lengths each
    node's distance is the minimum over its in-edges of ``dist[u] + length`` (float64, the
    same sum), whatever order the nodes leave the heap in. Predecessors are not computed,
    since on equal-length paths they depend on that order (``LatticeGraph.shortest_paths``
    keeps scipy's for them). Unreachable nodes get inf. Used by the observation, where
    scipy's input checks cost ~5x the search itself on a 240-node graph.
    """
    start = np.full(indptr.shape[0] - 1, np.inf)
    start[source] = 0.0
    return path_lengths_from(indptr, indices, lengths, start)


@nb.njit(cache=True, nogil=True)
def path_lengths_from(indptr, indices, lengths, start):
    """Multi-source Dijkstra: for every node, the least ``start[s] + d(s, node)`` over the
    sources s (the nodes whose ``start`` is finite; it may be negative), over a CSR
    edge-length matrix; inf where no source reaches. On the symmetric graphs of this package
    ``d(s, node) = d(node, s)``, so this is each node's cost-to-go to its best source."""
    n = indptr.shape[0] - 1
    dist = start.copy()
    done = np.zeros(n, dtype=np.bool_)
    # lazy deletion: a node is pushed once per source and at every improvement, its stale
    # entries skipped when popped
    heap_d = np.empty(indices.shape[0] + n + 1, dtype=np.float64)
    heap_v = np.empty(indices.shape[0] + n + 1, dtype=np.int32)
    size = 0
    for s in range(n):
        if np.isfinite(start[s]):
            size = _heap_push(heap_d, heap_v, size, start[s], s)
    while size > 0:
        d, u, size = _heap_pop(heap_d, heap_v, size)
        if done[u]:
            continue
        done[u] = True
        for e in range(indptr[u], indptr[u + 1]):
            v = indices[e]
            nd = d + lengths[e]
            if nd < dist[v]:
                dist[v] = nd
                size = _heap_push(heap_d, heap_v, size, nd, v)
    return dist


@nb.njit(cache=True, nogil=True)
def _bucket_grid(coords, n, in_pool, bucket):
    """Square buckets of ``bucket`` cells over the pool's bounding box, by counting sort:
    (x_lo, y_lo, nbx, nby, start, items), bucket b holding ``items[start[b]:start[b + 1]]``
    (pool nodes in index order). nbx = 0 when the pool is empty."""
    m = 0
    x_lo = y_lo = np.int64(1) << 62
    x_hi = y_hi = -(np.int64(1) << 62)
    for j in range(n):
        if in_pool[j]:
            m += 1
            x_lo = min(x_lo, coords[j, 0])
            x_hi = max(x_hi, coords[j, 0])
            y_lo = min(y_lo, coords[j, 1])
            y_hi = max(y_hi, coords[j, 1])
    if m == 0:
        return 0, 0, 0, 0, np.zeros(1, dtype=np.int64), np.zeros(0, dtype=np.int64)
    nbx = (x_hi - x_lo) // bucket + 1
    nby = (y_hi - y_lo) // bucket + 1
    start = np.zeros(nbx * nby + 1, dtype=np.int64)
    for j in range(n):
        if in_pool[j]:
            start[((coords[j, 1] - y_lo) // bucket) * nbx + (coords[j, 0] - x_lo) // bucket + 1] += 1
    for b in range(nbx * nby):
        start[b + 1] += start[b]
    fill = start[:-1].copy()
    items = np.empty(m, dtype=np.int64)
    for j in range(n):
        if in_pool[j]:
            b = ((coords[j, 1] - y_lo) // bucket) * nbx + (coords[j, 0] - x_lo) // bucket
            items[fill[b]] = j
            fill[b] += 1
    return x_lo, y_lo, nbx, nby, start, items


@nb.njit(cache=True, nogil=True, inline="always")
def _offer_bucket(b, start, items, coords, keys, xi, yi, mult, best_c, best_j, count):
    """Offer bucket b's nodes to the sorted k best (composite d2 * mult + key); returns the count."""
    kk = best_c.shape[0]
    for t in range(start[b], start[b + 1]):
        j = items[t]
        dx = coords[j, 0] - xi
        dy = coords[j, 1] - yi
        c = (dx * dx + dy * dy) * mult + keys[j]
        if count < kk:
            p = count
            count += 1
        elif c < best_c[kk - 1]:
            p = kk - 1
        else:
            continue
        while p > 0 and best_c[p - 1] > c:
            best_c[p] = best_c[p - 1]
            best_j[p] = best_j[p - 1]
            p -= 1
        best_c[p] = c
        best_j[p] = j
    return count


@nb.njit(cache=True, nogil=True)
def knn_rows(coords, keys, n, rows, in_pool, k, key_span, bucket, knn, knn_count):
    """k-NN slots of ``rows`` among the nodes j < n with ``in_pool[j]``: the (up to) k pool
    nodes with the smallest ``(d2, key)``, in that order (d2 the integer squared distance,
    so the order is exact and ties go to the smaller key). Writes ``knn[r]`` (zeros past the
    count) and ``knn_count[r]``.

    The pool is binned into square buckets of ``bucket`` cells; each row searches rings of
    buckets outwards and stops once no unvisited bucket can hold a point as close as its k-th,
    so a row costs ~k candidates whatever the graph's size (a k-d tree rebuilt at every
    update cost more than the queries it served).
    """
    x_lo, y_lo, nbx, nby, start, items = _bucket_grid(coords, n, in_pool, bucket)
    kk = min(k, items.shape[0])
    best_c = np.empty(kk, dtype=np.int64)
    best_j = np.empty(kk, dtype=np.int64)
    mult = key_span + 1
    for r in range(rows.shape[0]):
        i = rows[r]
        xi = coords[i, 0]
        yi = coords[i, 1]
        count = 0
        if kk > 0:
            # the query's bucket, clamped to the grid (a query outside the pool's box only
            # makes the bound below more conservative)
            qx = min(max((xi - x_lo) // bucket, 0), nbx - 1)
            qy = min(max((yi - y_lo) // bucket, 0), nby - 1)
            ring = 0
            while True:
                for by in range(max(qy - ring, 0), min(qy + ring, nby - 1) + 1):
                    edge_row = by == qy - ring or by == qy + ring
                    step = 1 if edge_row else 2 * ring  # inner rows: only the ring's two ends
                    for bx in range(qx - ring, qx + ring + 1, step):
                        if 0 <= bx < nbx:
                            count = _offer_bucket(by * nbx + bx, start, items, coords, keys, xi, yi, mult,
                                                  best_c, best_j, count)
                # Every point beyond this ring is at least ring * bucket + 1 cells away along x
                # or y; stop when even that is farther than the k-th found (strictly: an equal
                # distance may still win by its smaller key), or when the grid is all visited.
                gap = ring * bucket + 1
                if count == kk and best_c[kk - 1] // mult < gap * gap:
                    break
                if qx - ring <= 0 and qy - ring <= 0 and qx + ring >= nbx - 1 and qy + ring >= nby - 1:
                    break
                ring += 1
        for s in range(count):
            knn[i, s] = best_j[s]
        for s in range(count, knn.shape[1]):
            knn[i, s] = 0
        knn_count[i] = count


@nb.njit(cache=True, nogil=True)
def nearest_d2(coords, rows, targets):
    """(len(rows),) the squared distance from each row's node to the nearest of ``targets``."""
    out = np.empty(rows.shape[0], dtype=np.int64)
    for r in range(rows.shape[0]):
        i = rows[r]
        best = np.int64(1) << 62
        for t in range(targets.shape[0]):
            j = targets[t]
            dx = coords[j, 0] - coords[i, 0]
            dy = coords[j, 1] - coords[i, 1]
            best = min(best, dx * dx + dy * dy)
        out[r] = best
    return out


@nb.njit(cache=True, nogil=True)
def free_lattice_in(belief, xs, ys, free_value, x0, x1, y0, y1):
    """(coords (M, 2), keys (M,)) of the lattice points (xs[c], ys[r]) in the box
    [x0, x1] x [y0, y1] whose cell is ``free_value``, row-major (so keys ``r * len(xs) + c``
    come out sorted)."""
    nx = xs.shape[0]
    c_lo = nx
    c_hi = -1
    for c in range(nx):
        if x0 <= xs[c] <= x1:
            c_lo = min(c_lo, c)
            c_hi = max(c_hi, c)
    r_lo = ys.shape[0]
    r_hi = -1
    for r in range(ys.shape[0]):
        if y0 <= ys[r] <= y1:
            r_lo = min(r_lo, r)
            r_hi = max(r_hi, r)
    m = 0
    for r in range(r_lo, r_hi + 1):
        for c in range(c_lo, c_hi + 1):
            if belief[ys[r], xs[c]] == free_value:
                m += 1
    coords = np.empty((m, 2), dtype=np.int64)
    keys = np.empty(m, dtype=np.int64)
    t = 0
    for r in range(r_lo, r_hi + 1):
        for c in range(c_lo, c_hi + 1):
            if belief[ys[r], xs[c]] == free_value:
                coords[t, 0] = xs[c]
                coords[t, 1] = ys[r]
                keys[t] = r * nx + c
                t += 1
    return coords, keys
