"""Large-scale evaluation (issue 4): the shipped policy on the rarefied graph in continuous
motion, its no-rarefaction variant, the Table II benchmark and the trajectory figure."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
from PIL import Image

from deepexplore.bench import summarize
from deepexplore.bench.tables import format_table
from deepexplore.cli import main
from deepexplore.config import PROFILES
from deepexplore.maps import MapError, load_map
from deepexplore.planners import NearestFrontierPlanner, make_planner
from deepexplore.sim import Explorer
from deepexplore.sim.continuous import ContinuousExplorer
from deepexplore.sim.episode import run_continuous_episode, run_discrete_episode
from test_continuous import check_motions

LARGE = PROFILES["large"]
# A 40 m x 30 m office with one corridor each way: the large profile's cells, lattice and
# sensor, explored in seconds.
KNOBS = "width_m=40,height_m=30,corridors_x=1,corridors_y=1"
TINY = f"office:1:{KNOBS}"


@pytest.fixture(scope="module")
def tiny():
    return load_map(TINY)


class Recorder:
    """Wraps a DRL planner and records, for each decision that ran the policy, the waypoint
    returned and the sparse graph it was chosen on."""

    def __init__(self, planner):
        self.inner = planner
        self.name = planner.name
        self.calls: list[tuple[int, int, object]] = []

    def reset(self, sim):
        self.inner.reset(sim)

    def plan(self, sim):
        timing, fired = self.inner.last_timing, self.inner.guard_fired
        w = self.inner.plan(sim)
        # The network ran (a new timing with inference in it) and the loop guard did not
        # override it: the waypoint is the policy's choice.
        if self.inner.last_timing is not timing and self.inner.last_timing[1] > 0 and self.inner.guard_fired == fired:
            self.calls.append((int(w), sim.current, self.inner.last_sparse))
        return w


def test_drl_on_sparse_graph_moves_validly(tiny):
    sim = ContinuousExplorer(tiny, LARGE)
    rec = Recorder(make_planner("drl"))
    res = run_continuous_episode(sim, rec, fallback=NearestFrontierPlanner(), max_time_s=60.0)
    assert rec.inner.sparse and rec.name == "drl"
    assert res.explored > 0.3 and res.distance_m > 30.0, res.record()
    check_motions(sim)  # every motion on a known-free, truly free edge
    assert len(rec.calls) >= 3
    for w, cur, sg in rec.calls:
        # The waypoint is a sparse node other than the robot's (a far waypoint, reached along
        # the dense graph).
        assert sg is not None and w in set(sg.nodes.tolist()) and w != cur
        path = sg.dense_path_to(sg.index_of(w))
        assert path[0] == cur and path[-1] == w
    # At the start every node sees frontiers; once rooms are explored the sparse graph is smaller.
    last = rec.calls[-1][2]
    assert len(last) < last.n_dense


def test_drl_without_rarefaction_runs(tiny):
    sim = ContinuousExplorer(tiny, LARGE)
    planner = make_planner("drl-dense")
    res = run_continuous_episode(sim, planner, fallback=NearestFrontierPlanner(), max_time_s=30.0)
    assert planner.name == "drl-dense" and res.planner == "drl-dense"
    assert not planner.sparse and planner.last_sparse is None
    assert res.explored > 0.2 and res.decisions > 10
    check_motions(sim)


def test_sparse_drl_in_discrete_sim_steps_along_dense_edges(tiny):
    """Where only neighbours are valid waypoints, the sparse choice becomes its first dense edge
    (move_to raises on anything else)."""
    sim = Explorer(tiny, LARGE.with_(connect_gaps=False))  # lattice edges only: each one 2 m long
    planner = make_planner("drl")
    res = run_discrete_episode(sim, planner, max_steps=40)
    assert planner.sparse and res.steps == 40 or res.success
    assert res.distance_cells >= 5.0 * res.steps - 1e-6  # one 2 m (5-cell) lattice edge per step at least


def test_office_area_scale_knob():
    base = load_map(f"office:0:{KNOBS}")
    big = load_map(f"office:0:{KNOBS},area_scale=4")
    assert big.shape == (2 * base.shape[0], 2 * base.shape[1])
    assert big.meta["knobs"]["area_scale"] == 4.0
    with pytest.raises(MapError, match="area_scale"):
        load_map(f"office:0:{KNOBS},area_scale=0")


def test_large_profile_rejects_maps_in_other_units():
    with pytest.raises(MapError, match="0.4 m cells"):
        Explorer(load_map("generated:0"), LARGE)


def test_continuous_summary_pools_steps_and_pairs_baseline():
    def rec(planner, m, dist, steps, success=True):
        return {"map": m, "planner": planner, "distance_m": dist, "makespan_s": dist / 2, "m2_per_m": 1.0,
                "m2_per_s": 2.0, "explored": 0.99, "success": success, "guard_fired": 1,
                "planning_ms": steps}
    records = [rec("nearest", "a", 100.0, [1.0, 2.0]), rec("drl", "a", 80.0, [10.0, 20.0, 30.0]),
               rec("nearest", "b", 200.0, [3.0]), rec("drl", "b", 900.0, [40.0], success=False)]
    rows = {r["planner"]: r for r in summarize(records)}
    assert rows["drl"]["planning_ms_median"] == 25.0  # pooled over the 4 steps, not per episode
    assert rows["drl"]["planning_ms_p95"] == pytest.approx(np.percentile([10, 20, 30, 40], 95))
    assert rows["drl"]["distance_m_mean"] == 490.0 and rows["drl"]["success"] == 0.5
    assert rows["drl"]["vs_nearest"] == pytest.approx(-0.2)  # only map a: b failed
    table = format_table(list(rows.values()))
    assert "makespan s" in table and "-20.0 %" in table


def test_large_benchmark_cli_end_to_end(tmp_path, capsys):
    c, j, t = tmp_path / "r.csv", tmp_path / "r.json", tmp_path / "traj.png"
    rc = main(["benchmark", "--profile", "large", "--maps", f"office:1-2:{KNOBS}", "--n", "1",
               "--planners", "nearest,drl,drl-dense", "--max-steps", "40",
               "--csv", str(c), "--json", str(j), "--trajectories", str(t)])
    out = capsys.readouterr().out
    assert rc == 0, out
    for word in ("distance m", "makespan s", "plan s/step", "m²/m", "m²/s", "engine motion", "fallback"):
        assert word in out
    with c.open() as f:
        rows = list(csv.DictReader(f))
    assert [r["planner"] for r in rows] == ["nearest", "drl", "drl-dense"]
    for r in rows:
        assert r["map"] == TINY
        assert float(r["distance_m"]) > 0 and float(r["makespan_s"]) >= float(r["distance_m"]) / 2.0
        assert float(r["m2_per_m"]) > 0 and float(r["planning_ms_p95"]) >= float(r["planning_ms_median"])
        assert "planning_ms" not in r and "trajectory" not in r
    data = json.loads(j.read_text())
    assert {s["planner"] for s in data["summary"]} == {"nearest", "drl", "drl-dense"}
    for e in data["episodes"]:  # per-episode timing statistics, no per-step lists by default
        assert "trajectory" not in e and "planning_ms" not in e
        assert e["planning_ms_p95"] >= e["planning_ms_median"] > 0
    assert main(["benchmark", "--profile", "large", "--maps", f"office:1-2:{KNOBS}", "--n", "1",
                 "--planners", "nearest", "--max-steps", "40", "--json", str(j), "--json-steps"]) == 0
    for e in json.loads(j.read_text())["episodes"]:  # kept on request, for pooling
        assert "trajectory" not in e and len(e["planning_ms"]) == e["replans"]
    with Image.open(t) as im:
        assert im.format == "PNG" and im.size[0] > 2.5 * im.size[1]  # three panels in a row


@pytest.mark.parametrize("argv,fragment", [
    (["--profile", "large", "--maps", "generated:0-0"], "0.4 m cells"),
    (["--profile", "large", "--maps", f"office:1-1:{KNOBS}", "--planners", "nearest,bogus"], "unknown planner"),
])
def test_large_benchmark_cli_bad_input(argv, fragment, capsys):
    rc = main(["benchmark", "--n", "1", "--max-steps", "5", *argv])
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith("error:") and fragment in err


def test_reversible_route_drives_one_way_edges_backwards(tiny):
    """escape_route's routes may take an edge b -> a that only exists as a -> b (the dense graph
    is directed): the robot drives it backwards over the forward edge's own cells."""
    sim = ContinuousExplorer(tiny, LARGE)
    run_continuous_episode(sim, make_planner("nearest"), fallback=NearestFrontierPlanner(), max_time_s=40.0)
    g = sim.graph

    def drive_until_arrived():
        for _ in range(100):
            _, arrived = sim.drive(5.0)
            if arrived:
                return
        raise AssertionError("did not arrive")

    if not sim.at_node:
        sim.set_route([sim.edge.b if sim.forward else sim.edge.a])
        drive_until_arrived()
    def one_way(into=None):
        edges = {tuple(e) for e in g.edges().tolist()}
        dist, _ = g.shortest_paths(sim.current)
        return [(a, b) for a, b in edges if (b, a) not in edges and np.isfinite(dist[b])
                and (b == into if into is not None else b != sim.current)]

    # Drive to the end of a one-way edge; the map grows on the way and may drop that edge (a
    # closer node appears), so try a few until the robot stands at the end of one.
    for _ in range(10):
        found = one_way(into=sim.current)
        if found:
            break
        candidates = one_way()
        assert candidates, "the tiny office has no one-way edge to test with"
        sim.set_route(sim.route_from_pose(candidates[0][1]))
        drive_until_arrived()
    assert found, "never stood at the end of a one-way edge"
    a, b = found[0]
    assert sim.current == b and g.is_neighbour(a, b) and not g.is_neighbour(b, a)
    sim.set_route([a], reversible=True)
    drive_until_arrived()
    assert sim.current == a and sim.motion_log[-1].forward == 0  # edge a -> b, driven towards a
    check_motions(sim)
    route = sim.escape_route()  # from any node: steps are edges one way or the other
    assert route and all(g.is_neighbour(u, v) or g.is_neighbour(v, u)
                         for u, v in zip([sim.current] + route[:-1], route, strict=True))


def test_escape_route_is_followed_to_its_end(tiny, monkeypatch):
    """Once the loop escapes a one-way region along reversed edges, it drives that route to its
    end before asking the planner again: a planner routing on the directed graph would pull the
    robot straight back (drl-dense shuttled between two nodes on office:103 until the time cap)."""
    asked = []

    class Stubborn:
        name = "stubborn"

        def reset(self, sim):
            pass

        def plan(self, sim):
            asked.append(bool(sim.route_reversible and sim.route))
            return sim.current

    # No directed route exists anywhere, so every decision has to escape.
    monkeypatch.setattr(ContinuousExplorer, "route_from_pose", lambda self, target: None)
    sim = ContinuousExplorer(tiny, PROFILES["large"])
    res = run_continuous_episode(sim, Stubborn(), fallback=NearestFrontierPlanner(), max_decisions=25)
    assert res.escapes > 0 and sim.travel_distance > 0
    assert len(asked) < res.decisions + 1 and not any(asked)
    check_motions(sim)


# --------------------------------------------------------------------------- shift ensemble
def _sparse_obs(gridmap, steps=15):
    from deepexplore.planners.drl import sparse_observation
    sim = Explorer(gridmap, LARGE)
    run_discrete_episode(sim, make_planner("nearest"), max_steps=steps)
    return sparse_observation(sim)[0]


def test_shift_offsets_stay_in_the_box_and_are_the_same_every_time(tiny):
    from deepexplore.graph.informative import COORD_BOX
    from deepexplore.planners.drl import shift_offsets
    xy = _sparse_obs(tiny)["node_features"][:, :2]
    off = shift_offsets(xy, 8)
    assert off.shape == (8, 2) and off.dtype == np.float32
    np.testing.assert_array_equal(off[0], 0.0)  # the first copy is the graph where it is
    assert len(np.unique(off.round(6), axis=0)) == 8  # distinct views
    for o in off:
        moved = xy + o
        assert (moved >= -1e-6).all() and (moved <= np.asarray(COORD_BOX) + 1e-6).all()
    np.testing.assert_array_equal(off, shift_offsets(xy, 8))  # a pure function of the graph
    np.testing.assert_array_equal(off[:4], shift_offsets(xy, 4))  # fewer copies: a prefix
    with pytest.raises(ValueError, match="at least 1"):
        shift_offsets(xy, 0)


def test_ensemble_is_the_mean_log_probability_of_the_shifted_views(tiny):
    import torch

    from deepexplore.graph.observation import to_tensors
    from deepexplore.planners.drl import ensemble_logits, load_policy, shift_offsets
    obs = _sparse_obs(tiny)
    policy, _ = load_policy(None)
    t = to_tensors(obs)
    with torch.inference_mode():
        plain = torch.log_softmax(policy(t)[0].float(), -1)
        one = ensemble_logits(policy, t, np.zeros((1, 2), np.float32))
        off = shift_offsets(obs["node_features"][:, :2], 5)
        mean = ensemble_logits(policy, t, off)
        views = []
        for o in off:  # each view by itself, through the same network
            moved = dict(obs, node_features=obs["node_features"].copy())
            moved["node_features"][:, :2] += o
            views.append(torch.log_softmax(policy(to_tensors(moved))[0].float(), -1))
    valid = torch.isfinite(plain)
    assert valid.sum() >= 2 and torch.equal(torch.isfinite(mean), valid)
    torch.testing.assert_close(one[valid], plain[valid], atol=1e-5, rtol=0)
    torch.testing.assert_close(mean[valid], torch.stack(views)[:, valid].mean(0), atol=1e-4, rtol=0)
    assert not torch.allclose(views[0][valid], views[1][valid], atol=1e-4)  # the views differ


def test_shift_count_defaults_to_the_policy_alone_and_bad_counts_are_refused():
    assert make_planner("drl").shifts == 1 and make_planner("drl:shifts=3").shifts == 3
    assert make_planner("drl-dense", shifts=2).shifts == 2
    for bad in (0, -2, 1.5, True):
        with pytest.raises(ValueError, match="shifts must be a whole number >= 1"):
            make_planner("drl", shifts=bad)


@pytest.mark.slow  # an end-to-end run of ~10 s (.ci/run runs -m slow)
def test_policy_shifts_flag_reaches_the_planner_and_is_checked(tmp_path, capsys):
    j = tmp_path / "r.json"

    def distance(*argv):  # whole runs (~1 s each): a time cap would end on wall-clock planning time
        assert main(["benchmark", "--profile", "large", "--maps", f"office:1-2:{KNOBS}", "--n", "1",
                     "--json", str(j), *argv]) == 0
        return json.loads(j.read_text())["episodes"][0]["distance_m"]

    assert distance("--planners", "drl", "--policy-shifts", "8") == distance("--planners", "drl:shifts=8")
    assert distance("--planners", "drl", "--policy-shifts", "1") == distance("--planners", "drl")
    import argparse

    from deepexplore.cli import _planner_kwargs
    assert _planner_kwargs(argparse.Namespace(checkpoint=None, policy_shifts=3),
                           ["drl", "drl-dense", "drl:precision=fp32", "nearest"]) == {
        "drl": {"shifts": 3}, "drl-dense": {"shifts": 3}, "drl:precision=fp32": {"shifts": 3}}
    capsys.readouterr()
    for bad in ("0", "two"):
        with pytest.raises(SystemExit) as e:
            main(["benchmark", "--profile", "large", "--policy-shifts", bad])
        assert e.value.code == 2
        assert "--policy-shifts: must be a whole number >= 1" in capsys.readouterr().err


# --------------------------------------------------------------------------- defaults on metric maps
FINE_KNOBS = "door_lattice=0,width_m=24,height_m=16,corridors_x=1,corridors_y=1,resolution=0.05"
FINE = f"office:1:{FINE_KNOBS}"


def test_metric_maps_default_to_the_large_profile_and_the_robot_engine(tmp_path, capsys):
    """No --profile, no --motion: a metric map runs what a robot runs (the engine), planned on
    cells chosen from the map (0.1 m here), and every record says who made its decisions."""
    j, cov = tmp_path / "r.json", tmp_path / "coverage.png"
    assert main(["benchmark", "--maps", f"office:1-1:{FINE_KNOBS}", "--n", "1", "--planners", "nearest",
                 "--json", str(j), "--coverage", str(cov)]) == 0
    out = capsys.readouterr().out
    assert "large profile, engine motion" in out and cov.exists()
    [e] = json.loads(j.read_text())["episodes"]
    curve = np.asarray(e["coverage"])
    assert curve[0, 1] == 0 and curve[-1, 1] == pytest.approx(e["explored"], abs=1e-5)
    assert (np.diff(curve[:, 0]) >= 0).all()
    # Distance and time at the coverage criterion, as in every loop; the curve goes on to where
    # the engine itself said done (the robot's own stop).
    assert curve[-1, 0] == pytest.approx(e["robot_done_m"], abs=0.01) and e["robot_done_m"] >= e["distance_m"]
    assert curve[curve[:, 1] >= 0.99][0, 0] >= e["distance_m"] - 0.01 and e["success"]
    assert e["loop"] == "engine" and e["end_reason"] == "done" and e["explored_disc"] >= 0.99
    assert e["decisions"] > 0 and 0 <= e["fallback_decisions"] <= 0.05 * e["decisions"]
    assert e["waypoint_changes"] is None and e["reroutes"] is None  # not measured by the engine: not 0
    # A planner that reads the ground truth needs the simulator: said, with the flag to give.
    assert main(["benchmark", "--maps", "office:1-1:" + KNOBS, "--n", "1", "--planners", "nearest,oracle"]) == 2
    assert "--motion continuous" in capsys.readouterr().err


def test_trajectories_are_drawn_on_the_map_as_given():
    """A path played on resampled cells (the simulator) or in metres (the engine) comes back in
    the cells of the map as loaded, so the figure draws it at its size, where it was."""
    from deepexplore.bench.jobs import trajectory_on_map
    from deepexplore.config import LARGE
    from deepexplore.sim.episode import make_explorer
    fine = load_map(FINE)
    sim = make_explorer(fine, LARGE.with_(planning_cell=0.4))
    assert sim.map.shape != fine.shape
    path = [sim.map.start, (sim.map.start[0] + 10, sim.map.start[1])]
    cells = np.asarray(trajectory_on_map(path, fine, sim.map))
    assert np.allclose(cells[1] - cells[0], [80, 0], atol=1e-6)  # 10 cells of 0.4 m = 80 of 0.05 m
    start_m = fine.metres_of(np.array([fine.start]))[0]
    assert np.abs(fine.metres_of(cells[:1])[0] - start_m).max() <= 0.4
    metres = [tuple(start_m), (start_m[0] + 2.0, start_m[1] - 1.0)]
    back = np.asarray(trajectory_on_map(metres, fine, None))
    assert np.allclose(back[0], fine.start) and np.allclose(back[1] - back[0], [40, 20])
    assert trajectory_on_map(path, sim.map, sim.map) == [[float(x), float(y)] for x, y in path]
