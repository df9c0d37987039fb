"""Belief-map encoding.

The values are the authors' (1 / 127 / 255) on purpose: a min-pool of the belief then yields
"occupied if any cell is occupied, else unknown if any is unknown, else free", which is exactly
the frontier detector's coarse map.
"""

from __future__ import annotations

import numpy as np

OCCUPIED = np.uint8(1)
UNKNOWN = np.uint8(127)
FREE = np.uint8(255)


def new_belief(shape: tuple[int, int]) -> np.ndarray:
    """An all-unknown belief map."""
    return np.full(shape, UNKNOWN, dtype=np.uint8)


def ground_truth_belief(free: np.ndarray) -> np.ndarray:
    """The belief of a robot that knows the map (used for the ground-truth graph)."""
    return np.where(free, FREE, OCCUPIED).astype(np.uint8)
