"""Simulator and graph settings, with the paper's small-scale profile as defaults."""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace


@dataclass(frozen=True)
class SimConfig:
    """Every knob of the simulator and the informative graph (units: cells).

    Defaults are the paper's small-scale setting (§IV-C and the authors' code): 640 x 480
    Dungeon maps, an 80-cell lidar of 720 rays, frontiers on the 4 x 4 min-pooled belief,
    a 30 x 30 node lattice, k = 20 neighbours.
    """

    sensor_range: float = 80.0
    num_rays: int = 720
    # Rays pass through at most this many consecutive wall cells (marking them) and stop
    # when they leave the wall, so thick walls are mapped but nothing behind them is seen.
    max_wall_cells: int = 10
    frontier_block: int = 4
    # Node lattice: either a fixed count of points along x and y spanning the map (the
    # paper's 30 x 30), or a fixed spacing in cells (large maps). Exactly one is used:
    # node_spacing wins when set.
    node_grid: tuple[int, int] = (30, 30)
    node_spacing: float | None = None
    k_neighbors: int = 20
    # Utility = frontiers within (sensor_range - utility_margin) in line of sight; counts
    # <= utility_threshold are zeroed (the paper: "ignore nodes with u <= 5").
    utility_margin: float = 10.0
    utility_threshold: int = 5
    # Done when at most this many reachable free cells are still unknown (the paper's test
    # criterion) or, if set, when the explored ratio reaches done_explored_ratio.
    done_unknown_cells: int = 250
    done_explored_ratio: float | None = None
    max_steps: int = 256
    # Coordinates are divided by this in the network features (the paper: 640).
    coord_scale: float = 640.0
    utility_scale: float = 50.0

    @property
    def utility_range(self) -> float:
        return self.sensor_range - self.utility_margin

    def with_(self, **changes) -> "SimConfig":
        return replace(self, **changes)

    def to_dict(self) -> dict:
        return asdict(self)


SMALL = SimConfig()
PROFILES: dict[str, SimConfig] = {"small": SMALL}
