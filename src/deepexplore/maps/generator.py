"""Seeded procedural Dungeon-like maps, for unlimited training and held-out test maps.

The look is tuned on the 5,663 Dungeon training maps (shared/maps/dungeon-train), whose
statistics are: everything on a 16-pixel block grid; no free passage narrower than 2 blocks
(corridors are 2 blocks = 32 px wide); rooms are rectangles, mostly 4 or 6 blocks a side, that
overlap or touch, which gives the irregular outlines and 1-block walls; the free area keeps a
margin of at least 2 blocks to the image edge; 93 % of the maps have loops (1-3 typically);
69,800 +- 11,400 free pixels of 307,200. With the defaults, 1,000 seeds give 70,600 +- 11,300
free pixels, the same loop-count distribution within a few percent, and the same free-run
widths (2, 4, 6 blocks).
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from deepexplore.maps.gridmap import GridMap, MapError
from deepexplore.maps.knobs import bounded_int, fraction_range, generator_seed, int_range, pixel_grid, probability

# Bounds on the knobs whose cost grows without limit. Every try lays out all rooms (a corridor
# search over the rooms before each, and a connectivity check of the block grid per pillar),
# so a try costs about rooms x blocks: 100 rooms on the default 40 x 30 blocks take ~20 ms,
# and room_count=99999 used to run for hours. 100 rooms already fill the default map twice over.
MAX_ROOMS = 100
MAX_TRIES = 1000
MAX_BLOCKS = 250_000  # block grid cells (the default map has 1,200)


def _even_size(rng: np.random.Generator, lo: int, hi: int) -> int:
    """Even lengths when the range allows: the real maps' free runs are mostly even."""
    evens = [v for v in range(lo, hi + 1) if v % 2 == 0]
    if evens:
        return int(evens[int(rng.integers(len(evens)))])
    return int(rng.integers(lo, hi + 1))


def _narrow_cells(B: np.ndarray) -> int:
    """Free blocks with walls on both sides along a row or a column (1-block passages)."""
    p = np.pad(B, 1)
    c = p[1:-1, 1:-1]
    horiz = c & ~p[1:-1, :-2] & ~p[1:-1, 2:]
    vert = c & ~p[:-2, 1:-1] & ~p[2:, 1:-1]
    return int((horiz | vert).sum())


def _layout(
    rng: np.random.Generator,
    gw: int,
    gh: int,
    margin: int,
    room_count: tuple[int, int],
    room_size: tuple[int, int],
    corridor_width: tuple[int, int],
    loop_prob: float,
    clutter: float,
) -> np.ndarray:
    """One candidate block layout (True = free) — may be rejected by the caller."""
    B = np.zeros((gh, gw), dtype=bool)
    x_lo, y_lo, x_hi, y_hi = margin, margin, gw - margin, gh - margin  # hi exclusive
    iw, ih = x_hi - x_lo, y_hi - y_lo
    n_rooms = int(rng.integers(room_count[0], room_count[1] + 1))
    rooms: list[tuple[int, int, int, int]] = []
    for _ in range(n_rooms):
        w = min(_even_size(rng, *room_size), iw)
        h = min(_even_size(rng, *room_size), ih)
        x = int(rng.integers(x_lo, x_hi - w + 1))
        y = int(rng.integers(y_lo, y_hi - h + 1))
        rooms.append((x, y, w, h))
        B[y:y + h, x:x + w] = True

    def anchor(room: tuple[int, int, int, int], cw: int) -> tuple[int, int]:
        x, y, w, h = room
        ax = int(rng.integers(x, max(x, x + w - cw) + 1))
        ay = int(rng.integers(y, max(y, y + h - cw) + 1))
        return min(ax, x_hi - cw), min(ay, y_hi - cw)

    def corridor(a: tuple[int, int, int, int], b: tuple[int, int, int, int]) -> None:
        cw = int(rng.integers(corridor_width[0], corridor_width[1] + 1))
        cw = max(1, min(cw, iw, ih))
        ax, ay = anchor(a, cw)
        bx, by = anchor(b, cw)
        if rng.random() < 0.5:  # horizontal leg first, bend at (bx, ay)
            B[ay:ay + cw, min(ax, bx):max(ax, bx) + cw] = True
            B[min(ay, by):max(ay, by) + cw, bx:bx + cw] = True
        else:  # vertical leg first, bend at (ax, by)
            B[min(ay, by):max(ay, by) + cw, ax:ax + cw] = True
            B[by:by + cw, min(ax, bx):max(ax, bx) + cw] = True

    centres = np.array([(x + w / 2.0, y + h / 2.0) for x, y, w, h in rooms])
    # Spanning tree: each room joins the nearest room placed before it, so corridors stay short
    # and the result is connected by construction; extra edges to the second-nearest room add
    # the loops that make some real maps harder (revisits, choices at junctions).
    for i in range(1, n_rooms):
        d = np.hypot(*(centres[:i] - centres[i]).T)
        order = np.argsort(d, kind="stable")
        corridor(rooms[i], rooms[int(order[0])])
        if i >= 2 and rng.random() < loop_prob:
            corridor(rooms[i], rooms[int(order[1 + int(rng.integers(min(2, i - 1)))])])

    if clutter > 0:
        narrow = _narrow_cells(B)
        # Pillars and short wall stubs inside big rooms, at least 2 blocks from the room's edges;
        # kept only if the map stays connected and no passage narrower than 2 blocks appears
        # (the real maps have none).
        for x, y, w, h in rooms:
            if w < 5 or h < 5 or rng.random() >= clutter:
                continue
            px = int(rng.integers(x + 2, x + w - 2))
            py = int(rng.integers(y + 2, y + h - 2))
            if rng.random() < 0.5:
                cells = (slice(py, min(py + int(rng.integers(1, 3)), y + h - 2)), slice(px, px + 1))
            else:
                cells = (slice(py, py + 1), slice(px, min(px + int(rng.integers(1, 3)), x + w - 2)))
            old = B[cells].copy()
            B[cells] = False
            now = _narrow_cells(B)
            if now > narrow or ndimage.label(B)[1] != 1:
                B[cells] = old
            else:
                narrow = now
    return B


def generate_dungeon(
    seed: int,
    width: int = 640,
    height: int = 480,
    block: int = 16,
    *,
    room_count: int | tuple[int, int] = (7, 9),
    room_size: int | tuple[int, int] = (4, 6),
    corridor_width: int | tuple[int, int] = (2, 2),
    loop_prob: float = 0.35,
    clutter: float = 0.25,
    margin: int = 2,
    free_fraction: float | tuple[float, float] = (0.14, 0.33),
    max_tries: int = 200,
) -> GridMap:
    """A Dungeon-like map, identical for identical arguments.

    Units of sizes are blocks (``block`` pixels). Knobs and why they matter:

    - ``room_count=(7, 9)``: rooms per map (inclusive range, at most ``MAX_ROOMS``); more
      rooms = more area to cover and more branches.
    - ``room_size=(4, 6)``: room side lengths in blocks (even values are drawn when the range
      has any, as the real maps' free runs are mostly even).
    - ``corridor_width=(2, 2)``: the real maps' corridors are 2 blocks (32 px) wide; 1-block
      corridors are much harder for a sampled graph to pass.
    - ``loop_prob=0.35``: chance per room of a second corridor, i.e. of a cycle.
    - ``clutter=0.25``: chance per room of at least 5 x 5 blocks of a pillar / wall stub
      inside it (kept only if the map stays connected with no 1-block passage).
    - ``margin=2``: occupied blocks around the map (at least 1, the outer wall).
    - ``free_fraction=(0.14, 0.33)``: layouts whose free share falls outside are redrawn
      (the real maps span 0.10-0.36, 5-95 % at 0.17-0.29), so no seed gives a near-empty or
      wide-open map.
    - ``max_tries=200``: redraw budget (at most ``MAX_TRIES``); if no layout fits
      ``free_fraction`` (e.g. with very few rooms) the closest one is used and
      ``meta['tries']`` equals the budget.

    Sizes are bounded so that no setting runs for hours or exhausts memory: ``width`` x
    ``height`` at most :data:`~deepexplore.maps.knobs.MAX_CELLS` pixels, at most
    ``MAX_BLOCKS`` blocks; a knob out of range raises ``MapError`` naming the range.

    The free area is always a single 4-connected component (checked with
    ``scipy.ndimage.label``); the start is the centre pixel of a random free block, like the
    real maps' marker.
    """
    seed = generator_seed(seed)
    width, height = pixel_grid(width, height)
    block = bounded_int(block, "block", 1, max(width, height))
    gw, gh = width // block, height // block
    if gw * gh > MAX_BLOCKS:
        raise MapError(f"generator: {gw} x {gh} blocks of {block} pixels is too many (at most {MAX_BLOCKS:,}); "
                       "use a larger block or a smaller map")
    margin = int(margin)
    if margin < 1:
        raise MapError(f"generator knob margin={margin} must be >= 1 (the outer wall)")
    if gw - 2 * margin < 2 or gh - 2 * margin < 2:
        raise MapError(
            f"generator: a {width} x {height} map with block={block} and margin={margin} has "
            "no room inside; use a larger map or a smaller block/margin"
        )
    rc = int_range(room_count, "room_count", lo=1, hi=MAX_ROOMS)
    rs = int_range(room_size, "room_size", lo=1)
    cwr = int_range(corridor_width, "corridor_width", lo=1)
    ff = fraction_range(free_fraction, "free_fraction")
    lp = probability(loop_prob, "loop_prob")
    cl = probability(clutter, "clutter")
    max_tries = bounded_int(max_tries, "max_tries", 1, MAX_TRIES)

    rng = np.random.default_rng(seed)
    total = float(width * height)
    chosen: np.ndarray | None = None
    best_gap = np.inf
    tries = 0
    for tries in range(1, max_tries + 1):  # noqa: B007 (used after the loop: meta['tries'])
        B = _layout(rng, gw, gh, margin, rc, rs, cwr, lp, cl)
        labels, n = ndimage.label(B)
        if n != 1:  # cannot happen by construction; repair by keeping the biggest part
            sizes = np.bincount(labels.ravel())
            sizes[0] = 0
            B = labels == int(np.argmax(sizes))
        frac = B.sum() * block * block / total
        gap = max(ff[0] - frac, frac - ff[1], 0.0)
        if gap < best_gap:
            chosen, best_gap = B, gap
        if gap == 0.0:
            break
    assert chosen is not None

    free = np.zeros((height, width), dtype=bool)
    free[: gh * block, : gw * block] = np.repeat(np.repeat(chosen, block, axis=0), block, axis=1)
    bys, bxs = np.nonzero(chosen)
    k = int(rng.integers(len(bxs)))
    start = (int(bxs[k]) * block + block // 2, int(bys[k]) * block + block // 2)
    meta = {
        "source": "generator",
        "generator": "dungeon",
        "seed": seed,
        "tries": tries,
        "knobs": {
            "width": width, "height": height, "block": block, "room_count": rc,
            "room_size": rs, "corridor_width": cwr, "loop_prob": lp, "clutter": cl,
            "margin": margin, "free_fraction": ff,
        },
    }
    return GridMap(free=free, start=start, resolution=1.0, origin=(0.0, 0.0),
                   name=f"generated:{seed}", meta=meta, units="pixels")
