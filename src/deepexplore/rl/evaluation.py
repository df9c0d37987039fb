"""Training's greedy evaluation: episodes of the actor, and of a baseline planner, on held-out maps,
played as the benchmark plays them (``online.closedloop.run_episode``)."""

from __future__ import annotations

import numpy as np

from deepexplore.config import PROFILES
from deepexplore.maps import load_map
from deepexplore.online.closedloop import run_episode
from deepexplore.planners import make_planner
from deepexplore.rl.workers import planner_for
from deepexplore.sim.episode import EpisodeResult


def _episode(spec: str, profile: str, planner, motion: str | None = None) -> EpisodeResult:
    """One episode of ``planner`` on ``spec`` as the benchmark plays it (``motion`` default: the
    profile's, the robot engine on the large profile)."""
    return run_episode(load_map(spec), planner, PROFILES[profile], motion)


def evaluate(actor, specs: list[str], profile: str, motion: str | None = None) -> dict[str, float]:
    """Greedy episodes of ``actor`` on ``specs`` (the same DRL planner users get) in ``motion``
    (default: the profile's); distances in metres (pixels on the small maps)."""
    planner = planner_for(actor)
    was_training = actor.training
    actor.eval()
    res = [_episode(s, profile, planner, motion) for s in specs]
    actor.train(was_training)
    return {"distance": float(np.mean([r.distance_m for r in res])),
            "success": float(np.mean([r.success for r in res])),
            "explored": float(np.mean([r.explored for r in res])),
            "steps": float(np.mean([r.decisions for r in res])),
            "per_map": [r.distance_m for r in res]}


def baseline_distances(specs: list[str], profile: str, planner: str = "nearest",
                       motion: str | None = None) -> list[float]:
    return [_episode(s, profile, make_planner(planner), motion).distance_m for s in specs]
