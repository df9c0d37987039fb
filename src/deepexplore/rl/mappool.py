"""Where training and evaluation maps come from, with held-out slices kept out of training."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from deepexplore.maps import GridMap, MapError, list_map_specs, load_map

#: Generated-map seeds reserved for evaluation and testing: training never draws them.
HELD_OUT_SEED_START = 10_000_000


@dataclass(frozen=True)
class MapPool:
    """A set of map specs to draw training episodes from.

    ``source`` is "generated" (seeds 0 .. HELD_OUT_SEED_START-1) or a directory of maps, of
    which the last ``holdout`` files in name order are excluded (they are the validation and
    test slices: see ``heldout_specs``).
    """

    source: str = "generated"
    holdout: int = 200

    def specs(self) -> list[str] | None:
        if self.source.startswith("generated"):
            return None
        specs = list_map_specs(self.source)
        if len(specs) <= self.holdout:
            raise MapError(f"map directory {self.source!r} has {len(specs)} maps, not more than the "
                           f"{self.holdout} held out; lower --holdout or use more maps")
        return specs[: len(specs) - self.holdout]

    def sample(self, rng: np.random.Generator, specs: list[str] | None = None) -> GridMap:
        if specs is None and not self.source.startswith("generated"):
            specs = self.specs()
        if specs is None:
            return load_map(f"generated:{int(rng.integers(0, HELD_OUT_SEED_START))}")
        return load_map(specs[int(rng.integers(0, len(specs)))])

    def heldout_specs(self, kind: str, n: int) -> list[str]:
        """``kind`` "validation" (first half of the held-out slice) or "test" (second half)."""
        if self.source.startswith("generated"):
            base = HELD_OUT_SEED_START + (0 if kind == "validation" else 100_000)
            return [f"generated:{base + i}" for i in range(n)]
        specs = list_map_specs(self.source)[-self.holdout:]
        half = len(specs) // 2
        part = specs[:half] if kind == "validation" else specs[half:]
        return part[:n]
