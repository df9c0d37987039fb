"""Frontier detection on the min-pooled belief, kept up to date incrementally.

A frontier is a coarse block (``block`` x ``block`` cells) that is entirely known free and has
between 2 and 7 unknown blocks among its 8 neighbours (outside the map counts as known) -- the
rule of the paper's code. Its point is the block's top-left cell, as in that code.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from deepexplore.sensing.belief import FREE, OCCUPIED, UNKNOWN


@nb.njit(cache=True, nogil=True)
def _pool_region(belief, pooled, block, bx0, bx1, by0, by1):
    h, w = belief.shape
    for by in range(by0, by1 + 1):
        for bx in range(bx0, bx1 + 1):
            m = np.uint8(255)
            for y in range(by * block, min((by + 1) * block, h)):
                for x in range(bx * block, min((bx + 1) * block, w)):
                    v = belief[y, x]
                    if v < m:
                        m = v
            # Blocks cut by the map edge are padded with walls, never free.
            if (by + 1) * block > h or (bx + 1) * block > w:
                m = min(m, OCCUPIED)
            pooled[by, bx] = m


@nb.njit(cache=True, nogil=True)
def _frontier_region(pooled, frontier, bx0, bx1, by0, by1):
    hb, wb = pooled.shape
    for by in range(by0, by1 + 1):
        for bx in range(bx0, bx1 + 1):
            if pooled[by, bx] != FREE:
                frontier[by, bx] = False
                continue
            unknown = 0
            for ny in range(by - 1, by + 2):
                for nx in range(bx - 1, bx + 2):
                    if (ny != by or nx != bx) and 0 <= ny < hb and 0 <= nx < wb:
                        if pooled[ny, nx] == UNKNOWN:
                            unknown += 1
            frontier[by, bx] = 1 < unknown < 8


class FrontierMap:
    """The coarse belief and its frontier blocks for one belief map."""

    def __init__(self, belief: np.ndarray, block: int = 4) -> None:
        if block < 1:
            raise ValueError(f"frontier block must be >= 1 cell, got {block}")
        self.block = int(block)
        h, w = belief.shape
        hb, wb = -(-h // self.block), -(-w // self.block)
        self.pooled = np.empty((hb, wb), dtype=np.uint8)
        self.frontier = np.zeros((hb, wb), dtype=np.bool_)
        self.update(belief, (0, w - 1, 0, h - 1))

    def update(self, belief: np.ndarray, box: tuple[int, int, int, int]) -> None:
        """Recompute frontiers after the cells in the inclusive box (x0, x1, y0, y1) changed."""
        x0, x1, y0, y1 = box
        hb, wb = self.pooled.shape
        b = self.block
        bx0, bx1, by0, by1 = x0 // b, min(wb - 1, x1 // b), y0 // b, min(hb - 1, y1 // b)
        _pool_region(belief, self.pooled, b, bx0, bx1, by0, by1)
        # A block's frontier flag depends on its 8 neighbours, so widen by one block.
        _frontier_region(self.pooled, self.frontier, max(0, bx0 - 1), min(wb - 1, bx1 + 1),
                         max(0, by0 - 1), min(hb - 1, by1 + 1))

    def points(self) -> np.ndarray:
        """Frontier points as an (M, 2) int array of (x, y) cells, in row-major block order."""
        by, bx = np.nonzero(self.frontier)
        return np.stack([bx * self.block, by * self.block], axis=1).astype(np.int64)

    def count(self) -> int:
        return int(self.frontier.sum())
