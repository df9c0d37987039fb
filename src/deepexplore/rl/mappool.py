"""Where training and evaluation maps come from, with held-out slices kept out of training."""

from __future__ import annotations

import hashlib
import os
import tempfile
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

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
    # A map directory that only the driver of a Ray cluster has (``ship``): an object-store
    # reference to its files, and their digest, which names this node's copy of them.
    shipped: Any = field(default=None, compare=False, repr=False)
    shipped_digest: str | None = None

    def ship(self) -> "MapPool":
        """This pool with its map directory's files put in a Ray cluster's object store (call it on
        the driver, once connected), so that actors on nodes without the directory draw from a copy
        of it (:meth:`specs`); a generated pool as it is."""
        if self.source.startswith("generated"):
            return self
        import ray

        root = Path(self.source)
        files = {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}
        digest = hashlib.sha256()
        for name, data in files.items():
            digest.update(name.encode())
            digest.update(hashlib.sha256(data).digest())
        return replace(self, shipped=ray.put(files), shipped_digest=digest.hexdigest()[:16])

    def _local_source(self) -> str:
        """The directory to list: the source itself, or this node's copy of the shipped files,
        written once per node (into a temporary folder, then renamed, so that actors sharing a
        node never read a half-written copy)."""
        if self.shipped is None:
            return self.source
        folder = Path(tempfile.gettempdir()) / f"deepexplore-maps-{self.shipped_digest}"
        if not folder.is_dir():
            import ray

            partial = Path(tempfile.mkdtemp(prefix=folder.name + ".", dir=folder.parent))
            for name, data in ray.get(self.shipped).items():
                path = partial / name
                path.parent.mkdir(parents=True, exist_ok=True)
                path.write_bytes(data)
            try:
                os.rename(partial, folder)
            except OSError:  # another actor of this node renamed its copy first: the same files
                if not folder.is_dir():
                    raise
        return str(folder)

    def specs(self) -> list[str] | None:
        if self.source.startswith("generated"):
            return None
        specs = list_map_specs(self._local_source())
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
