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
def node_utility(belief, frontier, block, coords, keys, visited_keys, rows, radius, threshold,
                 utility, visible):
    """Frontiers within ``radius`` (strictly) in line of sight of each row's node.

    Counts ``<= threshold`` are zeroed: a handful of frontier blocks is sensor noise at a
    corner, not information worth a detour. Visited nodes have zero utility (as in the paper's
    code): the robot has scanned from there, and what it still "sees" from there are frontiers
    in lidar shadow that this viewpoint can never resolve. ``visible`` receives the count
    before thresholding, for planners that must finish off the last small frontiers.
    """
    hb, wb = frontier.shape
    r2 = radius * radius
    reach = int(np.ceil(radius / block)) + 1
    for r in range(rows.shape[0]):
        i = rows[r]
        if visited_keys[keys[i]]:
            utility[i] = 0
            visible[i] = 0
            continue
        x = coords[i, 0]
        y = coords[i, 1]
        bx_c = x // block
        by_c = y // block
        count = 0
        for by in range(max(0, by_c - reach), min(hb, by_c + reach + 1)):
            fy = by * block
            for bx in range(max(0, bx_c - reach), min(wb, bx_c + reach + 1)):
                if not frontier[by, bx]:
                    continue
                fx = bx * block
                d2 = (fx - x) * (fx - x) + (fy - y) * (fy - y)
                if d2 >= r2:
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
