"""The episode core (sim/stepper.py): one decision path, one end rule, one success test."""

from __future__ import annotations

import numpy as np
import pytest

from deepexplore.config import LARGE, SMALL
from deepexplore.maps import generate_dungeon
from deepexplore.maps.gridmap import GridMap
from deepexplore.planners import make_planner
from deepexplore.sim import ExplorationEnv
from deepexplore.sim.episode import play_episode
from deepexplore.sim.explorer import Explorer
from deepexplore.sim.stepper import Stepper, decide
from test_anchors import two_rooms


class NeverPlans:
    """A planner that never finds anything: every move is the rescue's."""

    name = "never"

    def reset(self, sim) -> None:
        pass

    def plan(self, sim):
        return None


def test_decide_asks_the_planner_then_rescues_then_asks_again():
    calls: list[str] = []

    def ask_after_rescue():
        calls.append("ask")
        return 7 if "rescue" in calls else None

    def rescue():
        calls.append("rescue")
        return 3

    assert decide(lambda: 5, rescue) == (5, "planner") and calls == []
    assert decide(ask_after_rescue, rescue) == (7, "planner")
    assert calls == ["ask", "rescue", "ask"]
    assert decide(lambda: None, rescue) == (3, "rescue")
    assert decide(lambda: None, lambda: None) == (None, "none")


def test_the_rescue_alone_explores_two_rooms_and_every_decision_is_counted_as_a_fallback():
    sim = Explorer(two_rooms(), LARGE.with_(connect_gaps=False))
    stepper = Stepper(sim, NeverPlans())
    assert stepper.run() == "done" and sim.done
    assert stepper.fallback_decisions == stepper.decisions == sim.steps > 0
    assert sim.anchor_rescues == sim.steps


def test_the_benchmark_loop_is_the_stepper():
    """run_discrete_episode counts what the stepper counts, and ends by its rule."""
    gridmap = generate_dungeon(3)
    result = play_episode(Explorer(gridmap, SMALL), make_planner("nearest"), fallback=make_planner("nearest"))
    sim = Explorer(gridmap, SMALL)
    planner = make_planner("nearest")
    planner.reset(sim)
    stepper = Stepper(sim, planner)
    assert stepper.run() == result.end_reason == "done"
    assert (sim.steps, stepper.decisions, stepper.fallback_decisions) == (
        result.steps, result.decisions, result.fallback_decisions)
    assert sim.travel_distance == pytest.approx(result.distance_cells, abs=1e-9)


def test_max_steps_ends_the_episode_before_another_decision():
    sim = Explorer(generate_dungeon(3), SMALL)
    planner = make_planner("nearest")
    planner.reset(sim)
    stepper = Stepper(sim, planner, max_steps=4)
    assert stepper.run() == "max_steps" and sim.steps == 4 and not sim.done


def one_room() -> GridMap:
    """A 40 x 30 room that the first scan sees whole."""
    free = np.zeros((30, 40), dtype=bool)
    free[1:29, 1:39] = True
    return GridMap(free, (20, 15), name="one-room")


def _first_slot(obs: dict) -> int:
    return int(np.nonzero(obs["neighbor_mask"][int(obs["current"])])[0][1])


def test_env_ends_when_nothing_is_left_and_pays_the_finish_reward_for_coverage_alone():
    room = one_room()
    # A criterion no episode meets (more known cells than exist): the episode ends when nothing
    # reachable is left to see, terminated, without the finish reward.
    env = ExplorationEnv(gridmap=room, config=SMALL.with_(done_unknown_cells=-1), critic_info=False)
    obs, _ = env.reset(seed=0)
    _, reward, terminated, truncated, _ = env.step(_first_slot(obs))
    assert terminated and not truncated and not env.sim.done
    assert reward < 0, "no finish reward without coverage"
    # With the paper's criterion the same move ends covered, and pays it.
    env = ExplorationEnv(gridmap=room, config=SMALL, critic_info=False)
    obs, _ = env.reset(seed=0)
    _, reward, terminated, truncated, _ = env.step(_first_slot(obs))
    assert terminated and env.sim.done and reward > env.reward_finish / 2


def test_env_truncates_at_the_budget_by_the_same_rule():
    env = ExplorationEnv(gridmap=generate_dungeon(3), config=SMALL, max_steps=3, critic_info=False)
    obs, _ = env.reset(seed=0)
    terminated = truncated = False
    while not (terminated or truncated):
        obs, _, terminated, truncated, _ = env.step(_first_slot(obs))
    assert truncated and not terminated and env.sim.steps == 3


def test_env_decides_by_the_benchmarks_decision_path_and_every_rescue_move_is_a_slot():
    """``ExplorationEnv.decide`` (SAC's rollouts) takes the stepper's decisions: with a planner
    that never plans, every move is the rescue's, through anchors past the lattice's slots, and
    the episode is the discrete benchmark's to the cell."""
    config = LARGE.with_(connect_gaps=False)
    env = ExplorationEnv(gridmap=two_rooms(), config=config, critic_info=True)
    _, info = env.reset(seed=0)
    terminated = truncated = False
    past_k = 0
    while not (terminated or truncated):
        nodes = env.sim.graph.n
        slot = env.decide(NeverPlans())
        assert slot is not None
        if env.sim.graph.n != nodes:
            _, info = env.observe()
        obs = info["compact_observation"]
        assert obs["neighbor_mask"][obs["current"], slot]
        assert info["critic_observation"]["action_mask"][slot]
        past_k += slot >= config.k_neighbors
        _, _, terminated, truncated, info = env.step(slot)
    assert terminated and env.sim.done
    assert past_k > 0, "the two rooms should need a slot past k"
    decisions, fallbacks = env.decisions
    sim = Explorer(two_rooms(), config)
    stepper = Stepper(sim, NeverPlans())
    assert stepper.run() == "done"
    assert (decisions, fallbacks) == (stepper.decisions, stepper.fallback_decisions) == (sim.steps, sim.steps)
    assert env.sim.travel_distance == pytest.approx(sim.travel_distance, abs=1e-9)


def test_coverage_criterion_is_the_configs():
    assert SMALL.covered(1000, 1250) and not SMALL.covered(999, 1250)
    assert LARGE.covered(99, 100) and not LARGE.covered(98, 100)
    assert not LARGE.covered(0, 0) or LARGE.done_explored_ratio <= 0


def test_one_entry_point_plays_every_motion_and_refuses_the_ground_truth_on_the_robot():
    from deepexplore.online.closedloop import run_episode
    room = two_rooms()  # 0.4 m cells: a metric map
    engine = run_episode(room, make_planner("nearest"), LARGE)
    assert engine.loop == "engine" and engine.success and engine.end_reason == "done"
    assert engine.robot_done_m >= engine.distance_m > 0
    simulated = run_episode(room, make_planner("nearest"), LARGE, "continuous")
    assert simulated.loop == "simulator" and simulated.motion == "continuous" and simulated.robot_done_m is None
    assert run_episode(generate_dungeon(3), make_planner("nearest"), SMALL).motion == "discrete"
    with pytest.raises(ValueError, match="reads the ground truth.*--motion continuous"):
        run_episode(room, make_planner("oracle"), LARGE, "engine")
    with pytest.raises(ValueError, match="motion must be one of"):
        run_episode(room, make_planner("nearest"), LARGE, "teleport")


def test_an_engine_episode_does_not_depend_on_how_fast_the_machine_plans(monkeypatch):
    """The engine's timeouts read the loop's simulated clock (driving and the planner's timer),
    not the measured planning time: on a machine whose every decision takes a minute the
    engine sees the same stamps and the robot drives the same path, to the centimetre; only
    the timings report the slower thinking."""
    import time

    from deepexplore.maps import load_map
    from deepexplore.online import ExplorationEngine
    from deepexplore.online.closedloop import run_engine_episode

    floor = "office:3:width_m=24,height_m=16,corridors_x=1,corridors_y=1"
    update = ExplorationEngine.update

    def play(step_s: float):
        stamps: list[float] = []

        def spy(engine, grid, pose, stamp=None):
            stamps.append(stamp)
            return update(engine, grid, pose, stamp=stamp)

        clock = [0.0]

        def machine_clock() -> float:
            clock[0] += step_s
            return clock[0]

        with monkeypatch.context() as m:
            m.setattr(ExplorationEngine, "update", spy)
            if step_s:
                m.setattr(time, "perf_counter", machine_clock)
            return run_engine_episode(load_map(floor), "nearest", LARGE), stamps

    fast, fast_stamps = play(0.0)
    slow, slow_stamps = play(20.0)
    assert fast.end_reason == slow.end_reason == "done"
    assert slow_stamps == fast_stamps and len(fast_stamps) == fast.decisions > 1
    assert slow.robot_done_m == fast.robot_done_m and slow.trajectory == fast.trajectory
    assert slow.think_s > 10 * fast.think_s
