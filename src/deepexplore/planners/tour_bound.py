"""A lower bound on the length of any exploration tour, to say how far from optimal a tour is.

The oracle's tours are feasible, hence upper bounds of the shortest exploration; nothing in
its search is exact. ``tour_lower_bound`` brackets the optimum from below: it finds groups
of nodes the robot provably must visit (too many cells are seen from nowhere else) and
solves exactly the shortest open path through one node of each group, in distances that
no robot path can undercut. The gap between the two bounds is the oracle's worst possible
optimality gap on that map.
"""

from __future__ import annotations

from collections.abc import Sequence

import numba as nb
import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from deepexplore.planners.coverage_model import CoverageModel, popcount
from deepexplore.sensing.belief import ground_truth_belief
from deepexplore.sensing.raycast import segments_clear
from deepexplore.sim.explorer import Explorer

# A must-visit group: (visibility-graph distance from the start, member nodes, membership mask).
Group = tuple[float, np.ndarray, np.ndarray]


@nb.njit(cache=True, nogil=True)
def _outside_union(vis, in_group):
    out = np.zeros(vis.shape[1], dtype=np.uint64)
    for i in range(vis.shape[0]):
        if not in_group[i]:
            for w in range(vis.shape[1]):
                out[w] |= vis[i, w]
    return out


@nb.njit(cache=True, nogil=True)
def _group_path_lb(DL, start, nodes, gid, k):
    """Shortest open path from ``start`` visiting >= 1 node of each of ``k`` groups (exact DP)."""
    t = nodes.shape[0]
    full = 1 << k
    f = np.full((full, t), np.inf)
    for a in range(t):
        f[1 << gid[a], a] = DL[start, nodes[a]]
    for S in range(1, full):
        for a in range(t):
            v = f[S, a]
            if v == np.inf:
                continue
            for b in range(t):
                if (S >> gid[b]) & 1:
                    continue
                T = S | (1 << gid[b])
                c = v + DL[nodes[a], nodes[b]]
                if c < f[T, b]:
                    f[T, b] = c
    best = np.inf
    for a in range(t):
        if f[full - 1, a] < best:
            best = f[full - 1, a]
    return best


def visibility_graph_distances(sim: Explorer, model: CoverageModel) -> np.ndarray:
    """All-pairs shortest paths over EVERY collision-free segment between ground-truth nodes.

    Any robot path between graph nodes is a chain of such segments (informative edges are
    collision-free in the belief, whose free cells are ground-truth reachable cells), so these
    distances are lower bounds of what the robot can travel between two nodes.
    """
    gt = model.gt
    n = gt.n
    c = gt.coords[:n].astype(np.int64)
    ii, jj = np.nonzero(~np.eye(n, dtype=bool))
    ok = segments_clear(ground_truth_belief(sim.ground_truth.reachable), c[ii], c[jj])
    ii, jj = ii[ok], jj[ok]
    w = np.hypot(*(c[ii] - c[jj]).T.astype(float))
    return dijkstra(csr_matrix((w, (ii, jj)), shape=(n, n)), directed=True)


def _must_visit_groups(model: CoverageModel, DL: np.ndarray, DLs: np.ndarray, start: int,
                       seeable: np.ndarray, allowance: int, radii: Sequence[float]) -> list[Group]:
    """For each node (farthest first), the smallest ball around it that the robot must enter."""
    groups, seen_sets = [], set()
    for centre in np.argsort(-DLs[start], kind="stable"):
        if not np.isfinite(DLs[start, centre]):
            continue
        for rho in radii:
            in_group = DLs[centre] <= rho
            if in_group[start]:
                break
            if popcount(seeable & ~_outside_union(model.vis, in_group)) > allowance:
                members = np.nonzero(in_group)[0]
                if members.tobytes() not in seen_sets:
                    seen_sets.add(members.tobytes())
                    groups.append((float(DL[start, members].min()), members, in_group))
                break
    return groups


def _groups_bound(DL: np.ndarray, start: int, groups: list[Group], chosen: list[int]) -> float:
    """Exact shortest open path from ``start`` through one node of each chosen group."""
    nodes = np.concatenate([groups[g][1] for g in chosen]).astype(np.int64)
    gid = np.concatenate([np.full(len(groups[g][1]), k) for k, g in enumerate(chosen)])
    return float(_group_path_lb(DL, int(start), nodes, gid.astype(np.int64), len(chosen)))


def _select_groups(DL: np.ndarray, DLs: np.ndarray, start: int, groups: list[Group], n: int,
                   max_groups: int, pool_size: int) -> tuple[float, list[int]]:
    """Greedily add disjoint groups: of the ``pool_size`` farthest, the one raising the bound most."""
    chosen: list[int] = []
    used = np.zeros(n, dtype=bool)
    lb = 0.0
    while len(chosen) < max_groups:
        spread = []
        for gi, (value, members, _) in enumerate(groups):
            if used[members].any():
                continue
            score = value
            for g in chosen:
                score = min(score, float(DLs[np.ix_(members, groups[g][1])].min()))
            spread.append((-score, gi))
        if not spread:
            break
        spread.sort()
        scored = [(_groups_bound(DL, start, groups, chosen + [gi]), -k, gi)
                  for k, (_, gi) in enumerate(spread[:pool_size])]
        value, _, best = max(scored)
        chosen.append(best)
        used |= groups[best][2]
        lb = max(lb, value)
    return lb, chosen


def tour_lower_bound(sim: Explorer, model: CoverageModel, start: int, max_groups: int = 12,
                     radii=tuple(range(5, 160, 5)), candidates_per_step: int = 40) -> dict:
    """A valid lower bound of any exploration tour's length from ``start`` (fresh episode).

    Cells no node sees are unseen whatever the robot does; with ``A`` = done_unknown_cells
    minus their number, any set of more than ``A`` seeable cells must have a seen cell. For
    a group G of nodes, the cells seen only from G are such a set if there are more than A
    of them, so the robot must visit G. Groups are the smallest visibility-graph balls around
    each node that qualify; disjoint ones are added greedily, each time the one (of the
    ``candidates_per_step`` farthest from the start and the groups already chosen) that raises
    the bound most. The bound is the exact shortest open path (in visibility-graph distances,
    a lower bound of robot travel) from the start through one node of every chosen group.
    """
    DL = np.ascontiguousarray(visibility_graph_distances(sim, model))
    DLs = np.minimum(DL, DL.T)
    n = model.gt.n
    seeable = np.bitwise_or.reduce(model.vis, axis=0)
    allowance = model.thr - (model.R - popcount(seeable))
    if allowance < 0:
        return {"lower_bound": float("inf"), "groups": 0, "group_nodes": []}
    groups = _must_visit_groups(model, DL, DLs, start, seeable, allowance, radii)
    # Pure farthest-first selection, and DP-guided selection; both are valid bounds.
    lb, chosen = max(_select_groups(DL, DLs, start, groups, n, max_groups, 1),
                     _select_groups(DL, DLs, start, groups, n, max_groups, candidates_per_step),
                     key=lambda r: r[0])
    return {"lower_bound": lb, "groups": len(chosen), "group_nodes": [groups[g][1].tolist() for g in chosen]}
