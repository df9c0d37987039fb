"""Cover-tour search: a short open tour whose scans leave at most ``thr`` reachable cells unseen.

This is the oracle's optimisation problem -- a set cover (which viewpoints) coupled to a
TSP (in which order) -- solved heuristically on a ``CoverageModel``:

- ``greedy_cover`` builds a cover by cheapest insertion, multi-started over several scores
  because no single gain/cost trade-off wins on every map;
- ``prune_on_route`` / ``prune_redundant`` drop viewpoints the route no longer needs, and
  ``reorder`` re-solves the TSP (``tsp``) and keeps the result only if it is shorter and
  still covers enough;
- ``improve_swaps`` (exchange descent) and ``lns`` (large-neighbourhood search) improve the
  best cover; ``plan_cover_tour`` chains all of it.

Every step is deterministic (seeded) except where the wall-clock ``budget_s`` deadline (a
safety net for huge maps) or, beyond ``EXACT_TSP_MAX`` viewpoints, the OR-Tools time limit
cuts a search short.
"""

from __future__ import annotations

import time

import numpy as np

from deepexplore.planners.coverage_model import CoverageModel, new_bits, popcount
from deepexplore.planners.tsp import EXACT_TSP_MAX, path_length, solve_open_tsp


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
