"""Rollout planner: policy improvement over a base planner (utility, or a trained policy) by
simulated rollouts."""

from __future__ import annotations

import pytest

from deepexplore.maps import generate_dungeon
from deepexplore.planners import make_planner
from deepexplore.sim import Explorer
from deepexplore.sim.episode import run_discrete_episode


def _small(seed: int):
    return generate_dungeon(seed, width=320, height=240, block=16, room_count=(3, 4))


def test_one_candidate_is_the_utility_planner() -> None:
    a = run_discrete_episode(Explorer(_small(1)), make_planner("utility:potential_scale=1.0"))
    b = run_discrete_episode(Explorer(_small(1)), make_planner("rollout:candidates=1"))
    assert a.trajectory == b.trajectory and a.distance_cells == b.distance_cells


@pytest.mark.parametrize("seed", [1, 2])
def test_rollouts_shorten_the_base_planners_path(seed) -> None:
    base = run_discrete_episode(Explorer(_small(seed)), make_planner("utility:potential_scale=1.0"))
    planner = make_planner("rollout:candidates=3")
    improved = run_discrete_episode(Explorer(_small(seed)), planner)
    assert improved.success and base.success
    assert planner.rollouts > 0
    # Each decision keeps the base planner's own step unless a rollout of another one is
    # strictly shorter, so the episode should not get longer (deterministic maps).
    assert improved.distance_cells <= base.distance_cells + 1e-9


POLICY_BASE = "base='drl:checkpoint=compact'"


def test_one_candidate_is_the_policy_base() -> None:
    a = run_discrete_episode(Explorer(_small(1)), make_planner("drl:checkpoint=compact"))
    planner = make_planner(f"rollout:candidates=1,{POLICY_BASE}")
    b = run_discrete_episode(Explorer(_small(1)), planner)
    assert planner.rollouts == 0
    assert a.trajectory == b.trajectory and a.distance_cells == b.distance_cells


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_rollouts_shorten_the_policy_bases_path(seed) -> None:
    """Every rollout continues a copy of the policy planner with its whole state (commitment,
    loop guard), so the rollout planner is exactly one step of policy improvement: never longer
    than its deterministic base."""
    base = run_discrete_episode(Explorer(_small(seed)), make_planner("drl:checkpoint=compact"))
    planner = make_planner(f"rollout:candidates=3,{POLICY_BASE}")
    improved = run_discrete_episode(Explorer(_small(seed)), planner)
    assert improved.success and base.success
    assert planner.rollouts > 0
    assert improved.distance_cells <= base.distance_cells + 1e-9


def test_release_makes_a_policy_base_decide_afresh() -> None:
    sim = Explorer(_small(1))
    sim.reset()
    planner = make_planner(f"rollout:candidates=2,{POLICY_BASE}")
    planner.reset(sim)
    assert planner.plan(sim) is not None
    assert planner.goal_node(sim) is not None  # the waypoint the policy committed to
    planner.release()
    assert planner.goal_node(sim) is None


def test_bad_settings_are_refused() -> None:
    with pytest.raises(ValueError, match="candidates must be >= 1"):
        make_planner("rollout:candidates=0")
    with pytest.raises(ValueError, match="itself a rollout planner"):
        make_planner("rollout:base=rollout")
    with pytest.raises(ValueError, match="neither ranks goals.*base=utility"):
        make_planner("rollout:base=nearest")


def test_continuous_motion_and_the_engine_are_refused_before_any_episode() -> None:
    from deepexplore.bench.runner import run_benchmark
    from deepexplore.config import LARGE
    with pytest.raises(ValueError, match="rollout.*only in discrete motion.*--motion discrete"):
        run_benchmark(["nearest", "rollout"], ["office:100"], config=LARGE, motion="continuous", progress=False)
    # The large profile's default motion is the robot engine, which has no ground truth.
    with pytest.raises(ValueError, match="rollout read.*the ground truth"):
        run_benchmark(["nearest", "rollout"], ["office:100"], config=LARGE, progress=False)


def test_a_dagger_teacher_labels_afresh_where_the_student_went_its_own_way() -> None:
    """A policy-based rollout teacher keeps its waypoint between its own decisions; asked by
    DAgger at a state the student reached by another step, it must decide from there, not
    continue towards the waypoint it chose at the state before."""
    import numpy as np

    from deepexplore.rl.workers import DaggerChooser

    start = Explorer(_small(4))
    start.reset()
    teacher = make_planner(f"rollout:candidates=1,{POLICY_BASE}")
    student = make_planner("drl:checkpoint=compact")
    fresh = make_planner("drl:checkpoint=compact")
    for away in start.neighbour_nodes():
        sim = Explorer(_small(4))
        sim.reset()
        chooser = DaggerChooser(teacher, beta=0.0, rng=np.random.default_rng(0), tolerance=0.0)
        chooser.reset(sim)
        if int(away) in (teacher.plan(sim), sim.current):
            continue
        sim.move_to(int(away))
        student.reset(sim)
        decision = student.decide(sim)
        fresh.reset(sim)
        assert decision.node(chooser.label(sim, decision)) == fresh.plan(sim)


def test_the_improved_policy_keeps_near_ties_and_moves_mass_to_clearly_shorter_slots() -> None:
    import numpy as np
    import torch

    from deepexplore.planners.rollout import improved_policy

    logits = torch.tensor([2.0, 1.0, 0.0, float("-inf")])
    base = torch.softmax(logits, -1).numpy()
    same = improved_policy(logits, [0, 1, 2], [500.0, 500.0, 500.0], temperature=10.0)
    assert np.allclose(same, base, atol=1e-6) and same[3] == 0
    # Slot 1 is 30 cells shorter than slot 0: three temperatures, so it takes the lead.
    better = improved_policy(logits, [0, 1], [530.0, 500.0], temperature=10.0)
    assert better.argmax() == 1 and np.isclose(better.sum(), 1.0) and better[3] == 0
    # A slot not rolled out counts as the longest measured one.
    assert np.isclose(better[2] / better[0], base[2] / base[0])
    # Colder, the target follows the rollouts alone.
    assert improved_policy(logits, [0, 1], [530.0, 500.0], temperature=0.1)[1] > 0.999


def test_a_policy_based_rollout_teacher_gives_dagger_soft_targets() -> None:
    import numpy as np

    from deepexplore.rl.workers import DaggerChooser

    sim = Explorer(_small(2))
    sim.reset()
    teacher = make_planner(f"rollout:candidates=3,{POLICY_BASE}")
    chooser = DaggerChooser(teacher, beta=0.0, rng=np.random.default_rng(0), tolerance=0.0)
    student = make_planner("drl:checkpoint=compact")
    student.chooser = chooser
    run_discrete_episode(sim, student)
    assert chooser.samples and all(len(sample) == 3 for sample in chooser.samples)
    for obs, label, probs in chooser.samples:
        # The label is the rollouts' pick; the target may still prefer a near-tied slot the
        # base ranked higher (within a few temperatures), so the label need only carry mass.
        assert np.isclose(probs.sum(), 1.0) and probs[label] > 0
        assert probs.shape == (obs["neighbors"].shape[1],)
    # Soft where the rollouts graded the slots: not every target is one-hot.
    assert any(probs.max() < 0.99 for _, _, probs in chooser.samples)
