"""Open-path TSP solvers: order a set of nodes into a short path from a fixed start.

Both planners that plan tours need the same problem solved -- visit every node once,
starting at node 0, ending anywhere -- under costs that may be asymmetric (the graph is
directed) or infinite (unreachable pairs). The solvers here, and when each is used:

- ``held_karp_open``: exact dynamic programme over subsets, O(2^m m^2) time, O(2^m m)
  memory. Used whenever the set is small (``EXACT_TSP_MAX`` for the oracle, the hierarchical
  planner's ``exact_max``), because then an optimal order is cheap to compute and
  deterministic; the exponential table rules it out much beyond 16 nodes.
- ``ortools_open_path``: OR-Tools routing with guided local search under a wall-clock
  limit, the open path modelled by a free dummy end node. The oracle's solver beyond
  ``EXACT_TSP_MAX``: it gets close to optimal on large sets, where a planner that measures
  the physical limit needs the tour to be as short as possible; the price is that a time
  limit can make the result depend on machine load.
- ``two_opt_open``: nearest neighbour followed by 2-opt, deterministic and cheap. The
  hierarchical planner's solver beyond ``exact_max``: it re-solves its global tour at every
  decision, so it needs a fast answer that never depends on a clock.

``solve_open_tsp`` (node ids into an all-pairs matrix, exact or OR-Tools) and ``open_tour``
(a prepared cost matrix, exact or 2-opt, optionally with a fixed end) are the two entry
points; ``path_length`` measures an order.
"""

from __future__ import annotations

from collections.abc import Sequence

import numba as nb
import numpy as np

# Open-path TSPs up to this many nodes are solved exactly by ``solve_open_tsp``; beyond it the
# Held-Karp table (2^m x m) grows too large to be worth it.
EXACT_TSP_MAX = 16


@nb.njit(cache=True, nogil=True)
def held_karp_open(cost: np.ndarray) -> np.ndarray:
    """Shortest open path from node 0 through all other nodes of ``cost`` (asymmetric OK).

    Returns the visiting order of nodes 1..m-1 (node 0, the start, excluded).
    """
    m = cost.shape[0] - 1
    full = 1 << m
    dp = np.full((full, m), np.inf)
    parent = np.full((full, m), -1, dtype=np.int64)
    for j in range(m):
        dp[1 << j, j] = cost[0, j + 1]
    for s in range(1, full):
        for j in range(m):
            v = dp[s, j]
            if v == np.inf or not (s >> j) & 1:
                continue
            for k in range(m):
                if (s >> k) & 1:
                    continue
                t = s | (1 << k)
                c = v + cost[j + 1, k + 1]
                if c < dp[t, k]:
                    dp[t, k] = c
                    parent[t, k] = j
    s = full - 1
    j = 0
    for k in range(1, m):
        if dp[s, k] < dp[s, j]:
            j = k
    order = np.empty(m, dtype=np.int64)
    for pos in range(m - 1, -1, -1):
        order[pos] = j + 1
        pj = parent[s, j]
        s = s & ~(1 << j)
        j = pj
    return order


def ortools_open_path(cost: np.ndarray, time_limit: float, solution_limit: int | None = None) -> np.ndarray:
    """Open path from node 0 through all nodes by OR-Tools routing (GLS), via a dummy end.

    The routing solver wants a closed route with integer costs: a dummy end node with free
    arcs into and out of it turns the route into an open path, costs are rounded to
    hundredths of a cell, and infinite (unreachable) arcs become a large finite cost so the
    solver can still return an order. ``solution_limit`` additionally caps the number of
    solutions the search may find, for a result that does not depend on the clock.
    """
    from ortools.constraint_solver import pywrapcp, routing_enums_pb2

    n = cost.shape[0]
    big = np.where(np.isfinite(cost), cost, 1e7)
    icost = np.zeros((n + 1, n + 1), dtype=np.int64)
    icost[:n, :n] = np.round(big * 100).astype(np.int64)  # centi-cells
    icost[:, n] = 0  # into the dummy end: free
    icost[n, :] = 0
    matrix = icost.tolist()
    manager = pywrapcp.RoutingIndexManager(n + 1, 1, [0], [n])
    routing = pywrapcp.RoutingModel(manager)

    def arc(i, j):
        return matrix[manager.IndexToNode(i)][manager.IndexToNode(j)]

    routing.SetArcCostEvaluatorOfAllVehicles(routing.RegisterTransitCallback(arc))
    params = pywrapcp.DefaultRoutingSearchParameters()
    params.first_solution_strategy = routing_enums_pb2.FirstSolutionStrategy.PATH_CHEAPEST_ARC
    params.local_search_metaheuristic = routing_enums_pb2.LocalSearchMetaheuristic.GUIDED_LOCAL_SEARCH
    params.time_limit.FromMilliseconds(max(1, int(time_limit * 1000)))
    if solution_limit is not None:
        params.solution_limit = int(solution_limit)
    sol = routing.SolveWithParameters(params)
    if sol is None:
        return np.arange(1, n)
    order = []
    idx = sol.Value(routing.NextVar(routing.Start(0)))
    while not routing.IsEnd(idx):
        order.append(manager.IndexToNode(idx))
        idx = sol.Value(routing.NextVar(idx))
    return np.array(order, dtype=np.int64)


def two_opt_open(cost: np.ndarray, max_rounds: int = 50) -> list[int]:
    """Open path from node 0 through all nodes: nearest neighbour, then 2-opt (deterministic)."""
    n = cost.shape[0]
    c = np.where(np.isfinite(cost), cost, 1e9)
    left = list(range(1, n))
    route = [0]
    while left:
        last = route[-1]
        k = min(left, key=lambda v: (c[last, v], v))
        route.append(k)
        left.remove(k)
    r = np.array(route)
    for _ in range(max_rounds):
        improved = False
        for i in range(1, n - 1):
            for j in range(i + 1, n):
                a, b = r[i - 1], r[i]
                d = r[j]
                e = r[j + 1] if j + 1 < n else None
                # Reverse r[i..j]; costs may be asymmetric, so compare the full segment.
                seg = r[i:j + 1]
                old = c[a, b] + (c[d, e] if e is not None else 0.0) + c[seg[:-1], seg[1:]].sum()
                rev = seg[::-1]
                new = c[a, rev[0]] + (c[rev[-1], e] if e is not None else 0.0) + c[rev[:-1], rev[1:]].sum()
                if new < old - 1e-9:
                    r[i:j + 1] = rev
                    improved = True
        if not improved:
            break
    return [int(v) for v in r[1:]]


def path_length(D: np.ndarray, start: int, order: Sequence[int]) -> float:
    """Length under ``D`` of the open path ``start`` -> ``order[0]`` -> ``order[1]`` ..."""
    route = [start] + list(order)
    return float(sum(D[a, b] for a, b in zip(route[:-1], route[1:], strict=True)))


def solve_open_tsp(D: np.ndarray, start: int, nodes, time_limit: float = 0.5,
                   exact_max: int = EXACT_TSP_MAX) -> list[int]:
    """Order ``nodes`` into a short open path from ``start`` under all-pairs costs ``D``.

    Exact (Held-Karp) up to ``exact_max`` nodes, else OR-Tools guided local search limited
    to ``time_limit`` seconds. ``start`` and repeated nodes are dropped from ``nodes``; the
    result is node ids of ``D`` in visiting order, the start excluded.
    """
    nodes = [int(v) for v in nodes if int(v) != start]
    nodes = list(dict.fromkeys(nodes))
    if len(nodes) <= 1:
        return nodes
    sub = np.array([start] + nodes)
    cost = D[np.ix_(sub, sub)]
    if len(nodes) <= exact_max:
        order = held_karp_open(np.ascontiguousarray(cost))
    else:
        order = ortools_open_path(cost, time_limit)
    return [int(sub[i]) for i in order]


def open_tour(cost: np.ndarray, exact_max: int, end_fixed: bool = False) -> list[int]:
    """Order nodes 1..m-1 of ``cost`` into a short open path from node 0.

    Exact (Held-Karp) up to ``exact_max`` nodes, else nearest neighbour + 2-opt; both are
    deterministic. ``end_fixed``: the last node (m-1) must come last (the path ends there).
    """
    m = cost.shape[0]
    if m <= 1:
        return []
    if m == 2:
        return [1]
    cost = np.where(np.isfinite(cost), cost, 1e9)
    if end_fixed:
        cost = cost.copy()
        cost[m - 1, :] = 1e12  # leaving the end is (practically) forbidden
        cost[m - 1, m - 1] = 0.0
    if m - 1 <= exact_max:
        return [int(v) for v in held_karp_open(np.ascontiguousarray(cost, dtype=np.float64))]
    order = two_opt_open(cost)
    if end_fixed and order[-1] != m - 1:
        order = [v for v in order if v != m - 1] + [m - 1]
    return order
