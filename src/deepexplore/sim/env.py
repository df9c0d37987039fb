"""Gymnasium environment: exploration as sequential decisions on the informative graph."""

from __future__ import annotations

import os
from typing import Any, Callable

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from deepexplore.config import SMALL, SimConfig
from deepexplore.graph.informative import NODE_FEATURES, PATH_DISTANCE_CAP
from deepexplore.graph.lattice import lattice_axes
from deepexplore.maps.catalog import load_map
from deepexplore.maps.generator import generate_dungeon
from deepexplore.maps.gridmap import GridMap
from deepexplore.sim.explorer import Explorer
from deepexplore.sim.stepper import Stepper
from deepexplore.viz import render_frame


class InvalidActionError(ValueError):
    """An action that is not a valid neighbour slot of the robot's node."""


class ExplorationEnv(gym.Env):
    """Explore one map per episode; the action picks a neighbour of the robot's node.

    Observation: the informative graph as fixed-size padded arrays (see ``observation_space``).
    Action: ``Discrete(K)``, an index into ``neighbors[current]``; slots with
    ``neighbor_mask[current] == False`` are invalid and raise ``InvalidActionError``. Where
    anchor nodes were laid (large profile), a node's reverse anchor edges can take slots past
    K: ``info["compact_observation"]`` holds every slot and ``step`` accepts them, and
    :meth:`decide` gives the action that the benchmark's decision path takes.
    Reward (paper §IV-C): ``-distance * a + observed_frontiers * b``, plus ``r_f`` when the
    coverage criterion is met. ``terminated`` follows the episode core's end rule
    (:class:`~deepexplore.sim.stepper.Stepper`, as the benchmark's episodes): covered, or
    nothing left that the robot can reach (no node sees a frontier and the rescue anchors
    none); ``truncated`` is the ``max_steps`` budget. ``info["critic_observation"]`` is the ground-truth graph for the
    privileged critic (set ``critic_info=False`` to skip building it).

    Maps: ``map_sampler(rng) -> GridMap`` draws a map per episode, or ``gridmap`` fixes one;
    by default generated Dungeon maps with seeds drawn from the env's RNG.
    ``reset(options={"gridmap": ...})`` plays one episode on a given map: a ``GridMap`` or a
    map spec (``"generated:3"``, a file path; see :func:`~deepexplore.maps.catalog.load_map`).

    Actions are whole numbers (Python or numpy integers); floats, strings and bools are
    refused with ``InvalidActionError`` rather than truncated to a slot (``0.9`` would be
    "stay"). After an episode ends (``terminated`` or ``truncated``), ``step`` raises until
    ``reset`` is called: gymnasium leaves that case undefined, and stepping on would pay the
    finish reward again on every step.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(
        self,
        gridmap: GridMap | None = None,
        map_sampler: Callable[[np.random.Generator], GridMap] | None = None,
        config: SimConfig = SMALL,
        render_mode: str | None = None,
        max_steps: int = 128,
        reward_distance_scale: float = 1 / 64,
        reward_frontier_scale: float = 1 / 50,
        reward_finish: float = 20.0,
        critic_info: bool = True,
        map_shape: tuple[int, int] = (480, 640),
    ) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']} or None, got {render_mode!r}")
        if gridmap is not None and map_sampler is not None:
            raise ValueError("give either gridmap or map_sampler, not both")
        self.config = config
        self.render_mode = render_mode
        self.max_steps = int(max_steps)
        self.reward_distance_scale = reward_distance_scale
        self.reward_frontier_scale = reward_frontier_scale
        self.reward_finish = reward_finish
        self.critic_info = critic_info
        self._fixed_map = gridmap
        self._map_sampler = map_sampler
        if gridmap is None and map_sampler is None:
            self._map_sampler = _generated_sampler
        # The observation space is sized for one map shape: the fixed map's, or the
        # generator's default 640 x 480 (override with map_shape for other samplers).
        shape = gridmap.shape if gridmap is not None else tuple(map_shape)
        self._space_shape = shape
        self.sim: Explorer | None = None
        self._episode_over = False
        k = config.k_neighbors
        # Room for the whole lattice, the start node and as many anchor nodes as lattice points
        # (the rescue and the gap joiner lay a few to a door or a missed frontier).
        xs, ys = lattice_axes(shape, config)
        self.max_nodes = 2 * len(xs) * len(ys) + 1
        n = self.max_nodes
        # Utility can count at most every frontier block in the utility disc.
        max_util = np.pi * (config.utility_range / config.frontier_block + 1) ** 2 / config.utility_scale
        high = np.array([shape[1] / config.coord_scale, shape[0] / config.coord_scale, max_util, 1.0,
                         PATH_DISTANCE_CAP, PATH_DISTANCE_CAP], dtype=np.float32)
        low = np.zeros(len(NODE_FEATURES), np.float32)
        low[NODE_FEATURES.index("frontier_cost_to_go")] = -PATH_DISTANCE_CAP
        self.observation_space = spaces.Dict({
            "node_features": spaces.Box(np.tile(low, (n, 1)), np.tile(high, (n, 1)), dtype=np.float32),
            "node_mask": spaces.MultiBinary(n),
            "neighbors": spaces.Box(0, n - 1, shape=(n, k), dtype=np.int64),
            "neighbor_mask": spaces.MultiBinary([n, k]),
            "current": spaces.Discrete(n),
        })
        self.action_space = spaces.Discrete(k)

    def observe(self) -> tuple[dict, dict]:
        """``(observation, info)`` of the state as it stands (what ``reset`` and ``step`` return)."""
        sim = self.sim
        compact = sim.observation()
        info: dict[str, Any] = {
            "distance": sim.travel_distance,
            "explored": sim.explored_ratio,
            "steps": sim.steps,
            "done": sim.done,
            "action_mask": compact["neighbor_mask"][sim.current].copy(),
            "compact_observation": compact,
        }
        if self.critic_info:
            info["critic_observation"] = sim.critic_observation(compact)
        obs = compact.pad(self.max_nodes).as_dict()
        k = self.action_space.n
        # The graph's rows grow past k slots only for reverse anchor edges (LatticeGraph.
        # neighbour_arrays); the fixed-size space holds the first k, the compact one them all.
        obs["neighbors"], obs["neighbor_mask"] = obs["neighbors"][:, :k], obs["neighbor_mask"][:, :k]
        obs["node_mask"] = obs["node_mask"].astype(np.int8)  # the gym space's MultiBinary dtype
        obs["neighbor_mask"] = obs["neighbor_mask"].astype(np.int8)
        return obs, info

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = options or {}
        gridmap = _option_map(options.get("gridmap")) or self._fixed_map
        if gridmap is None:
            gridmap = self._map_sampler(self.np_random)
        self._episode_over = False
        if self.sim is not None and self.sim.map is gridmap:
            self.sim.reset()
        else:
            if gridmap.shape != self._space_shape:
                h, w = self._space_shape
                raise ValueError(
                    f"map {gridmap.name!r} is {gridmap.width} x {gridmap.height} cells, but this env's "
                    f"observation space was sized for {w} x {h}; pass map_shape=(height, width)")
            self.sim = Explorer(gridmap, self.config)
        self._stepper = Stepper(self.sim, max_steps=self.max_steps)
        return self.observe()

    @property
    def decisions(self) -> tuple[int, int]:
        """(decisions, fallback decisions) that :meth:`decide` made this episode: as the
        benchmark's records count them (the rescue's are fallbacks)."""
        return self._stepper.decisions, self._stepper.fallback_decisions

    def step(self, action):
        if self.sim is None:
            raise RuntimeError("call reset() before step()")
        if self._episode_over:
            raise RuntimeError("the episode is over (terminated or truncated); call reset() before step()")
        sim = self.sim
        a = _action_index(action)
        neighbors, mask = sim.graph.neighbour_arrays()
        if not (0 <= a < mask.shape[1]) or not mask[sim.current, a]:
            valid = np.nonzero(mask[sim.current])[0].tolist()
            raise InvalidActionError(f"action {a} is not a valid neighbour slot of node {sim.current}; valid: {valid}")
        result = self._stepper.advance(int(neighbors[sim.current, a]))
        # The episode core's end rule (sim/stepper.py): over once covered, or once nothing the
        # robot can reach is left to see; the finish reward is for coverage alone.
        terminated = sim.done or not self._stepper.targets_left()
        reward = -result.distance * self.reward_distance_scale + result.observed_frontiers * self.reward_frontier_scale
        if sim.done:
            reward += self.reward_finish
        truncated = not terminated and self._stepper.end_reason() == "max_steps"
        self._episode_over = terminated or truncated
        obs, info = self.observe()
        return obs, float(reward), bool(terminated), bool(truncated), info

    def decide(self, planner) -> int | None:
        """The action that ``planner`` takes here by the episode core's decision path
        (:meth:`~deepexplore.sim.stepper.Stepper.choose`, as in every benchmark episode: the
        planner, then the rescue's anchors), or None when nothing the robot can reach is left
        (the episode is then over as ``"no_target"``). A rescue adds anchor nodes, so the
        observation from before the call may lack the action's slot: call :meth:`observe` again
        when ``sim.graph.n`` grew."""
        if self.sim is None:
            raise RuntimeError("call reset() before decide()")
        self._stepper.planner = planner
        node = self._stepper.choose()
        if node is None:  # the end rule's "no_target"
            self._episode_over = True
            return None
        neighbors, mask = self.sim.graph.neighbour_arrays()
        slots = np.flatnonzero(mask[self.sim.current] & (neighbors[self.sim.current] == node))
        if not len(slots):  # only a row with more reverse anchor edges than slots
            raise InvalidActionError(f"the decision path moves to node {node}, which holds no neighbour slot of "
                                     f"node {self.sim.current}")
        return int(slots[0])

    def render(self):
        if self.render_mode != "rgb_array" or self.sim is None:
            return None
        return render_frame(self.sim)


def _action_index(action: Any) -> int:
    """A slot index from an integer action (Python, numpy, or a 0-d integer array)."""
    value = action.item() if isinstance(action, np.ndarray) and action.ndim == 0 else action
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise InvalidActionError(f"action {action!r} ({type(action).__name__}) is not a slot index; "
                                 "give a whole number (int or numpy integer), e.g. env.step(3)")
    return int(value)


def _option_map(value: Any) -> GridMap | None:
    """``reset(options={"gridmap": ...})``: a GridMap, a map spec string or path, or None."""
    if value is None or isinstance(value, GridMap):
        return value
    if isinstance(value, (str, os.PathLike)):
        return load_map(value)
    raise TypeError(f"options['gridmap'] must be a GridMap or a map spec (e.g. 'generated:3', a .png or .yaml "
                    f"path), not {type(value).__name__}")


def _generated_sampler(rng: np.random.Generator) -> GridMap:
    return generate_dungeon(int(rng.integers(0, 2**31 - 1)))
