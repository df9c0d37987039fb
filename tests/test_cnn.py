"""The CNN baseline: its observation, its planner, its checkpoints and its training by `train`."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from deepexplore.config import PROFILES
from deepexplore.graph.belief_image import (
    CANDIDATE_FEATURES,
    IMAGE_SIZE,
    MAX_CANDIDATES,
    belief_image_observation,
    windows,
)
from deepexplore.maps import generate_dungeon, load_map
from deepexplore.online.closedloop import run_episode
from deepexplore.planners import make_planner
from deepexplore.planners.cnn import CNNPlanner
from deepexplore.policy.checkpoint import (
    CheckpointError,
    default_policy_path,
    load_checkpoint,
    load_policy,
    policy_checkpoint,
    save_atomic,
)
from deepexplore.policy.cnn import CNNConfig, CNNPolicy, collate_images
from deepexplore.rl.imitation import read_shard
from deepexplore.rl.train import train
from deepexplore.rl.train_config import TrainConfig
from deepexplore.rl.workers import DaggerChooser
from deepexplore.sensing.belief import FREE, OCCUPIED
from deepexplore.sim import Explorer

TINY_CNN = {"channels": 4, "hidden": 8}


def _explored_sim(seed: int = 3, moves: int = 6) -> Explorer:
    sim = Explorer(generate_dungeon(seed), PROFILES["small"])
    planner = make_planner("nearest")
    planner.reset(sim)
    for _ in range(moves):
        sim.move_to(planner.plan(sim))
    return sim


def test_observation_holds_the_belief_and_the_nearest_frontier_nodes():
    sim = _explored_sim()
    dist, _ = sim.graph.shortest_paths(sim.current)
    obs, nodes = belief_image_observation(sim, dist)
    assert obs["local"].shape == obs["global"].shape == (4, IMAGE_SIZE, IMAGE_SIZE)
    assert obs["local"].dtype == np.uint8
    assert obs["cand_features"].shape == (MAX_CANDIDATES, len(CANDIDATE_FEATURES))
    # The candidates are the frontier nodes reachable on the graph, nearest first.
    every = sim.frontier_candidates(np.isfinite(dist))
    assert 0 < len(nodes) <= MAX_CANDIDATES and set(nodes) <= set(every)
    assert np.all(np.diff(dist[nodes]) >= 0)
    assert obs["cand_mask"].sum() == len(nodes) and obs["cand_mask"][: len(nodes)].all()
    # The global image is the whole belief: its free and occupied shares sum to the known cells.
    (_, _, lside), (_, _, gside) = windows(sim.belief.shape, sim.position, sim.config.sensor_range)
    cell_share = (gside // IMAGE_SIZE) ** 2 / 255.0
    assert abs(obs["global"][0].astype(float).sum() * cell_share - (sim.belief == FREE).sum()) < 0.01 * (
        sim.belief == FREE).sum()
    assert abs(obs["global"][1].astype(float).sum() * cell_share - (sim.belief == OCCUPIED).sum()) <= 0.02 * (
        sim.belief == OCCUPIED).sum() + 10
    # The robot is the centre of its local window, and a candidate's grid coordinates are its cell.
    robot = np.argwhere(obs["local"][3] == 255)
    assert len(robot) == 1 and np.all(np.abs(robot[0] - IMAGE_SIZE // 2) <= 1)
    c = nodes[0]
    back = (obs["cand_global"][0] + 1) / 2 * gside + np.array(windows(sim.belief.shape, sim.position, 80.0)[1][:2])
    assert np.allclose(back - 0.5, sim.graph.coords[c], atol=1e-3)
    assert np.allclose(obs["cand_features"][0, 3:5], (sim.graph.coords[c] - np.array(sim.position)) / (lside / 2))


def test_network_scores_candidates_only_and_the_planner_steps_to_its_choice():
    torch.manual_seed(0)
    policy = CNNPolicy(CNNConfig(**TINY_CNN))
    sim = _explored_sim()
    planner = CNNPlanner.from_policy(policy)
    planner.reset(sim)
    dist, _ = sim.graph.shortest_paths(sim.current)
    decision = planner.decide(sim, dist)
    n = int(decision.obs["cand_mask"].sum())
    assert torch.isfinite(decision.logits[:n]).all() and torch.isinf(decision.logits[n:]).all()
    step = planner.plan(sim)
    assert step in set(sim.neighbour_nodes().tolist()) and step != sim.current
    assert planner.goal_node(sim) in set(decision.nodes.tolist())
    # The previous goal is an input: asked again at once, the planner sees it flagged.
    obs, nodes = belief_image_observation(sim, dist, goal=planner.goal_node(sim))
    assert obs["cand_features"][list(nodes).index(planner.goal_node(sim)), 5] == 1.0
    # A batch of observations gives each one's scores.
    other_sim = _explored_sim(seed=5)
    other, _ = belief_image_observation(other_sim, other_sim.graph.shortest_paths(other_sim.current)[0])
    with torch.no_grad():
        both = policy(collate_images([decision.obs, other]))
        alone = policy(collate_images([other]))[0]
    assert torch.allclose(both[0], decision.logits, atol=1e-5) and torch.allclose(both[1], alone, atol=1e-5)


def test_dagger_with_the_teacher_driving_follows_the_teacher_exactly():
    """beta = 1: every decision is the teacher's goal among the candidates, so the CNN planner
    drives utility's own path, and every decision is a sample labelled with the teacher's slot."""
    gridmap = generate_dungeon(21)
    own = run_episode(gridmap, make_planner("utility"), PROFILES["small"])
    chooser = DaggerChooser(make_planner("utility"), beta=1.0, rng=np.random.default_rng(0), tolerance=0.0)
    planner = CNNPlanner.from_policy(CNNPolicy(CNNConfig(**TINY_CNN)), chooser=chooser)
    taught = run_episode(gridmap, planner, PROFILES["small"])
    assert taught.success and own.success
    assert taught.distance_m == pytest.approx(own.distance_m)
    assert len(chooser.samples) == taught.decisions
    for record, label in chooser.samples[:5]:
        assert record["cand_mask"][label]


def test_checkpoints_are_refused_by_the_planner_of_the_other_network(tmp_path):
    cnn = tmp_path / "cnn.pt"
    save_atomic(policy_checkpoint(CNNConfig(**TINY_CNN).to_dict(), CNNPolicy(CNNConfig(**TINY_CNN)).state_dict(),
                                  {}), cnn)
    net, _ = load_policy(cnn, architecture="cnn")
    assert isinstance(net, CNNPolicy)
    with pytest.raises(CheckpointError, match="cnn planner"):
        make_planner(f"drl:checkpoint='{cnn}'")
    with pytest.raises(CheckpointError, match="drl planner"):
        make_planner(f"cnn:checkpoint='{default_policy_path()}'")
    bad = {"architecture": "cnn", "channels": 10**9}
    save_atomic(policy_checkpoint(bad, {}, {}), tmp_path / "huge.pt")
    with pytest.raises(CheckpointError, match="MAX_CNN_SIZES"):
        make_planner(f"cnn:checkpoint='{tmp_path / 'huge.pt'}'")


def test_train_builds_the_cnn_by_imitation_and_its_policy_drives(tmp_path):
    cfg = TrainConfig(run_dir=str(tmp_path / "run"), architecture="cnn", net=TINY_CNN, teacher="utility",
                      dagger_iterations=2, dagger_episodes=1, dagger_updates=3, bc_batch=8, workers=0, eval_maps=1,
                      max_hours=0.2, dagger_max_steps=20)
    run = train(cfg)
    ckpt = load_checkpoint(run / "checkpoint.pt")
    assert ckpt["counters"]["bc_updates"] == 6 and ckpt["net_config"]["architecture"] == "cnn"
    samples = read_shard(run / "dagger_data" / "iter-00000.pt")
    assert samples and samples[0][0]["local"].dtype == np.uint8
    planner = make_planner(f"cnn:checkpoint='{run / 'policy.pt'}'")
    res = run_episode(load_map("generated:3"), planner, PROFILES["small"], max_steps=30)
    assert res.decisions > 0 and res.distance_m > 0


@pytest.mark.parametrize(("changes", "message"), [
    ({"sac_episodes": 5}, "imitation only"),
    ({"teacher": "drl", "dagger_iterations": 1}, "planner's choices"),
    ({"net": {"n_layers": 3}}, "unknown keys"),
    ({"architecture": "resnet"}, "--architecture must be one of"),
])
def test_train_refuses_what_the_cnn_cannot_do(tmp_path, changes, message):
    cfg = TrainConfig(**{"run_dir": str(tmp_path / "run"), "architecture": "cnn", "teacher": "utility", **changes})
    with pytest.raises(ValueError, match=message):
        cfg.validate()


def test_the_shipped_cnn_explores_both_profiles():
    planner = make_planner("cnn")
    assert planner.meta.get("command", "").startswith("deepexplore train --architecture cnn")
    for key in ("data", "training_seconds", "git_revision", "teacher", "selection"):
        assert key in planner.meta, key
    res = run_episode(generate_dungeon(11), planner, PROFILES["small"])
    assert res.success
    office = load_map("office:2:width_m=24,height_m=16,corridors_x=2,corridors_y=1")
    res = run_episode(office, make_planner("cnn"), PROFILES["large"])
    assert res.success


def test_asked_between_nodes_the_planner_keeps_its_goal():
    """The continuous simulator replans on a timer, mid-edge; the CNN decides at nodes only,
    as it was taught, and keeps its goal in between while the goal still sees a frontier."""
    sim = _explored_sim()
    planner = CNNPlanner.from_policy(CNNPolicy(CNNConfig(**TINY_CNN)))
    planner.reset(sim)
    first = planner.plan(sim)
    goal = planner.goal_node(sim)
    sim.at_node = False  # as ContinuousExplorer.at_node reads between nodes
    sim.far_waypoints = True

    def no_decision(*args):
        raise AssertionError("decided between nodes")

    planner.decide = no_decision
    assert planner.plan(sim) == goal and first is not None
    sim.graph.mark_visited(goal)  # the goal sees nothing any more: decide afresh
    with pytest.raises(AssertionError, match="decided between nodes"):
        planner.plan(sim)
