"""Reference implementations for the tests, written independently of the package."""

from __future__ import annotations


def bresenham_cells(x0: int, y0: int, x1: int, y1: int) -> list[tuple[int, int]]:
    """The 4-connected Bresenham cells from start to end, inclusive."""
    cells = []
    x, y = x0, y0
    dx, dy = abs(x1 - x0), abs(y1 - y0)
    sx = 1 if x1 > x0 else -1
    sy = 1 if y1 > y0 else -1
    err = dx - dy
    while True:
        cells.append((x, y))
        if (x, y) == (x1, y1):
            return cells
        if err > 0:
            x += sx
            err -= 2 * dy
        else:
            y += sy
            err += 2 * dx
