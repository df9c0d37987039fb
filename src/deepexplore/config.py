"""Simulator and graph settings: the paper's small-scale profile (the defaults) and the
large-scale profile of its §V-B, both in cells of their own grid.

What an episode runs with (``SimConfig``, its profiles, motions, planning cell); a training
run's hyper-parameters are :mod:`deepexplore.rl.train_config` (``TrainConfig``, which names a profile)."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace

MOTIONS = ("discrete", "continuous")
#: The motion of episodes played through the robot engine on a simulated robot
#: (``online.closedloop``): what a robot runs. Not a simulator motion (``SimConfig.motion``).
ENGINE_MOTION = "engine"


def check_motion(motion: str) -> str:
    """``motion`` if it is one of ``MOTIONS``, else a ValueError that names them."""
    if motion not in MOTIONS:
        raise ValueError(f"motion must be one of {', '.join(MOTIONS)}, not {motion!r}")
    return motion


@dataclass(frozen=True)
class SimConfig:
    """Every knob of the simulator and the informative graph (lengths in cells).

    Defaults are the paper's small-scale setting (§IV-C and the authors' code): 640 x 480
    Dungeon maps, an 80-cell lidar of 720 rays, frontiers on the 4 x 4 min-pooled belief,
    a 30 x 30 node lattice, k = 20 neighbours. ``resolution`` is 1.0 there, i.e. the small
    profile is in pixels, and a "metre" in its reports is a pixel.

    The ``large`` profile (:data:`PROFILES`\\ ``["large"]``) is the paper's large-scale
    simulation (§V-B) on a 0.4 m grid: sensor range 20 m = 50 cells, node spacing 2 m = 5
    cells, k = 5 in the dense graph (the node itself and its 4 lattice neighbours), k = 10 in
    the sparse graph, sparse radius D_th = 12 m = 30 cells, a replan every 0.8 s, 2 m/s.
    Its values below are for 0.4 m cells; on a map with finer cells it runs on the planning
    cell of :func:`planning_cell` (:meth:`for_map`), every length rescaled to keep its metres
    (:meth:`at_cell`). The settings the paper leaves open are chosen so that the policy trained on the small
    profile sees node features on the same scale. The yardstick is the sensor range, the one
    length both settings share (80 cells small, 50 cells large; ratio 5/8):

    - ``coord_scale = 400``: the small profile divides coordinates by 640, so one sensor
      range is 80/640 = 0.125 in feature units; 640 * 50/80 = 400 gives the large profile's
      50-cell range the same 0.125. A 130 m x 100 m office (325 x 250 cells) then spans
      0.81 x 0.63, a 150 m forest 0.94 x 0.94 -- inside the [0, 1] x [0, 0.75] the policy
      saw in training.
    - ``frontier_block = 1`` (0.4 m, i.e. per-cell frontiers): 1/20 of the sensor range, as
      in the small profile, would be 2.5 cells, but the min-pool rule (a block is a frontier
      only if all its cells are known free) meets 1-cell walls here, not the Dungeon's 16 px
      ones. A room glimpsed through a 1 m door at a grazing angle is revealed as a sliver
      narrower than a cell, which holds no free 2 x 2 block: no frontier, and the room
      passes for explored. Measured with the nearest-frontier planner on office:0-4: with
      2-cell blocks every run stalls at 88-98 % explored, with 1-cell blocks all five reach
      99 %. The authors' 0.4 m code also detects frontiers per cell (it downsamples them
      to 0.8 m only for counting).
    - ``utility_margin = 6.25`` (2.5 m): the same 1/8 of the sensor range as 10/80, so
      frontiers count up to 43.75 cells = 17.5 m.
    - ``utility_scale = 125``: utility counts frontier blocks, and a frontier is a line, so
      the count grows with its length in blocks. Per sensor range the small profile has
      80/4 = 20 blocks, the large one 50/1 = 50, i.e. 2.5 times as many for the same
      frontier seen at the same relative size; 50 * 2.5 = 125 gives the policy the same
      normalised utility as in training.
    - ``utility_threshold = 2`` ("ignore u <= 2", frontiers up to 0.8 m): scaling the small
      cut-off (5 blocks, a quarter of the sensor range) the same way would give 12, but the
      end of a 2 m corridor is a frontier of only 5 cells, so any cut-off of 5 or more hides
      corridor ends and the exploration stops early (seen on the office maps). 2 still drops
      single-cell specks at corners, like the authors' MIN_UTILITY = 1 on 0.8 m voxels.
    - ``done_explored_ratio = 0.99``: the paper's completion criterion ("more than 99 % of
      the free area"); a fixed cell count would get stricter as the maps grow (the scaling
      benchmark goes to 16x the base area). ``done_unknown_cells`` keeps the small value
      (it is unused by the simulator when the ratio is set).
    - ``max_steps = 4000`` decisions of one 2 m edge each: the nearest-frontier planner
      needs 1,000-1,900 of them (2.2-3.7 km) on the generated offices and forests, so this
      leaves about 2x slack; pass max_steps explicitly for larger maps.
    - ``num_rays = 720`` and ``max_wall_cells = 10`` stay: 720 rays are 0.44 cells apart at
      50 cells, so the scan has no gaps, and rays still stop behind a wall (walls there are
      1 cell thick; up to 10 cells of a thick obstacle are marked).

    - ``motion = "continuous"`` and ``rarefaction = True``: the paper evaluates at this scale
      with a robot that drives while it plans, and feeds its policy the rarefied graph (the
      dense one has thousands of nodes, with far frontiers more hops away than the encoder's
      six layers reach). The benchmark runs a profile in its ``motion`` mode unless told
      otherwise, and the ``drl`` planner rarefies when ``rarefaction`` is set (``drl-dense``
      never does).

    Time and motion fields (``replan_period_s``, ``robot_speed``) and the sparse graph
    (``k_sparse``, ``sparse_radius``) are read only by the large-scale machinery (continuous
    motion, rarefaction); the small profile's decide-on-arrival simulation ignores them.
    """

    # Profile name, for reports and checkpoints.
    name: str = "small"
    # What the profile's lengths count: "cells" of whatever map it runs on (the small profile:
    # pixels of a Dungeon PNG) or "metres" on cells of ``resolution`` m (the large profile).
    units: str = "cells"
    # Metres per cell on a metric profile (0.4 in the large one); 1 where the units are cells.
    resolution: float = 1.0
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
    # k nearest neighbours of each node in the dense collision-free graph (the node itself
    # included, as in the paper's code).
    k_neighbors: int = 20
    # Neighbours per node in the sparse (rarefied) information graph (the paper: 10).
    k_sparse: int = 10
    # Rarefaction keeps line-of-sight break points at most this far apart (cells): the
    # paper's D_th = 12 m, 0.6 of its 20 m sensor range; the small default keeps that ratio
    # (0.6 * 80 = 48 px), the large profile has 12 m / 0.4 m = 30 cells.
    sparse_radius: float = 48.0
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
    # Utility (a count of frontier blocks) is divided by this in the network features.
    utility_scale: float = 50.0
    # Continuous motion: the planner replans every replan_period_s seconds while the robot
    # drives at robot_speed metres per second (robot_speed / resolution cells per second;
    # in the small profile, whose cells are pixels, that reads as px/s).
    replan_period_s: float = 0.8
    robot_speed: float = 2.0
    # How the profile is run by default: "discrete" (decide on arrival at each neighbour node,
    # the paper's training setting) or "continuous" (drive and replan on a clock, sim/continuous.py).
    motion: str = "discrete"
    # Whether the ``drl`` planner feeds its policy the rarefied graph (graph/rarefaction.py)
    # rather than the dense one.
    rarefaction: bool = False
    # The robot as a disc (metres; 0: a point, the paper's pixel setting). On a metric profile
    # it sets the planning cell (:func:`planning_cell`) and what counts as reachable: the area
    # a disc of this radius can cover (``sensing.reach.disc_reachable``).
    robot_radius: float = 0.0
    # Whether the graph joins what the lattice leaves apart: a lattice node that the robot can
    # reach on the grid but not on the graph (a door or passage off the lattice) gets a chain of
    # anchor nodes through the gap (graph/anchors.py, ``connect_reachable``). Metric profiles.
    connect_gaps: bool = False
    # Metric profiles: the planning cell in metres, or None to choose it from each map and the
    # robot's radius (:meth:`for_map`, :func:`planning_cell`).
    planning_cell: float | None = None

    def __post_init__(self) -> None:
        check_motion(self.motion)
        if self.units not in PROFILE_UNITS:
            raise ValueError(f"units must be one of {', '.join(PROFILE_UNITS)}, got {self.units!r}")
        if self.units == "cells" and self.resolution != 1.0:
            raise ValueError(f"a profile in cells has resolution 1 (its lengths are cells of the map), got "
                             f"{self.resolution!r}; set units='metres' for a profile in metres")
        c = self.planning_cell
        if c is not None and not (isinstance(c, (int, float)) and math.isfinite(c) and c > 0):
            raise ValueError(f"planning_cell must be a finite length > 0 metres (or None: chosen from each map), "
                             f"got {c!r}")

    @property
    def utility_range(self) -> float:
        return self.sensor_range - self.utility_margin

    @property
    def speed_cells(self) -> float:
        """Robot speed in cells per second."""
        return self.robot_speed / self.resolution

    def metres(self, cells: float) -> float:
        """A length in cells, in metres (pixels in the small profile)."""
        return float(cells) * self.resolution

    def with_(self, **changes) -> "SimConfig":
        return replace(self, **changes)

    @property
    def metric(self) -> bool:
        """Whether the profile's lengths are metres on cells of ``resolution`` m (``units``);
        the small profile counts in cells of whatever map it runs on (pixels)."""
        return self.units == "metres"

    def covered(self, known: int, reachable: int) -> bool:
        """The coverage criterion, the one test of done and of success in every loop: ``known``
        of the ``reachable`` free cells are known, and at most ``done_unknown_cells`` are left
        (the paper's pixel criterion) or, where set, the share reaches ``done_explored_ratio``."""
        if self.done_explored_ratio is not None:
            return known / max(1, reachable) >= self.done_explored_ratio
        return reachable - known <= self.done_unknown_cells

    def at_cell(self, cell_m: float) -> "SimConfig":
        """This metric profile on ``cell_m``-metre cells, every length kept in metres.

        The lengths counted in cells (:data:`CELL_LENGTHS`) scale by ``resolution / cell_m``;
        so do the feature scales (a coordinate in cells, a utility in frontier cells per metre
        of frontier with 1-cell frontier blocks), so that the policy reads the same features at
        any cell size, and the ray count (rays stay under half a cell apart at the range). The
        node spacing is rounded to whole cells."""
        if not self.metric:
            raise ValueError(f"the {self.name!r} profile counts in cells (resolution 1), it has no metric cell size")
        if not (math.isfinite(cell_m) and cell_m > 0):
            raise ValueError(f"the planning cell must be a finite length > 0 metres, got {cell_m!r}")
        if abs(cell_m - self.resolution) <= 1e-9 * self.resolution:
            return self
        f = self.resolution / cell_m
        changes: dict = {"resolution": float(cell_m)}
        for key in CELL_LENGTHS:
            value = getattr(self, key)
            if value is None:
                continue
            changes[key] = max(1, int(round(value * f))) if isinstance(value, int) else float(value) * f
        if self.node_spacing is not None:
            # Whole cells: the lattice then keeps its place in metres when a robot's grid grows
            # (the engine aligns its planning frame to it).
            changes["node_spacing"] = float(max(1, round(self.node_spacing * f)))
        changes["num_rays"] = max(self.num_rays, int(math.ceil(self.num_rays * f)))
        return replace(self, **changes)

    def for_map(self, map_resolution: float, map_metric: bool = True) -> "SimConfig":
        """The profile as it runs on a map of ``map_resolution`` m cells: metric profiles plan
        on :func:`planning_cell` of the map and the robot's radius; the small one, or any
        profile on a map in pixels (``map_metric`` False: ``GridMap.metric``), as it is."""
        if not self.metric or not map_metric:
            return self
        if self.planning_cell is not None:
            return self.at_cell(self.planning_cell)
        return self.at_cell(planning_cell(map_resolution, self.robot_radius, self.resolution))

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_profile(cls, name: str, **changes) -> "SimConfig":
        """The named profile (see :func:`profile_names`), with optional field overrides."""
        try:
            base = PROFILES[name]
        except KeyError:
            raise ValueError(
                f"unknown profile {name!r}; choose one of {', '.join(profile_names())}"
            ) from None
        return base.with_(**changes) if changes else base


#: What a profile's lengths count (``SimConfig.units``).
PROFILE_UNITS = ("cells", "metres")

#: SimConfig fields counted in cells of the profile's grid (``SimConfig.at_cell`` rescales them).
CELL_LENGTHS = ("sensor_range", "max_wall_cells", "node_spacing", "sparse_radius", "utility_margin",
                "utility_threshold", "coord_scale", "utility_scale")


def planning_cell(map_resolution: float, robot_radius: float, coarsest: float) -> float:
    """The planning cell (metres) for a map of ``map_resolution`` m cells and a disc robot.

    Planning cells are free only where every map cell they cover is free (a wall never opens)
    and are then inflated by the robot's radius r, so a gap of width w stays open once it
    holds a whole free cell beyond r from both sides; with cells of size c, at the worst
    offset, that needs w >= 2 r + 2 c. At c = 0.4 m and r = 0.2 m that is 1.2 m, and ordinary
    doors (0.8-0.9 m) close; at c = r / 2 it is 3 r = 0.6 m. So: the coarsest whole multiple of
    the map's cell that is at most r / 2 and at most ``coarsest`` (the profile's own cell),
    and never finer than the map's cell (nothing finer is known)."""
    if not (math.isfinite(map_resolution) and map_resolution > 0):
        raise ValueError(f"map resolution must be a finite length > 0 metres, got {map_resolution!r}")
    target = min(float(coarsest), float(robot_radius) / 2.0) if robot_radius > 0 else float(coarsest)
    multiple = max(1, int(math.floor(target / map_resolution + 1e-6)))
    return multiple * float(map_resolution)


SMALL = SimConfig()

# The paper's large-scale simulation (§V-B) on a 0.4 m grid; see the SimConfig docstring for
# the values the paper does not give (frontier block, utility margin/threshold, scales).
LARGE = SimConfig(
    name="large",
    units="metres",
    resolution=0.4,
    sensor_range=50.0,        # 20 m
    node_spacing=5.0,         # 2 m
    k_neighbors=5,            # dense graph
    k_sparse=10,              # sparse graph
    sparse_radius=30.0,       # D_th = 12 m
    frontier_block=1,         # per-cell frontiers (1-cell walls, 1 m doors)
    utility_margin=6.25,      # 2.5 m: utility range 17.5 m
    utility_threshold=2,      # ignore frontiers up to 0.8 m; a 2 m corridor end is 5 cells
    done_explored_ratio=0.99,
    max_steps=4000,
    coord_scale=400.0,        # 640 * 50/80
    utility_scale=125.0,      # 50 * (50/1) / (80/4) frontier blocks per sensor range
    replan_period_s=0.8,
    robot_speed=2.0,          # m/s = 5 cells/s
    motion="continuous",
    rarefaction=True,
    robot_radius=0.2,         # m: sets 0.1 m planning cells on 0.05 m maps (doors stay open)
    connect_gaps=True,
)

PROFILES: dict[str, SimConfig] = {"small": SMALL, "large": LARGE}


def profile_for_map(metric: bool) -> str:
    """The profile a map gets by default: ``small`` (the paper's pixel setting) for maps in
    pixels (``GridMap.metric`` False: Dungeon PNGs, ``generated:SEED``), ``large`` (metric,
    lengths in metres, the planning cell chosen from the map) for every metric map at any
    resolution, 1 m cells included."""
    return "large" if metric else "small"


def default_motion(config: SimConfig) -> str:
    """How ``explore`` and ``benchmark`` run a profile by default: metric profiles through the
    robot engine (:data:`ENGINE_MOTION`, what a robot runs), the pixel profile in its own
    motion (discrete, the paper's Table I)."""
    return ENGINE_MOTION if config.metric else config.motion


def profile_names() -> list[str]:
    """Names accepted by ``--profile`` and :meth:`SimConfig.from_profile`, sorted."""
    return sorted(PROFILES)
