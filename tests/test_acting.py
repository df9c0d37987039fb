"""Training rolls out the planner that ships: DAgger and SAC rollouts act through
``DRLPlanner.plan`` and its rules, in the same episode loop as the benchmark."""

from __future__ import annotations

import numpy as np
import pytest

from deepexplore.bench import run_benchmark
from deepexplore.config import SMALL
from deepexplore.maps import load_map
from deepexplore.policy.checkpoint import POLICY_FORMAT, default_policy_path, load_checkpoint
from deepexplore.rl.workers import RolloutWorker

MAP = "generated:5"


class OneMap:
    """A map pool of one map (``MapPool("generated")`` draws a random seed)."""

    def specs(self) -> list[str]:
        return [MAP]

    def sample(self, rng, specs=None):
        return load_map(MAP)


@pytest.fixture(scope="module")
def shipped():
    if not default_policy_path().is_file():
        pytest.skip("no shipped model")
    return load_checkpoint(default_policy_path(), POLICY_FORMAT)


def _worker(ckpt, teacher: str | None, max_steps: int) -> RolloutWorker:
    worker = RolloutWorker(OneMap(), SMALL, ckpt["net_config"], teacher, seed=0, max_steps=max_steps)
    worker.set_weights(ckpt["policy"], version=0)
    return worker


def test_dagger_rollout_takes_the_benchmarks_actions(shipped):
    """With beta = 0 (the policy always acts) a DAgger rollout is the benchmark's episode of the
    same model at fp32 on the same map: the same path, to the hundredth of a cell."""
    worker = _worker(shipped, "nearest", SMALL.max_steps)
    episode = worker.dagger_episode(beta=0.0)
    [record] = run_benchmark(["drl:precision=fp32"], [MAP], progress=False)
    assert episode["success"] and record["success"]
    assert round(episode["distance"], 2) == record["distance"]
    assert episode["explored"] == pytest.approx(record["explored"], abs=1e-5)
    # Every fresh decision was labelled by the teacher: one sample per policy decision.
    assert 0 < len(episode["samples"]) <= episode["steps"]
    for obs, label in episode["samples"]:
        cur = int(obs["current"])
        assert obs["neighbor_mask"][cur, label] and obs["neighbors"][cur, label] != cur  # never "stay"


def test_dagger_rollout_follows_the_teacher_when_beta_is_one(shipped):
    """beta = 1 acts on the teacher's labels: the path differs from the policy's own."""
    worker = _worker(shipped, "nearest", SMALL.max_steps)
    own = worker.dagger_episode(beta=0.0)["distance"]
    led = worker.dagger_episode(beta=1.0)
    assert led["success"] and led["samples"]
    assert led["distance"] != own


def test_sac_rollout_acts_by_the_planners_rules(shipped):
    """A SAC episode samples the planner's slots: every action is a valid move, never "stay"."""
    worker = _worker(shipped, None, 40)
    episode = worker.sac_episode("ground_truth")
    assert episode["transitions"]
    for t in episode["transitions"]:
        obs, slot = t["obs"], t["action"]
        cur = int(obs["current"])
        assert obs["neighbor_mask"][cur, slot] and obs["neighbors"][cur, slot] != cur
    assert np.isfinite(episode["return"])
    # Its decisions are the benchmark's decision path's, counted as the records count them:
    # one per move, and the last that found nothing when the episode ended that way.
    moves = len(episode["transitions"])
    assert moves <= episode["decisions"] <= moves + 1 and 0 <= episode["fallback_decisions"] <= moves
