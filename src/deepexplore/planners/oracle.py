"""The oracle: a planner that knows the ground truth (a physical-limit baseline and a teacher).

See ``OraclePlanner`` for the method and its measured optimality gap, ``tour_lower_bound`` for
the lower bound that gap is measured against.
"""

from __future__ import annotations

import time

import numba as nb
import numpy as np
from scipy.sparse.csgraph import dijkstra

from deepexplore.planners.base import first_step_towards
from deepexplore.planners.nearest import NearestFrontierPlanner
from deepexplore.sensing.belief import FREE, UNKNOWN, new_belief
from deepexplore.sensing.lidar import scan, scan_bounds
from deepexplore.sim.explorer import Explorer

# Open-path TSPs up to this many viewpoints are solved exactly (Held-Karp), larger ones by
# OR-Tools guided local search.
EXACT_TSP_MAX = 16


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
def new_bits(vis, rows, covered):
    """For each row index r: number of bits of vis[rows[r]] not in ``covered``."""
    out = np.zeros(rows.shape[0], dtype=np.int64)
    for r in range(rows.shape[0]):
        i = rows[r]
        c = np.uint64(0)
        for w in range(vis.shape[1]):
            c += _pc64(vis[i, w] & ~covered[w])
        out[r] = np.int64(c)
    return out


# ---------------------------------------------------------------------------- exact TSP
@nb.njit(cache=True, nogil=True)
def _held_karp_open(cost: np.ndarray) -> np.ndarray:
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


def _ortools_open_path(cost: np.ndarray, time_limit: float, solution_limit: int | None = None) -> np.ndarray:
    """Open path from node 0 through all nodes by OR-Tools routing (GLS), via a dummy end."""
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


def path_length(D: np.ndarray, start: int, order) -> float:
    route = [start] + list(order)
    return float(sum(D[a, b] for a, b in zip(route[:-1], route[1:])))


def solve_open_tsp(D: np.ndarray, start: int, nodes, time_limit: float = 0.5,
                   exact_max: int = EXACT_TSP_MAX) -> list[int]:
    """Order ``nodes`` into a short open path from ``start`` under costs ``D``.

    Exact (Held-Karp) up to ``exact_max`` nodes, else OR-Tools guided local search.
    """
    nodes = [int(v) for v in nodes if int(v) != start]
    nodes = list(dict.fromkeys(nodes))
    if len(nodes) <= 1:
        return nodes
    sub = np.array([start] + nodes)
    cost = D[np.ix_(sub, sub)]
    if len(nodes) <= exact_max:
        order = _held_karp_open(np.ascontiguousarray(cost))
    else:
        order = _ortools_open_path(cost, time_limit)
    return [int(sub[i]) for i in order]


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
        self.gt = sim.ground_truth_graph.graph
        gt = self.gt
        n = gt.n
        h, w = sim.map.shape
        self.reach_flat = np.flatnonzero(sim.reachable)
        self.R = len(self.reach_flat)
        self.cell_of_flat = np.full(h * w, -1, dtype=np.int64)
        self.cell_of_flat[self.reach_flat] = np.arange(self.R)
        belief = new_belief(sim.map.shape)
        row = np.zeros(self.R, dtype=bool)
        vis = np.zeros((n, (self.R + 63) // 64), dtype=np.uint64)
        for i in range(n):
            p = (int(gt.coords[i, 0]), int(gt.coords[i, 1]))
            scan(belief, sim.map.free, sim.reachable, p, cfg.sensor_range, cfg.num_rays,
                 cfg.max_wall_cells)
            x0, x1, y0, y1 = scan_bounds(p, cfg.sensor_range, sim.map.shape)
            win = belief[y0:y1 + 1, x0:x1 + 1]
            ys, xs = np.nonzero((win == FREE) & sim.reachable[y0:y1 + 1, x0:x1 + 1])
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


# ---------------------------------------------------------------------------- cover planning
def greedy_cover(model: CoverageModel, start: int, base: np.ndarray, cand: np.ndarray,
                 lam: float | None, tour: list[int] | None = None, path_aware: bool = True,
                 head: tuple[int, list[int]] | None = None) -> list[int]:
    """Greedy set cover until at most ``thr`` cells are unseen; returns a tour by insertion.

    Score: new cells / (cheapest insertion length + lam), or plain new cells if lam is None.
    Each pick is inserted where it lengthens the open path least. With ``path_aware`` the
    covered set is that of the whole route (the robot scans at every node it passes).
    ``tour`` (without the start) is the partial tour to extend.
    """
    D = model.D
    tour = list(tour or [])
    covered = model.route_cover(start, tour, base, path_aware, head)
    cand = np.asarray(cand, dtype=np.int64)
    while model.unseen(covered) > model.thr and len(cand):
        gain = new_bits(model.vis, cand, covered)
        if gain.max() <= 0:
            break
        T = np.array([start] + tour, dtype=np.int64)
        ins_end = D[T[-1], cand]
        if len(T) > 1:
            mid = D[T[:-1]][:, cand] + D[cand][:, T[1:]].T - D[T[:-1], T[1:]][:, None]
            pos_mid = np.argmin(mid, axis=0)
            ins_mid = mid[pos_mid, np.arange(len(cand))]
        else:
            pos_mid = np.zeros(len(cand), dtype=np.int64)
            ins_mid = np.full(len(cand), np.inf)
        ins = np.minimum(ins_end, ins_mid)
        if lam is None:
            score = gain.astype(float)
        else:
            with np.errstate(divide="ignore", invalid="ignore"):
                score = np.where(np.isfinite(ins), gain / np.maximum(ins + lam, 1e-3), 0.0)
        score[gain <= 0] = -1.0
        # If single nodes can finish the cover, take the cheapest of them.
        finish = (gain >= model.unseen(covered) - model.thr) & np.isfinite(ins)
        if finish.any():
            score = np.where(finish, -ins, -np.inf)
        best = int(np.argmax(score))
        v = int(cand[best])
        if ins_mid[best] < ins_end[best]:
            tour.insert(int(pos_mid[best]), v)
        else:
            tour.append(v)
        covered = model.route_cover(start, tour, base, path_aware, head)
    return tour


def prune_redundant(model: CoverageModel, start: int, base: np.ndarray, vps: list[int]) -> list[int]:
    """Drop viewpoints (least unique coverage first) while their scans alone still cover enough."""
    vps = list(vps)
    while vps:
        rows = model.vis[vps]
        best, best_unique = None, None
        for i in range(len(vps)):
            others = base | model.vis[start]
            if len(vps) > 1:
                others = others | np.bitwise_or.reduce(np.delete(rows, i, axis=0), axis=0)
            if model.unseen(others) <= model.thr:
                unique = int(popcount(rows[i] & ~others))
                if best is None or unique < best_unique:
                    best, best_unique = i, unique
        if best is None:
            break
        vps.pop(best)
    return vps


def prune_on_route(model: CoverageModel, start: int, base: np.ndarray, order: list[int],
                   path_aware: bool = True, head: tuple[int, list[int]] | None = None) -> list[int]:
    """Drop tour viewpoints whose cells the scans along the rest of the route still see.

    Largest detour saving first; the route is the ground-truth shortest paths between the
    remaining viewpoints in tour order, and the robot scans at every node on it.
    """
    D = model.D
    order = list(order)
    changed = True
    while changed and order:
        changed = False
        route = [start] + order
        saving = []
        for i in range(1, len(route)):
            a = route[i - 1]
            if i + 1 < len(route):
                b = route[i + 1]
                s = D[a, route[i]] + D[route[i], b] - D[a, b]
            else:
                s = D[a, route[i]]
            saving.append(s)
        for i in np.argsort(-np.array(saving), kind="stable"):
            trial = order[:i] + order[i + 1:]
            if model.route_unseen(start, trial, base, path_aware, head) <= model.thr:
                order = trial
                changed = True
                break
    return order


def make_feasible(model: CoverageModel, start: int, base: np.ndarray, order: list[int],
                  cand: np.ndarray, path_aware: bool = True, lam: float | None = 20.0) -> list[int]:
    """Repair (greedy insertion) a route that leaves too much unseen, then prune it."""
    if model.route_unseen(start, order, base, path_aware) > model.thr:
        order = greedy_cover(model, start, base, cand, lam, order, path_aware)
    return prune_on_route(model, start, base, order, path_aware)


def reorder(model: CoverageModel, start: int, base: np.ndarray, order: list[int], cand: np.ndarray,
            tsp_time: float, path_aware: bool = True) -> list[int]:
    """Re-solve the TSP over the route's viewpoints (repairing coverage); keep the shorter route.

    ``tsp_time=0`` (inside the local searches): only exact re-solves, i.e. routes of more than
    EXACT_TSP_MAX viewpoints keep their order there and are handed to OR-Tools at the end.
    """
    if tsp_time <= 0 and len(order) > EXACT_TSP_MAX:
        return list(order)
    new = solve_open_tsp(model.D, start, order, tsp_time)
    if new == list(order):
        return list(order)
    new = make_feasible(model, start, base, new, cand, path_aware)
    if (path_length(model.D, start, new) < path_length(model.D, start, order) - 1e-9
            and model.route_unseen(start, new, base, path_aware) <= model.thr):
        return new
    return list(order)


def insertion_costs(D: np.ndarray, start: int, order: list[int], cand: np.ndarray):
    """Cheapest insertion of every candidate into the open path: (added length, position)."""
    T = np.array([start] + list(order), dtype=np.int64)
    ins = D[T[-1], cand].copy()
    pos = np.full(len(cand), len(T) - 1, dtype=np.int64)
    if len(T) > 1:
        mid = D[T[:-1]][:, cand] + D[cand][:, T[1:]].T - D[T[:-1], T[1:]][:, None]
        pm = np.argmin(mid, axis=0)
        im = mid[pm, np.arange(len(cand))]
        better = im < ins
        ins[better] = im[better]
        pos[better] = pm[better]
    return ins, pos


def improve_swaps(model: CoverageModel, start: int, base: np.ndarray, order: list[int],
                  cand: np.ndarray, max_evals: int = 20000, deadline: float = np.inf) -> list[int]:
    """Exchange descent: remove one or two viewpoints, insert one node at its cheapest place.

    For every removal the candidates are tried in order of the resulting length, so the first
    one whose route still covers enough is that removal's best move; the best move over all
    removals is applied, then viewpoints are pruned and the tour re-ordered. Stops at a local
    optimum or after ``max_evals`` coverage checks (deterministic), or at the wall-clock
    ``deadline`` (a safety net for huge maps).
    """
    D = model.D
    order = list(order)
    cand = np.asarray(cand, dtype=np.int64)
    evals = 0
    while order and evals < max_evals and time.perf_counter() < deadline:
        length = path_length(D, start, order)
        drops = [(i,) for i in range(len(order))]
        drops += [(i, j) for i in range(len(order)) for j in range(i + 1, len(order))]
        best_len, best_trial = length - 1e-6, None
        for drop in drops:
            rest = [v for k, v in enumerate(order) if k not in drop]
            l0 = path_length(D, start, rest)
            if l0 >= best_len:
                continue
            ins, pos = insertion_costs(D, start, rest, cand)
            total = l0 + ins
            for k in np.argsort(total, kind="stable"):
                if total[k] >= best_len or evals >= max_evals:
                    break
                u = int(cand[k])
                if u in rest:
                    continue
                trial = rest[:pos[k]] + [u] + rest[pos[k]:]
                evals += 1
                if model.route_unseen(start, trial, base) <= model.thr:
                    best_len, best_trial = float(total[k]), trial
                    break
        if best_trial is None:
            break
        order = prune_on_route(model, start, base, best_trial)
        order = reorder(model, start, base, order, cand, 0.0)
    return order


def lns(model: CoverageModel, start: int, base: np.ndarray, order: list[int], cand: np.ndarray,
        iters: int, seed: int, lams, deadline: float = np.inf) -> list[int]:
    """Large-neighbourhood search: destroy 1-3 viewpoints, repair greedily, prune, re-order.

    Accepts equal-or-better routes and, with a threshold falling from 3 % to 0, slightly worse
    ones (threshold accepting); returns the best route seen. Seeded, so deterministic unless
    the wall-clock ``deadline`` (a safety net for huge maps) cuts it short.
    """
    D = model.D
    rng = np.random.default_rng(seed)
    best = cur = list(order)
    best_len = cur_len = path_length(D, start, cur)
    for it in range(iters):
        if not cur or time.perf_counter() > deadline:
            break
        k = int(rng.integers(1, min(3, len(cur)) + 1))
        if rng.random() < 0.5:
            drop = set(rng.choice(len(cur), size=k, replace=False).tolist())
        else:  # a consecutive stretch
            i0 = int(rng.integers(0, len(cur) - k + 1))
            drop = set(range(i0, i0 + k))
        partial = [v for i, v in enumerate(cur) if i not in drop]
        lam = lams[int(rng.integers(len(lams)))]
        trial = greedy_cover(model, start, base, cand, lam, partial)
        trial = prune_on_route(model, start, base, trial)
        trial = reorder(model, start, base, trial, cand, 0.0)
        if model.route_unseen(start, trial, base) > model.thr:
            continue
        length = path_length(D, start, trial)
        threshold = 0.03 * (1 - it / max(1, iters)) * cur_len
        if length <= cur_len + threshold:
            cur, cur_len = trial, length
            if length < best_len - 1e-9:
                best, best_len = list(trial), length
    return best


def plan_cover_tour(model: CoverageModel, start: int, base: np.ndarray, *,
                    lams=(None, 5.0, 20.0, 80.0), tsp_time: float = 0.5, swaps: bool = True,
                    lns_iters: int = 0, seed: int = 0, path_aware: bool = True,
                    budget_s: float = 8.0) -> dict:
    """Viewpoints and their order for an open tour from ``start`` that leaves <= thr unseen.

    Several greedy scores are tried (multi-start); each cover is pruned, ordered by the TSP and
    pruned again along its route; the shortest is then improved by swap descent and LNS.
    With ``path_aware=False`` only the viewpoints' own scans count (the reference's model).
    """
    D = model.D
    t0 = time.perf_counter()
    reach = np.isfinite(D[start]) & np.isfinite(D[:, start])
    cand = np.nonzero(reach)[0]
    unseen_bits = ~(base | model.vis[start]) & model.full
    cand = cand[popcount(model.vis[cand] & unseen_bits) > 0]
    best = None
    for lam in lams:
        vps = greedy_cover(model, start, base, cand, lam, path_aware=path_aware)
        if path_aware:
            order = prune_on_route(model, start, base, vps)
            order = reorder(model, start, base, order, cand, tsp_time)
        else:
            order = solve_open_tsp(D, start, prune_redundant(model, start, base, vps), tsp_time)
        length = path_length(D, start, order)
        if best is None or length < best["length"] - 1e-9:
            best = {"order": order, "length": length, "lam": lam}
    best["greedy_length"] = best["length"]
    order = best["order"]
    if path_aware and order:
        if swaps:
            order = improve_swaps(model, start, base, order, cand)
        if lns_iters:
            order = lns(model, start, base, order, cand, lns_iters, seed, lams, t0 + budget_s)
            if swaps:
                order = improve_swaps(model, start, base, order, cand, deadline=t0 + budget_s)
        order = reorder(model, start, base, order, cand, tsp_time)
    if path_length(D, start, order) < best["length"]:
        best["order"], best["length"] = order, path_length(D, start, order)
    best["unseen"] = model.route_unseen(start, best["order"], base, path_aware)
    best["time_s"] = time.perf_counter() - t0
    return best


# ---------------------------------------------------------------------------- lower bound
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
    from scipy.sparse import csr_matrix

    from deepexplore.sensing.belief import ground_truth_belief
    from deepexplore.sensing.raycast import segments_clear

    gt = model.gt
    n = gt.n
    c = gt.coords[:n].astype(np.int64)
    ii, jj = np.nonzero(~np.eye(n, dtype=bool))
    ok = segments_clear(ground_truth_belief(sim.reachable), c[ii], c[jj])
    ii, jj = ii[ok], jj[ok]
    w = np.hypot(*(c[ii] - c[jj]).T.astype(float))
    return dijkstra(csr_matrix((w, (ii, jj)), shape=(n, n)), directed=True)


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

    def bound(chosen):
        nodes = np.concatenate([groups[g][1] for g in chosen]).astype(np.int64)
        gid = np.concatenate([np.full(len(groups[g][1]), k) for k, g in enumerate(chosen)])
        return float(_group_path_lb(DL, int(start), nodes, gid.astype(np.int64), len(chosen)))

    def select(pool_size: int) -> tuple[float, list[int]]:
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
            scored = [(bound(chosen + [gi]), -k, gi) for k, (_, gi) in enumerate(spread[:pool_size])]
            value, _, best = max(scored)
            chosen.append(best)
            used |= groups[best][2]
            lb = max(lb, value)
        return lb, chosen

    # Pure farthest-first selection, and DP-guided selection; both are valid bounds.
    lb, chosen = max(select(1), select(candidates_per_step), key=lambda r: r[0])
    return {"lower_bound": lb, "groups": len(chosen), "group_nodes": [groups[g][1].tolist() for g in chosen]}


# ---------------------------------------------------------------------------- the planner
class OraclePlanner:
    """Full-knowledge planner: a near-shortest tour that observes all remaining free space.

    It reads the ground truth (map, reachable cells, ground-truth graph), so it is not an
    exploration policy but a measure of the physical limit and a teacher for imitation.

    Plan (``reset``; again whenever the tour runs out before the map is done):

    - Candidate viewpoints are the ground-truth graph's nodes (the robot can only ever stand,
      and scan, on those). ``CoverageModel`` scans from each with the simulator's own lidar
      kernel and keeps the reachable free cells it sees as a bitset, so predicted and real
      scans agree cell for cell; travel costs are ground-truth-graph shortest paths (directed,
      like the graph the robot moves on).
    - Cover: greedy set cover, counting what is already seen, until at most
      ``done_unknown_cells`` reachable cells stay unseen. Four scores are tried (plain new
      cells, and new cells / (cheapest insertion length + lam) for lam = 5, 20, 80), a pick
      that finishes the cover on its own is taken at least cost, and the robot's scans at
      every node *along* the route count (it scans on arrival at each node).
    - Prune viewpoints the route no longer needs (largest detour first), order them by an
      open-path TSP from the robot (exact Held-Karp up to EXACT_TSP_MAX = 16 viewpoints, else
      OR-Tools routing with guided local search for ``tsp_time`` s via a dummy end node).
    - Improve: exchange descent (replace one or two viewpoints by one node) and a seeded
      large-neighbourhood search (``lns_iters`` destroy-1..3 / greedy-repair / prune /
      re-order steps, threshold accepting); ``budget_s`` caps it for huge maps.

    Execution (``plan``): the robot moves on the informative graph, i.e. through known space
    only. Each decision first drops tour viewpoints that the rest of the route (from the real
    belief) no longer needs -- and repairs the tour by greedy insertion if the real scans fell
    short -- then heads for the first remaining viewpoint: along the planned ground-truth leg
    while its next node is a collision-free informative neighbour, else to the neighbour j
    minimising |cur->j| + d_GT(j, target) among those strictly closer to the target, else
    along the informative shortest path to the target (or to the known node that is closest
    to it), kept until reached. d_GT strictly decreases between such decisions, so the robot
    cannot loop; a target that still cannot be approached is dropped, and only if nothing
    plannable is left does it fall back to nearest-frontier steps. If another controller
    moves the robot (DAgger's learner), the rest of the tour is re-ordered from there.
    Deterministic: same map, same settings -> same tour (unless ``budget_s`` or, beyond 16
    viewpoints, the OR-Tools time limit cuts a search short).

    How far from optimal: every executed tour is feasible, so it is an UPPER bound of the
    shortest exploration for this robot; nothing here is exact. Greedy set cover alone is
    only ln(n)-approximate (for the number of viewpoints, not for tour length), the LNS is a
    heuristic, and the TSP is exact only up to 16 viewpoints (all plans on the training maps
    are). ``tour_lower_bound`` gives a valid LOWER bound (robot must visit, for each of a few
    disjoint node groups, some node of it, or too many cells stay unseen; exact DP over the
    groups with visibility-graph distances). Measured on dungeon-train 1..100 (paper start
    rule, default settings): oracle 931.7 +- 250.6 px, lower bound 824.6 +- 226.7 px, so the
    oracle is at most 13.0 % above the optimum on average (per map: median 11 %, max 47 %;
    the loose cases are the bound's fault as much as the tour's). Reference full-knowledge
    lattice tours (scans at viewpoints only, moves on the ground-truth graph): greedy 1075.0,
    improved 936.7 px; nearest frontier here: 1385.4 px. Executed tours match the plan to
    0.2 px on average: moving through known space only costs next to nothing on these maps.
    Local search pays a little: greedy+prune+TSP 945.4, + exchange descent 942.4, + LNS(100)
    931.7 px; LNS(300) / LNS(1000) improve the plan by a further 0.4 / 0.5 px only. Time:
    about 0.9 s per map to plan (max 2.8 s), 1 s per episode, on a shared 2-core machine.
    """

    name = "oracle"

    def __init__(self, tsp_time: float = 0.5, swaps: bool = True, lns_iters: int = 100,
                 path_aware: bool = True, lams=(None, 5.0, 20.0, 80.0), seed: int = 0,
                 directed: bool = True, budget_s: float = 8.0) -> None:
        self.directed = directed
        self.budget_s = budget_s
        self.tsp_time = tsp_time
        self.swaps = swaps
        self.lns_iters = lns_iters
        self.path_aware = path_aware
        self.lams = tuple(lams)
        self.seed = seed

    # ------------------------------------------------------------ episode
    def reset(self, sim: Explorer) -> None:
        t0 = time.perf_counter()
        self.model = CoverageModel(sim, self.directed)
        self.stats: dict = {"model_s": time.perf_counter() - t0, "replans": 0, "repairs": 0,
                            "deviations": 0, "fallback_steps": 0, "frontier_steps": 0,
                            "abandoned": 0, "displaced": 0}
        start = self._gt_current(sim)
        plan = self._plan(start, self.model.seen_bits(sim.belief))
        self.stats.update(planned_length=plan["length"], greedy_length=plan["greedy_length"],
                          viewpoints=len(plan["order"]), plan_s=plan["time_s"])
        self.tour: list[int] = list(plan["order"])
        self._commit: tuple[int, int] | None = None  # (target gt node, waypoint key)
        self._nearest = NearestFrontierPlanner()
        self._target: int | None = None
        self._target_steps = 0
        self._path: list[int] = []  # committed leg to the target (ground-truth nodes)
        self._last: int | None = None  # key of the node chosen last time

    def _plan(self, start: int, base: np.ndarray) -> dict:
        return plan_cover_tour(self.model, start, base, lams=self.lams, tsp_time=self.tsp_time,
                               swaps=self.swaps, lns_iters=self.lns_iters, seed=self.seed,
                               path_aware=self.path_aware, budget_s=self.budget_s)

    def _gt_current(self, sim: Explorer) -> int:
        return self.model.gt_index(int(sim.graph.keys[sim.current]))

    def plan(self, sim: Explorer) -> int | None:
        if sim.done:
            return None
        m = self.model
        cur = self._gt_current(sim)
        seen = m.seen_bits(sim.belief)
        self.tour = [v for v in self.tour if v != cur]
        if self._last is not None and self._last != int(sim.graph.keys[sim.current]):
            # Someone else moved the robot (e.g. the learner in DAgger): re-order the rest of
            # the tour from here (exact TSP, coverage checked) and forget the committed leg.
            self.stats["displaced"] += 1
            self._target, self._commit, self._path = None, None, []
            if self.tour:
                cand = np.nonzero(np.isfinite(m.D[cur]))[0]
                self.tour = reorder(m, cur, seen, self.tour, cand, 0.0)
        self._last = None
        if self._path and self._path[0] == cur:
            self._path.pop(0)
        elif self._path:
            self._path = []  # deviated from the committed leg
        self._prune_online(cur, seen)
        if not self.tour:
            self.stats["replans"] += 1
            plan = self._plan(cur, seen)
            self.tour = [v for v in plan["order"] if v != cur]
        while self.tour:
            target = self.tour[0]
            if target != self._target:
                self._target, self._target_steps, self._commit, self._path = target, 0, None, []
            self._target_steps += 1
            if self._target_steps <= 4 * m.gt.n:
                step = None
                if self._commit is None:
                    if not self._path:
                        self._path = m.path_nodes(cur, target)[1:]
                    step = self._follow_path(sim)
                    if step is None:
                        self._path = []
                if step is None:
                    step = self._step_towards(sim, cur, target)
                if step is not None:
                    self._last = int(sim.graph.keys[step])
                    return step
            self.tour.pop(0)  # cannot make progress towards it: give it up
            self._target = None
            self.stats["abandoned"] += 1
        # Nothing plannable is left although not done: explore like nearest-frontier.
        self.stats["frontier_steps"] += 1
        return self._nearest.plan(sim)

    def _head(self) -> tuple[int, list[int]] | None:
        return (self._target, list(self._path)) if self._path and self._target is not None else None

    def _follow_path(self, sim: Explorer) -> int | None:
        """The next node of the committed leg, if it is a collision-free informative neighbour."""
        if not self._path:
            return None
        g = sim.graph
        j = int(g.index_of_key[self.model.gt.keys[self._path[0]]])
        if j >= 0 and j != sim.current and g.is_neighbour(sim.current, j):
            return j
        self.stats["deviations"] += 1
        return None

    def _prune_online(self, cur: int, seen: np.ndarray) -> None:
        """Drop viewpoints the route no longer needs; extend the tour if it falls short."""
        m = self.model
        if not self.tour:
            return
        head = self._head()
        if m.route_unseen(cur, self.tour, seen, head=head) > m.thr:
            # The real scans differed from the plan: repair by greedy insertion.
            reach = np.isfinite(m.D[cur])
            self.tour = greedy_cover(m, cur, seen, np.nonzero(reach)[0], 20.0, self.tour, head=head)
            self.stats["repairs"] += 1
        self.tour = prune_on_route(m, cur, seen, self.tour, head=head)

    def _step_towards(self, sim: Explorer, cur: int, target: int) -> int | None:
        """Next informative neighbour towards ground-truth node ``target``, None if stuck.

        Main rule: the neighbour j minimising |cur->j| + d_GT(j, target) among those strictly
        closer (in d_GT) to the target. Fallback: the informative shortest path to the target,
        or to the known node with the best informative + ground-truth distance that is strictly
        closer to the target; that waypoint is kept until reached, so d_GT strictly decreases
        from one decision (or waypoint) to the next and the robot cannot loop.
        """
        m = self.model
        g = sim.graph
        D = m.D
        here = D[cur, target]
        if self._commit is not None:
            p = int(g.index_of_key[self._commit[1]])
            if self._commit[0] == target and p >= 0 and p != sim.current:
                dist, pred = g.shortest_paths(sim.current)
                if np.isfinite(dist[p]):
                    self.stats["fallback_steps"] += 1
                    return first_step_towards(pred, sim.current, p)
            self._commit = None
        nbrs = sim.neighbour_nodes()
        nbrs = nbrs[nbrs != sim.current]
        if len(nbrs):
            gj = m.gt.index_of_key[g.keys[nbrs]]
            d = D[gj, target]
            edge = np.hypot(*(g.coords[nbrs] - g.coords[sim.current]).T.astype(float))
            ok = d < here - 1e-9
            if ok.any():
                cost = np.where(ok, edge + d, np.inf)
                return int(nbrs[int(np.argmin(cost))])
        self.stats["fallback_steps"] += 1
        dist, pred = g.shortest_paths(sim.current)
        ti = int(g.index_of_key[m.gt.keys[target]])
        if ti >= 0 and ti != sim.current and np.isfinite(dist[ti]):
            self._commit = (target, int(g.keys[ti]))
            return first_step_towards(pred, sim.current, ti)
        known = np.nonzero(np.isfinite(dist))[0]
        known = known[known != sim.current]
        if len(known) == 0:
            return None
        dg = D[m.gt.index_of_key[g.keys[known]], target]
        better = dg < here - 1e-9
        if not better.any():
            return None
        val = np.where(better, dist[known] + dg, np.inf)
        p = int(known[int(np.argmin(val))])
        self._commit = (target, int(g.keys[p]))
        return first_step_towards(pred, sim.current, p)
