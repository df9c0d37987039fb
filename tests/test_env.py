"""Tests for the Gymnasium environment deepexplore/Dungeon-v0."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import deepexplore  # noqa: F401  (registers the env)
from deepexplore.config import SMALL, SimConfig
from deepexplore.maps import generate_dungeon
from deepexplore.planners import NearestFrontierPlanner
from deepexplore.sim import ExplorationEnv, InvalidActionError

ENV_ID = "deepexplore/Dungeon-v0"


@pytest.fixture(scope="module")
def gridmap():
    return generate_dungeon(1)


def make(gridmap, **kw):
    return gymnasium.make(ENV_ID, gridmap=gridmap, **kw)


def slot_of(obs: dict, node: int) -> int:
    """The action (neighbour slot of the current node) that leads to ``node``."""
    cur = int(obs["current"])
    slots = np.nonzero((obs["neighbors"][cur] == node) & (obs["neighbor_mask"][cur] == 1))[0]
    assert len(slots) == 1, f"node {node} is not a valid neighbour of {cur}"
    return int(slots[0])


def assert_obs_equal(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


# --------------------------------------------------------------------------- API
def test_registered_and_passes_env_checker(gridmap):
    assert ENV_ID in gymnasium.registry
    # check_env steps once with an action drawn from the (unseeded) action space; a slot that
    # is not a neighbour of the start node raises InvalidActionError by design, so the action
    # space is seeded to a draw that is valid. (check_env's own seeded steps need no help.)
    env = make(gridmap).unwrapped
    env.action_space.seed(1)
    check_env(env)
    env = make(gridmap, render_mode="rgb_array").unwrapped
    env.action_space.seed(1)
    check_env(env, skip_render_check=False)


def test_observations_in_space_over_an_episode(gridmap):
    env = make(gridmap)
    obs, info = env.reset(seed=0)
    planner = NearestFrontierPlanner()
    sim = env.unwrapped.sim
    planner.reset(sim)
    assert env.observation_space.contains(obs)
    assert env.action_space == gymnasium.spaces.Discrete(SMALL.k_neighbors)
    for _ in range(200):
        target = planner.plan(sim)
        assert target is not None
        obs, reward, term, trunc, info = env.step(slot_of(obs, target))
        assert env.observation_space.contains(obs)
        n = sim.graph.n
        assert obs["node_mask"][:n].all() and not obs["node_mask"][n:].any()
        assert (obs["node_features"][n:] == 0).all()
        np.testing.assert_array_equal(info["action_mask"], obs["neighbor_mask"][obs["current"]] == 1)
        if term or trunc:
            break
    assert term and info["done"]


def test_invalid_action_raises_clear_error(gridmap):
    env = make(gridmap)
    obs, info = env.reset(seed=0)
    mask = info["action_mask"]
    assert mask.any() and not mask.all()
    bad = int(np.nonzero(~mask)[0][0])
    with pytest.raises(InvalidActionError, match=rf"action {bad} is not a valid neighbour slot") as exc:
        env.step(bad)
    assert "valid:" in str(exc.value)
    valid = np.nonzero(mask)[0].tolist()
    assert str(valid) in str(exc.value)
    assert isinstance(exc.value, ValueError)
    for a in (SMALL.k_neighbors, -1, 10**6):
        with pytest.raises(InvalidActionError):
            env.step(a)
    # The failed steps changed nothing.
    obs2, *_ = env.step(int(np.nonzero(mask)[0][0]))
    assert env.unwrapped.sim.steps == 1


def test_step_before_reset(gridmap):
    env = make(gridmap).unwrapped
    with pytest.raises(RuntimeError, match="reset"):
        env.step(0)


def test_seeded_reset_is_deterministic(gridmap):
    env = make(gridmap)
    a, _ = env.reset(seed=3)
    rng = np.random.default_rng(0)
    for _ in range(5):  # walk away, then reset again
        mask = env.unwrapped.sim.observation()["neighbor_mask"][env.unwrapped.sim.current]
        env.step(int(rng.choice(np.nonzero(mask)[0][1:])))
    b, _ = env.reset(seed=3)
    assert_obs_equal(a, b)
    c, _ = make(gridmap).reset(seed=3)
    assert_obs_equal(a, c)


def test_seeded_reset_with_generated_maps():
    # Without a fixed map, the seed picks the generated map: same seed, same map and obs.
    o1, i1 = gymnasium.make(ENV_ID).reset(seed=11)
    o2, i2 = gymnasium.make(ENV_ID).reset(seed=11)
    assert_obs_equal(o1, o2)
    o3, _ = gymnasium.make(ENV_ID).reset(seed=12)
    assert not np.array_equal(o1["node_features"], o3["node_features"])


def test_reset_restores_initial_state(gridmap):
    env = make(gridmap)
    obs, info = env.reset(seed=0)
    assert info["steps"] == 0 and info["distance"] == 0.0
    env.step(int(np.nonzero(info["action_mask"])[0][-1]))
    obs, info = env.reset()
    assert info["steps"] == 0 and info["distance"] == 0.0
    assert obs["node_features"][:, 3].sum() == 1  # only the start is visited


# --------------------------------------------------------------------------- reward
def test_reward_matches_info_deltas(gridmap):
    env = make(gridmap, max_steps=256)
    obs, info = env.reset(seed=0)
    sim = env.unwrapped.sim
    planner = NearestFrontierPlanner()
    planner.reset(sim)
    total_observed = 0
    for step in range(256):
        frontier_before = sim.frontiers.frontier.copy()
        pos_before = sim.position
        dist_before = info["distance"]
        target = planner.plan(sim)
        obs, reward, term, trunc, info = env.step(slot_of(obs, target))
        observed = int((frontier_before & ~sim.frontiers.frontier).sum())
        total_observed += observed
        distance = info["distance"] - dist_before
        assert distance == pytest.approx(np.hypot(sim.position[0] - pos_before[0], sim.position[1] - pos_before[1]))
        expected = -distance / 64 + observed / 50 + (20.0 if term else 0.0)
        assert reward == pytest.approx(expected, abs=1e-9), f"step {step}"
        if term or trunc:
            break
    assert term and not trunc
    assert info["done"]
    assert total_observed > 50


def test_reward_scales_are_parameters(gridmap):
    env = make(gridmap, reward_distance_scale=1.0, reward_frontier_scale=0.0, reward_finish=0.0)
    obs, info = env.reset(seed=0)
    a = int(np.nonzero(info["action_mask"])[0][-1])
    _, reward, *_rest, info2 = env.step(a)
    assert reward == pytest.approx(-(info2["distance"] - info["distance"]))
    assert reward < 0


# --------------------------------------------------------------------------- render, critic, truncation
def test_render_rgb_array(gridmap):
    env = make(gridmap, render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (gridmap.height, gridmap.width, 3)
    assert frame.dtype == np.uint8
    # Unknown (grey), free (white) and the robot (red) all appear.
    flat = frame.reshape(-1, 3)
    colours = {tuple(c) for c in np.unique(flat, axis=0).tolist()}
    assert (128, 128, 128) in colours and (255, 255, 255) in colours
    first = frame.copy()
    info = env.reset(seed=0)[1]
    env.step(int(np.nonzero(info["action_mask"])[0][-1]))
    assert not np.array_equal(env.render(), first)
    plain = make(gridmap).unwrapped  # no render mode: render() draws nothing
    plain.reset(seed=0)
    assert plain.render() is None
    with pytest.raises(ValueError, match="render_mode"):
        ExplorationEnv(gridmap=gridmap, render_mode="ansi")


def test_critic_observation(gridmap):
    env = make(gridmap)
    obs, info = env.reset(seed=0)
    sim = env.unwrapped.sim
    rng = np.random.default_rng(1)
    for _step in range(6):
        crit = info["critic_observation"]
        gt = sim.ground_truth.graph
        feats = crit["node_features"]
        assert feats.shape == (gt.n, 4)
        assert gt.n > sim.graph.n
        explored = feats[:, 3] == 1
        assert explored.sum() == sim.graph.n
        assert (feats[~explored, 2] == -1).all()
        assert (feats[explored, 2] >= 0).all()
        g = sim.graph
        gt_idx = gt.graph.index_of_key[g.keys[: g.n]]
        np.testing.assert_allclose(feats[gt_idx, 2], g.utility[: g.n] / 50)
        np.testing.assert_allclose(feats[:, :2], gt.graph.coords[: gt.n] / 640)
        assert tuple(gt.graph.coords[crit["current"]]) == sim.position
        cur = int(obs["current"])
        for slot in np.nonzero(crit["action_mask"])[0]:
            node = obs["neighbors"][cur, slot]
            assert tuple(gt.graph.coords[crit["action_nodes"][slot]]) == tuple(g.coords[node])
        valid = np.nonzero(info["action_mask"])[0]
        obs, _, term, trunc, info = env.step(int(rng.choice(valid[1:])))
    assert "critic_observation" not in make(gridmap, critic_info=False).reset(seed=0)[1]


@pytest.mark.parametrize("max_steps", [1, 4])
def test_truncates_at_max_steps(gridmap, max_steps):
    env = make(gridmap, max_steps=max_steps)
    obs, info = env.reset(seed=0)
    rng = np.random.default_rng(0)
    for step in range(1, max_steps + 1):
        valid = np.nonzero(info["action_mask"])[0]
        obs, reward, term, trunc, info = env.step(int(rng.choice(valid[1:])))
        assert not term
        assert trunc == (step == max_steps)
    assert info["steps"] == max_steps


def test_other_map_size_and_config():
    gm = generate_dungeon(2, width=400, height=304, room_count=(4, 6))
    cfg = SimConfig(node_spacing=12, k_neighbors=8, sensor_range=50.0)
    env = make(gm, config=cfg)
    env.unwrapped.action_space.seed(1)
    check_env(env.unwrapped)
    obs, _ = env.reset(seed=0)
    assert obs["neighbors"].shape[1] == 8
    assert env.action_space.n == 8
    # 400 / 12 by 304 / 12 lattice points, as many anchors, plus the start
    assert obs["node_features"].shape[0] == env.unwrapped.max_nodes == 2 * 33 * 25 + 1
    # A map of another size than the space was built for is refused with a clear message.
    env2 = gymnasium.make(ENV_ID)
    with pytest.raises(ValueError, match="map_shape"):
        env2.reset(seed=0, options={"gridmap": gm})
