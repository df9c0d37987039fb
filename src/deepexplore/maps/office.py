"""Seeded office floors on a metric grid: ``office:SEED[:knobs]``.

A stand-in for the paper's §V-B Gazebo office (130 m x 100 m with cluttered obstacles) on the
0.4 m grid of the ``large`` profile. Sizes and knobs are in metres and converted with
``resolution``; the map is in cells like every GridMap. Deterministic per (seed, knobs), numpy
and scipy only; the free space is one area containing the start (:mod:`deepexplore.maps.metric`).

Knobs: ``office:3:clutter=0.2,loop_prob=1`` (how knobs are written and checked:
:mod:`deepexplore.maps.knobs`).
"""

from __future__ import annotations

import math

import numpy as np
from scipy import ndimage

from deepexplore.maps.gridmap import GridMap, MapError
from deepexplore.maps.knobs import (
    bounded_int,
    fraction_range,
    int_range,
    metre_range,
    metric_grid,
    non_negative,
    probability,
)
from deepexplore.maps.metric import keep_component, stable_lattice

# Bound on the knob whose cost grows without limit: an office layout takes ~0.3 s per try.
MAX_OFFICE_TRIES = 100

Rect = tuple[int, int, int, int]  # inclusive (x0, x1, y0, y1) in cells


def _cells(metres: float, res: float, lo: int = 1) -> int:
    """Metres to whole cells, halves rounded down (3 m at 0.4 m = 7.5 -> 7)."""
    return max(lo, int(math.floor(metres / res + 0.5 - 1e-6)))



def _place_bands(rng: np.random.Generator, length: int, widths: list[int], min_band: int,
                 axis: str) -> tuple[list[tuple[int, int]], list[tuple[int, int]]]:
    """Corridors across one axis: (bands, corridors) as inclusive cell ranges.

    The interior is cells 1 .. length-2 (0 and length-1 are the outer wall). Bands of room
    space alternate with corridors, separated by 1-cell walls:
    band 0, wall, corridor 0, wall, band 1, ..., corridor n-1, wall, band n.
    """
    n = len(widths)
    room = (length - 2) - sum(widths) - 2 * n
    if room < (n + 1) * min_band:
        raise MapError(
            f"generator: {n} corridors across {axis} leave no room for rooms of {min_band} cells; "
            f"use fewer corridors (corridors_{axis}), smaller room_size or a larger map"
        )
    weights = 1.0 + rng.uniform(-0.4, 0.4, n + 1)
    spare = room - (n + 1) * min_band
    sizes = min_band + np.floor(spare * weights / weights.sum()).astype(int)
    sizes[int(rng.integers(n + 1))] += room - int(sizes.sum())
    bands, corridors = [], []
    pos = 1
    for k in range(n + 1):
        bands.append((pos, pos + int(sizes[k]) - 1))
        pos += int(sizes[k])
        if k < n:
            corridors.append((pos + 1, pos + widths[k]))
            pos += widths[k] + 2
    return bands, corridors


def _lattice_pairs(lo: int, hi: int, spacing: float) -> list[tuple[int, int]]:
    """(floor, ceil) of the lattice coordinates s/2 + i*s inside [lo, hi].

    A door holding both cells holds the node lattice's line whichever way
    :func:`deepexplore.graph.lattice.lattice_axes` rounds.
    """
    if spacing <= 0:
        return []
    i0 = max(0, int(math.floor((lo - spacing / 2) / spacing)))
    out = []
    t = spacing / 2 + i0 * spacing
    while t <= hi + 1:
        f, c = int(math.floor(t)), int(math.ceil(t))
        if lo <= f and c <= hi:
            out.append((f, c))
        t += spacing
    return out


def _office_start(rng: np.random.Generator, o: "_Office", lattice: float) -> tuple[int, int]:
    """A corridor crossing; on a node of the door lattice when there is one.

    A start on the lattice is a lattice node of the dense graph, not an extra node between
    lattice nodes (which, with k = 5, would take a neighbour slot from the nodes around it).
    """
    if lattice > 0:
        okx, oky = stable_lattice(o.w, lattice), stable_lattice(o.h, lattice)
        cands = [(x, y) for x0, x1, y0, y1 in o.crossings
                 for x in range(x0 + 1, x1) if okx[x] for y in range(y0 + 1, y1) if oky[y]]
        lattice_cells = oky[:, None] & okx[None, :]
        if not cands:  # a corridor cell not next to a wall, else any corridor cell
            inner = ndimage.binary_erosion(o.corridor, structure=np.ones((3, 3), dtype=bool))
            cands = [(int(x), int(y)) for y, x in np.argwhere(inner & lattice_cells)]
        if not cands:
            cands = [(int(x), int(y)) for y, x in np.argwhere(o.corridor & lattice_cells)]
        if cands:
            return cands[int(rng.integers(len(cands)))]
    x0, x1, y0, y1 = o.crossings[int(rng.integers(len(o.crossings)))]
    return (x0 + x1) // 2, (y0 + y1) // 2


class _Office:
    """One office layout attempt; ``build`` fills ``free`` and the bookkeeping lists."""

    def __init__(self, rng, w, h, res, cw, n_x, n_y, loop_prob, stub_prob, room_cells, door_cells,
                 open_cells, extra_door_prob, open_plan_prob, core_prob, cutout_prob, store_prob, clutter,
                 lattice):
        self.rng, self.w, self.h, self.res = rng, w, h, res
        self.cw, self.n_x, self.n_y = cw, n_x, n_y
        self.loop_prob, self.stub_prob = loop_prob, stub_prob
        self.min_room, self.max_room = room_cells
        self.door_cells, self.open_cells = door_cells, open_cells
        self.extra_door_prob, self.open_plan_prob = extra_door_prob, open_plan_prob
        self.core_prob, self.cutout_prob, self.clutter = core_prob, cutout_prob, clutter
        self.store_prob = store_prob
        self.stores = 0
        self.lattice = lattice
        self.free = np.zeros((h, w), dtype=bool)
        self.corridor = np.zeros((h, w), dtype=bool)
        self.conn = np.zeros((h, w), dtype=bool)
        self.keepout = np.zeros((h, w), dtype=bool)
        self.rooms: list[Rect] = []
        self.room_kind: list[str] = []
        self.doors: list[Rect] = []
        self.sealed = 0
        self.furniture = 0
        self.cores = 0
        self.crossings: list[Rect] = []

    # ---------------------------------------------------------------- corridors and blocks
    def build(self) -> None:
        rng = self.rng
        lo_w, hi_w = self.cw
        wx = [int(rng.integers(lo_w, hi_w + 1)) for _ in range(self.n_x)]
        wy = [int(rng.integers(lo_w, hi_w + 1)) for _ in range(self.n_y)]
        xb, cx = _place_bands(rng, self.w, wx, self.min_room, "x")
        yb, cy = _place_bands(rng, self.h, wy, self.min_room, "y")
        inner, stubs = self._segments()
        kept = self._keep_segments(inner, stubs)
        self._carve_corridors(kept, xb, yb, cx, cy)
        blocks, strips = self._absorb_removed(inner, stubs, kept, xb, yb, cx, cy)
        self._fill_blocks(blocks, strips)

        self.free |= self.corridor
        for x0, x1, y0, y1 in self.rooms:
            self.free[y0:y1 + 1, x0:x1 + 1] = True
        self.conn |= self.corridor
        self._connect()
        self._furnish()

    def _segments(self) -> tuple[list, list]:
        """Corridor segments of the grid: (inner, stubs).

        ("v", i, j) = vertical corridor i across y-band j; ("h", i, j) = horizontal corridor j
        across x-band i. Inner ones join two intersections; the outer ones (band 0 or the last
        band) are stubs running to the outer wall.
        """
        nx, ny = self.n_x, self.n_y
        inner, stubs = [], []
        for i in range(nx):
            for j in range(ny + 1):
                (inner if 0 < j < ny else stubs).append(("v", i, j))
        for j in range(ny):
            for i in range(nx + 1):
                (inner if 0 < i < nx else stubs).append(("h", i, j))
        return inner, stubs

    def _keep_segments(self, inner: list, stubs: list) -> set:
        """The segments that become corridors: a random spanning tree, loops and stubs."""
        rng = self.rng
        ny = self.n_y
        parent = list(range(self.n_x * ny))

        def find(a: int) -> int:
            while parent[a] != a:
                parent[a] = parent[parent[a]]
                a = parent[a]
            return a

        def ends(seg) -> tuple[int, int]:
            kind, i, j = seg
            return (i * ny + j - 1, i * ny + j) if kind == "v" else ((i - 1) * ny + j, i * ny + j)

        kept = set()
        order = rng.permutation(len(inner))
        extra = []
        for k in order:  # random spanning tree over the intersections (Kruskal)
            a, b = (find(v) for v in ends(inner[k]))
            if a != b:
                parent[a] = b
                kept.add(inner[k])
            else:
                extra.append(inner[k])
        for seg in extra:  # loops: a ring or a grid rather than a tree
            if rng.random() < self.loop_prob:
                kept.add(seg)
        for seg in stubs:  # dead ends towards the outer wall
            if rng.random() < self.stub_prob:
                kept.add(seg)
        return kept

    def _carve_corridors(self, kept: set, xb, yb, cx, cy) -> None:
        """Mark the intersections and the kept segments as corridor."""
        H = self.h
        for i in range(self.n_x):
            for j in range(self.n_y):
                self.corridor[cy[j][0]:cy[j][1] + 1, cx[i][0]:cx[i][1] + 1] = True
                self.crossings.append((cx[i][0], cx[i][1], cy[j][0], cy[j][1]))
        for kind, i, j in kept:
            if kind == "v":
                y0, y1 = max(1, yb[j][0] - 1), min(H - 2, yb[j][1] + 1)
                self.corridor[y0:y1 + 1, cx[i][0]:cx[i][1] + 1] = True
            else:
                x0, x1 = max(1, xb[i][0] - 1), min(self.w - 2, xb[i][1] + 1)
                self.corridor[cy[j][0]:cy[j][1] + 1, x0:x1 + 1] = True

    def _absorb_removed(self, inner: list, stubs: list, kept: set, xb, yb, cx, cy) -> tuple[dict, list[Rect]]:
        """Blocks of room space between the corridors, and the strips no block absorbed.

        A removed segment is absorbed by one of the two blocks beside it (a block grows along
        one axis only, so it stays a rectangle) or, if neither can, becomes a narrow room of
        its own.
        """
        rng = self.rng
        nx, ny = self.n_x, self.n_y
        blocks = {(i, j): [xb[i][0], xb[i][1], yb[j][0], yb[j][1]]
                  for i in range(nx + 1) for j in range(ny + 1)}
        axis = {key: None for key in blocks}
        strips: list[Rect] = []
        removed = [s for s in inner + stubs if s not in kept]
        for k in rng.permutation(len(removed)):
            kind, i, j = removed[k]
            if kind == "v":
                sides = [((i, j), "x", 1, cx[i][1]), ((i + 1, j), "x", 0, cx[i][0])]
            else:
                sides = [((i, j), "y", 3, cy[j][1]), ((i, j + 1), "y", 2, cy[j][0])]
            ok = [s for s in sides if axis[s[0]] in (None, s[1])]
            if ok:
                key, ax, slot, value = ok[int(rng.integers(len(ok)))]
                blocks[key][slot] = value
                axis[key] = ax
            elif kind == "v":
                strips.append((cx[i][0], cx[i][1], yb[j][0], yb[j][1]))
            else:
                strips.append((xb[i][0], xb[i][1], cy[j][0], cy[j][1]))
        return blocks, strips

    def _fill_blocks(self, blocks: dict, strips: list[Rect]) -> None:
        """Each block becomes a solid core / cut-out, an open-plan area or BSP rooms; strips are split."""
        rng = self.rng
        nx, ny = self.n_x, self.n_y
        corners = {(0, 0), (nx, 0), (0, ny), (nx, ny)}
        for key in sorted(blocks):
            x0, x1, y0, y1 = blocks[key]
            # Corner blocks may be outside the building (an L/U-shaped footprint), others
            # may be service cores (lifts, stairs, shafts): both stay solid.
            p = self.cutout_prob if key in corners else self.core_prob
            if rng.random() < p:
                self.cores += 1
                continue
            if rng.random() < self.open_plan_prob:
                self._add_room((x0, x1, y0, y1), "open")
            else:
                self._split((x0, x1, y0, y1))
        for r in strips:
            self._split(r)

    def _add_room(self, r: Rect, kind: str) -> None:
        self.rooms.append(r)
        self.room_kind.append(kind)

    def _split(self, r: Rect) -> None:
        """BSP of a block into rooms separated by 1-cell walls."""
        x0, x1, y0, y1 = r
        w, h = x1 - x0 + 1, y1 - y0 + 1
        lo, hi = self.min_room, self.max_room
        can_x, can_y = w >= 2 * lo + 1, h >= 2 * lo + 1
        must = w > hi or h > hi
        if not (can_x or can_y) or (not must and self.rng.random() < 0.5):
            if self.rng.random() < self.store_prob:
                self.stores += 1  # a closed store / shaft / toilet block: solid
            else:
                self._add_room(r, "room")
            return
        along_x = can_x and (not can_y or w > h or (w == h and self.rng.random() < 0.5))
        if along_x:
            s = int(self.rng.integers(x0 + lo, x1 - lo + 1))  # wall column
            self._split((x0, s - 1, y0, y1))
            self._split((s + 1, x1, y0, y1))
        else:
            s = int(self.rng.integers(y0 + lo, y1 - lo + 1))
            self._split((x0, x1, y0, s - 1))
            self._split((x0, x1, s + 1, y1))

    # ---------------------------------------------------------------- doors
    def _door_options(self, r: Rect, width: int) -> list[tuple[float, str, int]]:
        """(weight, side, first cell) of every door of ``width`` from room r into connected space."""
        x0, x1, y0, y1 = r
        H, W = self.h, self.w
        out = []
        for side in "NSWE":
            if side in "NS":
                wall = y0 - 1 if side == "N" else y1 + 1
                beyond = wall - 1 if side == "N" else wall + 1
                if not (0 <= beyond < H):
                    continue
                lo, hi = x0 + 1, x1 - 1
                ok = self.conn[beyond, lo:hi + 1] & ~self.free[wall, lo:hi + 1]
                corr = self.corridor[beyond, lo:hi + 1]
            else:
                wall = x0 - 1 if side == "W" else x1 + 1
                beyond = wall - 1 if side == "W" else wall + 1
                if not (0 <= beyond < W):
                    continue
                lo, hi = y0 + 1, y1 - 1
                ok = self.conn[lo:hi + 1, beyond] & ~self.free[lo:hi + 1, wall]
                corr = self.corridor[lo:hi + 1, beyond]
            n = hi - lo + 1
            if n < width:
                continue
            run = np.convolve(ok.astype(np.int64), np.ones(width, dtype=np.int64), "valid") == width
            starts = np.nonzero(run)[0] + lo
            if self.lattice > 0 and len(starts):
                # Keep doors that hold a line of the node lattice (both roundings of it).
                good = np.zeros(len(starts), dtype=bool)
                for f, c in _lattice_pairs(lo, hi, self.lattice):
                    good |= (starts <= f) & (starts + width - 1 >= c)
                starts = starts[good]
            for s in starts.tolist():
                weight = 4.0 if corr[s - lo:s - lo + width].all() else 1.0
                out.append((weight, side, s))
        return out

    def _carve_door(self, r: Rect, side: str, s: int, width: int) -> None:
        x0, x1, y0, y1 = r
        depth = 6  # cells kept clear of furniture on both sides (covers the next lattice node)
        if side in "NS":
            wall = y0 - 1 if side == "N" else y1 + 1
            self.free[wall, s:s + width] = True
            self.conn[wall, s:s + width] = True
            self.doors.append((s, s + width - 1, wall, wall))
            self.keepout[max(0, wall - depth):wall + depth + 1, max(0, s - 2):s + width + 2] = True
        else:
            wall = x0 - 1 if side == "W" else x1 + 1
            self.free[s:s + width, wall] = True
            self.conn[s:s + width, wall] = True
            self.doors.append((wall, wall, s, s + width - 1))
            self.keepout[max(0, s - 2):s + width + 2, max(0, wall - depth):wall + depth + 1] = True

    def _pick(self, options):
        weights = np.array([o[0] for o in options])
        return options[int(self.rng.choice(len(options), p=weights / weights.sum()))]

    def _door_width(self, kind: str) -> int:
        lo, hi = self.open_cells if kind == "open" else self.door_cells
        width = int(self.rng.integers(lo, hi + 1))
        return max(width, 2) if self.lattice > 0 else width

    def _connect(self) -> None:
        """Doors, breadth first from the corridors: each room opens onto connected space."""
        rng = self.rng
        pending = list(range(len(self.rooms)))
        connected: list[int] = []
        while pending:
            progress = []
            for k in rng.permutation(len(pending)):
                idx = pending[int(k)]
                r, kind = self.rooms[idx], self.room_kind[idx]
                width = self._door_width(kind)
                options = self._door_options(r, width)
                if not options:
                    continue
                _, side, s = self._pick(options)
                self._carve_door(r, side, s, width)
                x0, x1, y0, y1 = r
                self.conn[y0:y1 + 1, x0:x1 + 1] = True
                progress.append(idx)
            if not progress:
                break
            connected += progress
            done = set(progress)
            pending = [i for i in pending if i not in done]
        # Second doors (loops through rooms) and the further openings of open-plan areas.
        for idx in connected:
            r, kind = self.rooms[idx], self.room_kind[idx]
            n_more = int(rng.integers(1, 4)) if kind == "open" else int(rng.random() < self.extra_door_prob)
            for _ in range(n_more):
                width = self._door_width(kind)
                options = [o for o in self._door_options(r, width) if self._apart(r, o[1], o[2], width)]
                if options:
                    _, side, s = self._pick(options)
                    self._carve_door(r, side, s, width)
        # Rooms no door could reach (walled in by cores) are solid.
        for idx in pending:
            x0, x1, y0, y1 = self.rooms[idx]
            self.free[y0:y1 + 1, x0:x1 + 1] = False
            self.sealed += 1
        keep = sorted(set(range(len(self.rooms))) - set(pending))
        self.rooms = [self.rooms[i] for i in keep]
        self.room_kind = [self.room_kind[i] for i in keep]

    def _apart(self, r: Rect, side: str, s: int, width: int) -> bool:
        """A further door keeps 3 wall cells to any door already in that wall."""
        x0, x1, y0, y1 = r
        if side in "NS":
            wall = y0 - 1 if side == "N" else y1 + 1
            seg = self.free[wall, max(0, s - 3):s + width + 3]
        else:
            wall = x0 - 1 if side == "W" else x1 + 1
            seg = self.free[max(0, s - 3):s + width + 3, wall]
        return not seg.any()

    # ---------------------------------------------------------------- furniture
    def _try_place(self, x0: int, x1: int, y0: int, y1: int, wall_side: str | None = None) -> bool:
        """Occupy the rectangle if it keeps 2 free cells to everything (0 to its own wall).

        A piece with a free ring around it (or a shelf whose free ring ends on the wall it
        stands against) never disconnects the free space, so clutter needs no label check.
        """
        g = 2
        X0, X1, Y0, Y1 = x0 - g, x1 + g, y0 - g, y1 + g
        if wall_side == "N":
            Y0 = y0
        elif wall_side == "S":
            Y1 = y1
        elif wall_side == "W":
            X0 = x0
        elif wall_side == "E":
            X1 = x1
        if X0 < 1 or Y0 < 1 or X1 > self.w - 2 or Y1 > self.h - 2:
            return False
        if not self.free[Y0:Y1 + 1, X0:X1 + 1].all():
            return False
        if self.keepout[y0:y1 + 1, x0:x1 + 1].any():
            return False
        if wall_side is not None:  # the wall behind the shelf, with margin, holds no door
            if wall_side == "N":
                behind = self.free[y0 - 1, X0:X1 + 1]
            elif wall_side == "S":
                behind = self.free[y1 + 1, X0:X1 + 1]
            elif wall_side == "W":
                behind = self.free[Y0:Y1 + 1, x0 - 1]
            else:
                behind = self.free[Y0:Y1 + 1, x1 + 1]
            if behind.any():
                return False
        self.free[y0:y1 + 1, x0:x1 + 1] = False
        self.furniture += 1
        return True

    def _furnish(self) -> None:
        rng = self.rng
        c = lambda m: _cells(m, self.res)  # noqa: E731
        desk = (c(0.8), c(1.6))
        table = (c(1.2), c(2.4))
        cabinet = (c(0.8), c(0.8))
        for (x0, x1, y0, y1), kind in zip(self.rooms, self.room_kind, strict=True):
            w, h = x1 - x0 + 1, y1 - y0 + 1
            if kind == "open":
                self._furnish_open(x0, x1, y0, y1)
                continue
            attempts = int(rng.poisson(self.clutter * w * h / 30.0))
            for _ in range(attempts):
                u = rng.random()
                if u < 0.35:  # shelf or cabinet row along a wall
                    length = int(rng.integers(c(1.2), c(3.2) + 1))
                    side = "NSWE"[int(rng.integers(4))]
                    if side in "NS":
                        if w < length + 4:
                            continue
                        a = int(rng.integers(x0 + 2, x1 - length - 1 + 1))
                        yy = y0 if side == "N" else y1
                        self._try_place(a, a + length - 1, yy, yy, side)
                    else:
                        if h < length + 4:
                            continue
                        a = int(rng.integers(y0 + 2, y1 - length - 1 + 1))
                        xx = x0 if side == "W" else x1
                        self._try_place(xx, xx, a, a + length - 1, side)
                    continue
                sx, sy = desk if u < 0.75 else (table if u < 0.9 else cabinet)
                if rng.random() < 0.5:
                    sx, sy = sy, sx
                if w < sx + 6 or h < sy + 6:
                    continue
                a = int(rng.integers(x0 + 3, x1 - 2 - sx + 1 + 1))
                b = int(rng.integers(y0 + 3, y1 - 2 - sy + 1 + 1))
                self._try_place(a, a + sx - 1, b, b + sy - 1)

    def _furnish_open(self, x0: int, x1: int, y0: int, y1: int) -> None:
        """Open-plan: a grid of desk pods (two desks face to face) with aisles between them."""
        rng = self.rng
        c = lambda m: _cells(m, self.res)  # noqa: E731
        px, py = (c(3.2), c(1.6)) if rng.random() < 0.5 else (c(1.6), c(3.2))
        aisle = int(rng.integers(c(1.2), c(2.0) + 1))
        p = min(1.0, 0.35 + 0.6 * self.clutter)
        for b in range(y0 + 3 + int(rng.integers(2)), y1 - 2 - py + 1, py + aisle):
            for a in range(x0 + 3 + int(rng.integers(2)), x1 - 2 - px + 1, px + aisle):
                if rng.random() < p:
                    self._try_place(a, a + px - 1, b, b + py - 1)


def generate_office(
    seed: int,
    width_m: float = 130.0,
    height_m: float = 100.0,
    resolution: float = 0.4,
    *,
    corridors_x: int | tuple[int, int] = (3, 5),
    corridors_y: int | tuple[int, int] = (2, 3),
    corridor_width: float | tuple[float, float] = (2.0, 3.0),
    loop_prob: float = 0.6,
    stub_prob: float = 0.4,
    room_size: float | tuple[float, float] = (3.2, 10.0),
    door_width: float | tuple[float, float] = (0.8, 1.2),
    open_width: float | tuple[float, float] = (2.0, 6.0),
    extra_door_prob: float = 0.3,
    open_plan_prob: float = 0.2,
    core_prob: float = 0.25,
    cutout_prob: float = 0.6,
    store_prob: float = 0.15,
    clutter: float = 0.5,
    door_lattice: float = 2.0,
    free_fraction: float | tuple[float, float] = (0.40, 0.60),
    max_tries: int = 30,
    area_scale: float = 1.0,
) -> GridMap:
    """An office floor of ``width_m`` x ``height_m`` metres on a ``resolution`` m grid.

    ``area_scale`` multiplies the floor area (for the scaling benchmark: ``office:0:area_scale=16``
    is 520 m x 400 m): both sides and both corridor counts grow by its square root, so the
    larger floor is a tiling of the same kind of blocks, rooms and corridors, not the same few
    corridors stretched around huge blocks.

    Layout: an outer wall; a grid of main corridors (``corridors_x`` running north-south,
    ``corridors_y`` east-west, each ``corridor_width`` m wide) of which a random spanning
    tree is kept, plus each further grid segment with ``loop_prob`` (rings and loops) and
    each corridor end towards the outer wall with ``stub_prob`` (dead ends). The blocks
    between corridors are split (BSP) into rooms ``room_size`` m a side, separated by 1-cell
    walls (0.4 m, i.e. the 0.1-0.2 m walls of a real floor at this resolution); a block is
    an open-plan area with ``open_plan_prob``, a solid service core with ``core_prob`` and,
    at the four corners, outside the building footprint with ``cutout_prob`` (L/U-shaped
    floors). Rooms get a ``door_width`` m door, breadth first from the corridors (corridor
    walls preferred 4:1 over walls to a connected room), and a second door with
    ``extra_door_prob``; open-plan areas get 2-4 openings ``open_width`` m wide. Rooms no
    door can reach are filled. ``clutter`` scales the furniture: desks (0.8 x 1.6 m),
    tables (1.2 x 2.4 m), cabinets and wall shelves in rooms, rows of desk pods in open-plan
    areas; every piece keeps 0.8 m (2 cells) of free space to walls and other pieces and
    stays out of the area in front of doors, so furniture never disconnects the floor.

    ``door_lattice`` (m): when > 0, every door and opening contains a line of the node
    lattice with that spacing (the ``large`` profile's 2 m), so the dense graph, whose
    nodes sit on that lattice, can pass it; 0 puts doors anywhere (a 1 m door then meets a
    2 m lattice line only about half of the time, and rooms behind a missed door are out of
    the graph's reach).

    ``free_fraction``: layouts with a free share outside the range are redrawn (up to
    ``max_tries``, at most ``MAX_OFFICE_TRIES``; the closest one is used otherwise,
    ``meta['tries']`` tells).

    The start is in a corridor crossing, on a node of the ``door_lattice`` when the crossing
    holds one (any rounding of it), else at the crossing's centre. ``meta`` lists ``rooms`` and ``doors``
    as inclusive (x0, x1, y0, y1) cell rectangles, and counts of cores, sealed rooms and
    furniture.
    """
    scale = non_negative(area_scale, "area_scale")
    if scale <= 0:
        raise MapError(f"generator knob area_scale={area_scale!r} must be > 0")
    side = math.sqrt(scale)
    width_m, height_m = non_negative(width_m, "width_m") * side, non_negative(height_m, "height_m") * side
    seed, w, h, res = metric_grid(seed, width_m, height_m, resolution, 10.0)
    nxr = tuple(max(1, round(v * side)) for v in int_range(corridors_x, "corridors_x", lo=1))
    nyr = tuple(max(1, round(v * side)) for v in int_range(corridors_y, "corridors_y", lo=1))
    cwm = metre_range(corridor_width, "corridor_width", lo=res)
    rsm = metre_range(room_size, "room_size", lo=2 * res)
    dwm = metre_range(door_width, "door_width", lo=res)
    owm = metre_range(open_width, "open_width", lo=res)
    ff = fraction_range(free_fraction, "free_fraction")
    probs = {name: probability(v, name) for name, v in (
        ("loop_prob", loop_prob), ("stub_prob", stub_prob), ("extra_door_prob", extra_door_prob),
        ("open_plan_prob", open_plan_prob), ("core_prob", core_prob), ("cutout_prob", cutout_prob),
        ("store_prob", store_prob))}
    clutter = non_negative(clutter, "clutter")
    lattice_m = non_negative(door_lattice, "door_lattice")
    max_tries = bounded_int(max_tries, "max_tries", 1, MAX_OFFICE_TRIES)
    cw = (_cells(cwm[0], res), _cells(cwm[1], res))
    room_cells = (_cells(rsm[0], res, lo=3), _cells(rsm[1], res, lo=3))
    door_cells = (_cells(dwm[0], res), _cells(dwm[1], res))
    open_cells = (_cells(owm[0], res), _cells(owm[1], res))
    lattice = lattice_m / res
    if lattice > 0 and room_cells[0] < math.ceil(lattice) + 1:
        raise MapError(f"generator knob room_size={room_size!r}: rooms must be wider than door_lattice "
                       f"({lattice_m} m) so that a lattice line crosses every room")

    rng = np.random.default_rng(seed)
    total = float(w * h)
    best, best_gap, tries = None, np.inf, 0
    for tries in range(1, max_tries + 1):  # noqa: B007 (used after the loop: meta['tries'])
        n_x = int(rng.integers(nxr[0], nxr[1] + 1))
        n_y = int(rng.integers(nyr[0], nyr[1] + 1))
        o = _Office(rng, w, h, res, cw, n_x, n_y, probs["loop_prob"], probs["stub_prob"], room_cells,
                    door_cells, open_cells, probs["extra_door_prob"], probs["open_plan_prob"],
                    probs["core_prob"], probs["cutout_prob"], probs["store_prob"], clutter, lattice)
        o.build()
        frac = o.free.sum() / total
        gap = max(ff[0] - frac, frac - ff[1], 0.0)
        if gap < best_gap:
            best, best_gap = o, gap
        if gap == 0.0:
            break
    assert best is not None
    o = best

    start = _office_start(rng, o, lattice)
    free, filled = keep_component(o.free, start)
    meta = {
        "source": "generator",
        "generator": "office",
        "seed": seed,
        "tries": tries,
        "rooms": o.rooms,
        "room_kinds": o.room_kind,
        "doors": o.doors,
        "cores": o.cores,
        "stores": o.stores,
        "sealed_rooms": o.sealed,
        "furniture": o.furniture,
        "filled_cells": filled,
        "knobs": {
            "width_m": float(width_m), "height_m": float(height_m), "resolution": res,
            "corridors_x": nxr, "corridors_y": nyr, "corridor_width": cwm, "room_size": rsm,
            "door_width": dwm, "open_width": owm, "clutter": clutter, "door_lattice": lattice_m,
            "free_fraction": ff, "area_scale": scale, **probs,
        },
    }
    return GridMap(free=free, start=start, resolution=res, origin=(0.0, 0.0),
                   name=f"office:{seed}", meta=meta, units="metres")
