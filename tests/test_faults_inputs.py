"""Issue 20 (inputs and stops, outside the benchmark): bad settings fail fast with a message,
broken models and sealed starts are refused instead of reported as success, the Gym env
refuses what it used to coerce, and a stopped training run leaves a resumable checkpoint."""

from __future__ import annotations

import dataclasses
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from deepexplore.cli import main as cli_main
from deepexplore.config import SMALL
from deepexplore.maps import GridMap, MapError, generate_dungeon, load_map
from deepexplore.planners import make_planner
from deepexplore.planners.drl import MAX_SHIFTS, DRLPlanner
from deepexplore.policy.checkpoint import (
    RUN_FORMAT,
    CheckpointError,
    load_checkpoint,
    load_policy,
    policy_checkpoint,
    save_atomic,
)
from deepexplore.policy.network import NetConfig, PolicyNet
from deepexplore.rl.outcomes import TrainingInterrupted
from deepexplore.rl.train import train
from deepexplore.rl.train_config import TrainConfig
from deepexplore.sim import ExplorationEnv, Explorer, InvalidActionError
from deepexplore.sim.explorer import check_profile_fits
from deepexplore.specs import SpecError

TINY_NET = {"n_layers": 1, "embed_dim": 16, "n_heads": 2, "ff_dim": 32}


def tiny_config(tmp_path: Path, **kw) -> TrainConfig:
    """tests/test_train.py's tiny run: seconds per phase."""
    base = dict(run_dir=str(tmp_path / "run"), workers=0, eval_maps=1, max_hours=0.2, episode_steps=12,
                learning_starts=20, batch_size=4, buffer_size=200, updates_per_episode=2, net=TINY_NET,
                dagger_episodes=1, dagger_updates=2, dagger_max_steps=15, bc_batch=4, precision="fp32")
    base.update(kw)
    return TrainConfig(**base)


def tiny_policy(path: Path, change=None, **ckpt_changes) -> Path:
    """A small policy checkpoint; ``change(name, tensor)`` rewrites its weights."""
    cfg = NetConfig(**TINY_NET)
    state = PolicyNet(cfg).state_dict()
    if change is not None:
        state = {k: change(k, v) for k, v in state.items()}
    ckpt = {**policy_checkpoint(cfg.to_dict(), state, {}), **ckpt_changes}
    return save_atomic(ckpt, path)


def explore(*argv: str) -> list[str]:
    return ["explore", "--planner", "nearest", "--map", "generated:1", *argv]


# ------------------------------------------------------------------------------ 1. no hang
@pytest.mark.parametrize("spec, fragment", [
    ("generated:1:room_count=99999", "room_count=99999 must satisfy 1 <= min <= max <= 100"),
    ("generated:1:room_count=5-500", "<= 100"),
    ("generated:1:max_tries=1000000", "max_tries=1000000 must lie in [1, 1000]"),
    ("generated:1:width=100000,height=100000", "at most 25,000,000"),
    ("generated:1:block=1,width=2000,height=2000", "blocks of 1 pixels is too many"),
    ("office:1:max_tries=100000", "max_tries=100000 must lie in [1, 100]"),
    ("forest:1:tree_density=1000000", "tree_density=1000000 must lie in [0, 100]"),
    ("forest:1:bush_density=1e9", "must lie in [0, 100]"),
])
def test_generator_knobs_whose_cost_explodes_are_bounded(spec, fragment):
    t0 = time.perf_counter()
    with pytest.raises(MapError) as exc:
        load_map(spec)
    assert fragment in str(exc.value)
    assert time.perf_counter() - t0 < 1.0


def test_explore_with_too_many_rooms_fails_fast(capsys):
    t0 = time.perf_counter()
    assert cli_main(["explore", "--planner", "nearest", "--map", "generated:1:room_count=99999"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "room_count" in err and "<= 100" in err
    assert time.perf_counter() - t0 < 5.0


def test_generator_bounds_keep_valid_knobs():
    assert load_map("generated:1:room_count=3-4,width=960,height=720").shape == (720, 960)
    assert generate_dungeon(2, max_tries=1000, room_count=(7, 9)).meta["tries"] >= 1


# ------------------------------------------------------------------------------ 2. honest results
def _nan(name, v):
    return torch.full_like(v, float("nan")) if v.is_floating_point() else v


@pytest.mark.parametrize("change, fragment", [
    (_nan, "NaN or infinite"),
    (lambda n, v: v.clone().fill_(float("inf")) if n == "encoder.embed.bias" else v, "NaN or infinite"),
    # finite weights that overflow: caught by the forward pass on the probe graph
    (lambda n, v: v * 0 + 1e30 if v.is_floating_point() else v, "scores on a test graph are not finite"),
])
def test_non_finite_model_is_refused(tmp_path, change, fragment):
    path = tiny_policy(tmp_path / "bad.pt", change)
    with pytest.raises(CheckpointError, match=fragment):
        load_policy(path)


def test_nan_model_through_explore_is_an_error(tmp_path, capsys):
    path = tiny_policy(tmp_path / "nan.pt", _nan)
    assert cli_main(["explore", "--planner", "drl", "--checkpoint", str(path), "--map", "generated:1"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: checkpoint") and "NaN" in err


def test_sound_tiny_model_still_loads(tmp_path):
    net, meta = load_policy(tiny_policy(tmp_path / "ok.pt"))
    assert net.cfg.embed_dim == TINY_NET["embed_dim"] and meta == {}


def _pocket_png(path: Path) -> Path:
    """A Dungeon PNG whose yellow start marker is drawn inside the wall, away from the room."""
    a = np.empty((96, 128, 4), np.uint8)
    a[:] = (127, 127, 127, 255)
    a[32:80, 32:112] = (195, 195, 194, 255)
    a[4:20, 4:20] = (255, 216, 0, 255)  # yellow reads as free: a sealed 16 x 16 pocket
    Image.fromarray(a, "RGBA").save(path)
    return path


def test_start_marker_inside_a_wall_is_an_error_not_done(tmp_path, capsys):
    png = _pocket_png(tmp_path / "pocket.png")
    with pytest.raises(MapError, match=r"sealed off.*--start \d+,\d+"):
        Explorer(load_map(png), SMALL)
    assert cli_main(["explore", "--planner", "nearest", "--map", str(png)]) == 2
    captured = capsys.readouterr()
    assert "error: " in captured.err and "sealed off" in captured.err and "100.00 %" not in captured.out
    # The suggested start works.
    x, y = (int(v) for v in captured.err.rsplit("--start ", 1)[1].split(",")[:2])
    assert Explorer(load_map(png, start=(x, y)), SMALL).num_reachable == 48 * 80


def test_sealed_pocket_is_refused_but_a_small_whole_map_stays_done():
    free = np.zeros((100, 100), bool)
    free[40:50, 40:50] = True        # a closed closet, 100 cells: inside the done threshold
    free[5:95, 60:95] = True         # the map
    with pytest.raises(MapError, match="sealed off"):
        Explorer(GridMap(free=free, start=(45, 45), name="closet"), SMALL)
    room = np.zeros((60, 60), bool)
    room[10:50, 10:50] = True
    sim = Explorer(GridMap(free=room, start=(30, 30), name="room"), SMALL)
    assert sim.done  # seen whole from the start: explored, and honestly so


def _room_env(**kw) -> ExplorationEnv:
    room = np.zeros((100, 100), bool)
    room[10:90, 10:90] = True  # seen whole by the first scan: the first step terminates
    return ExplorationEnv(gridmap=GridMap(free=room, start=(50, 50), name="room"), **kw)


def _valid_move(info: dict) -> int:
    return int(np.nonzero(info["action_mask"])[0][1])  # slot 0 is "stay"


def test_env_step_after_the_end_raises_until_reset():
    env = _room_env()
    _, info = env.reset(seed=0)
    _, reward, terminated, truncated, info = env.step(_valid_move(info))
    assert terminated and reward > 10  # the finish reward, once
    with pytest.raises(RuntimeError, match=r"call reset\(\)"):
        env.step(_valid_move(info))
    _, info = env.reset(seed=0)
    assert env.step(_valid_move(info))[2]
    env = ExplorationEnv(gridmap=generate_dungeon(3), max_steps=1, critic_info=False)
    _, info = env.reset(seed=0)
    assert env.step(_valid_move(info))[3]  # truncated
    with pytest.raises(RuntimeError, match="episode is over"):
        env.step(0)


# ------------------------------------------------------------------------------ 3. messages, not tracebacks
def test_empty_checkpoint_file(tmp_path, capsys):
    empty = tmp_path / "empty.pt"
    empty.write_bytes(b"")
    with pytest.raises(CheckpointError, match="empty file"):
        load_checkpoint(empty)
    assert cli_main(["explore", "--planner", "drl", "--checkpoint", str(empty), "--map", "generated:1"]) == 2
    assert "error: checkpoint" in capsys.readouterr().err
    run = tmp_path / "run"
    run.mkdir()
    (run / "checkpoint.pt").write_bytes(b"")
    assert cli_main(["train", "--run-dir", str(run), "--resume"]) == 2
    err = capsys.readouterr().err
    assert "error: checkpoint" in err and "empty file" in err and "Traceback" not in err


@pytest.mark.parametrize("spec, fragment", [
    ("drl:threads=0", "threads must be a whole number >= 1"),
    ("drl:threads=-1", "threads must be a whole number >= 1"),
    ("drl:seed=abc", "'seed=abc' is not a whole number"),
    ("drl:shifts=100000", f"shifts must be a whole number >= 1 and at most {MAX_SHIFTS}"),
])
def test_bad_drl_settings(spec, fragment, capsys):
    with pytest.raises(ValueError) as exc:
        make_planner(spec)
    assert fragment in str(exc.value)
    assert cli_main(["explore", "--planner", spec, "--map", "generated:1"]) == 2
    assert capsys.readouterr().err.startswith("error: ")


@pytest.mark.parametrize("net_config, fragment", [
    ("garbage", "net_config is a str"),
    ([1, 2], "net_config is a list"),
    ({**NetConfig(**TINY_NET).to_dict(), "extra": 1}, "unknown keys ['extra']"),
    ({**NetConfig(**TINY_NET).to_dict(), "embed_dim": "wide"}, "embed_dim='wide' (not a int)"),
    ({**NetConfig(**TINY_NET).to_dict(), "n_layers": 1.5}, "n_layers=1.5 (not a int)"),
    (None, "net_config is a NoneType"),
])
def test_damaged_net_config(tmp_path, net_config, fragment):
    path = tiny_policy(tmp_path / "p.pt", net_config=net_config)
    with pytest.raises(CheckpointError) as exc:
        load_policy(path)
    assert fragment in str(exc.value) and str(path) in str(exc.value)
    with pytest.raises(CheckpointError) as exc:
        train(tiny_config(tmp_path / "init", init_policy=str(path)))
    assert str(path) in str(exc.value)


def test_missing_net_config_in_a_policy_and_in_a_run(tmp_path, capsys):
    path = tmp_path / "p.pt"
    ckpt = load_checkpoint(tiny_policy(path))
    del ckpt["net_config"]
    save_atomic(ckpt, path)
    with pytest.raises(CheckpointError, match="has no net_config"):
        load_policy(path)
    run = tmp_path / "run"
    save_atomic({"format": RUN_FORMAT, "config": dataclasses.asdict(tiny_config(tmp_path)), "net_config": "garbage"},
                run / "checkpoint.pt")
    assert cli_main(["train", "--run-dir", str(run), "--resume"]) == 2
    assert "error: checkpoint" in capsys.readouterr().err


def test_reset_with_a_map_spec_or_a_wrong_type():
    env = ExplorationEnv(critic_info=False)
    obs, info = env.reset(seed=0, options={"gridmap": "generated:3"})
    assert env.sim.map.name == "generated:3" and info["steps"] == 0
    with pytest.raises(TypeError, match="GridMap or a map spec"):
        env.reset(options={"gridmap": 3})


def test_train_config_errors_are_messages(tmp_path, capsys):
    assert cli_main(["train", "--config", str(tmp_path / "missing.json")]) == 2
    assert capsys.readouterr().err.startswith("error: ")
    assert cli_main(["train", "--run-dir", str(tmp_path / "r"), "--net", "{not json"]) == 2
    assert capsys.readouterr().err.startswith("error: ")


# ------------------------------------------------------------------------------ 4. bounded resources
def test_scale_is_bounded_before_the_episode(tmp_path, capsys):
    t0 = time.perf_counter()
    assert cli_main(explore("--scale", "100", "--png", str(tmp_path / "a.png"))) == 2
    err = capsys.readouterr().err
    assert "--scale must be a positive integer in [1, 7]" in err and "640 x 480" in err
    assert time.perf_counter() - t0 < 5.0 and not (tmp_path / "a.png").exists()
    assert cli_main(explore("--scale", "0")) == 2


def test_picture_paths_are_checked_before_the_episode(tmp_path, capsys):
    for flag, path in (("--png", tmp_path / "nope" / "a.png"), ("--gif", tmp_path), ("--png", tmp_path / "a.txt")):
        assert cli_main(explore(flag, str(path))) == 2
        captured = capsys.readouterr()
        assert captured.err.startswith(f"error: {flag}") and "path length" not in captured.out


def test_policy_shifts_are_bounded(capsys):
    with pytest.raises(SystemExit) as exc:
        cli_main(explore("--policy-shifts", "100000"))
    assert exc.value.code == 2 and f">= 1 and at most {MAX_SHIFTS}" in capsys.readouterr().err
    with pytest.raises(ValueError, match="shifts must be a whole number >= 1 and at most 64"):
        DRLPlanner.from_policy(PolicyNet(NetConfig(**TINY_NET)), shifts=MAX_SHIFTS + 1)
    assert DRLPlanner.from_policy(PolicyNet(NetConfig(**TINY_NET)), shifts=MAX_SHIFTS).shifts == MAX_SHIFTS


def test_small_profile_refuses_maps_its_lattice_cannot_cover():
    free = np.ones((2400, 2400), bool)  # 30 x 30 lattice: nodes 82.7 cells apart > 80-cell sensor
    with pytest.raises(MapError, match=r"nodes 83 cells apart, further than the sensor range.*--profile large"):
        Explorer(GridMap(free=free, start=(1200, 1200), name="big"), SMALL)
    check_profile_fits(GridMap(free=np.ones((100, 2321), bool), start=(5, 5)), SMALL)  # 80 apart: fine
    with pytest.raises(MapError, match="node_spacing"):
        check_profile_fits(generate_dungeon(1), SMALL.with_(node_spacing=100.0))


# ------------------------------------------------------------------------------ 5. no silent coercion
@pytest.mark.parametrize("action", [1.7, 0.9, "1", True, np.float64(1.0), np.bool_(True), None, [1]])
def test_env_refuses_actions_that_are_not_integers(action):
    env = _room_env(critic_info=False)
    env.reset(seed=0)
    with pytest.raises(InvalidActionError, match="is not a slot index"):
        env.step(action)
    assert env.sim.steps == 0


def test_env_accepts_numpy_integers():
    env = _room_env(critic_info=False)
    _, info = env.reset(seed=0)
    assert env.step(np.int64(_valid_move(info)))[2]
    _, info = env.reset(seed=0)
    assert env.step(np.array(_valid_move(info)))[2]  # a 0-d array, as some agents hand it


def test_a_directory_is_named_as_one(tmp_path):
    (tmp_path / "maps.png").mkdir()
    (tmp_path / "img").mkdir()
    (tmp_path / "m.yaml").write_text("image: img\nresolution: 0.05\norigin: [0, 0, 0]\n")
    with pytest.raises(MapError, match="is a directory.*benchmark --maps"):
        load_map(tmp_path / "maps.png")
    with pytest.raises(MapError, match="is a directory.*benchmark --maps"):
        load_map(tmp_path / "img")
    with pytest.raises(MapError, match="refers to image .* which is a directory"):
        load_map(tmp_path / "m.yaml")
    with pytest.raises(CheckpointError, match=r"is a directory; pass the path of a \.pt file in it"):
        load_policy(tmp_path)


# ------------------------------------------------------------------------------ 6. stopping training
def _signal_in(seconds: float, signum: int) -> threading.Timer:
    timer = threading.Timer(seconds, os.kill, (os.getpid(), signum))
    timer.start()
    return timer


def test_sigint_saves_a_resumable_checkpoint_in_the_dagger_phase(tmp_path):
    small = "generated:0:width=320,height=240,room_count=2-3"  # a quick evaluation on resume
    cfg = tiny_config(tmp_path, dagger_iterations=10_000, teacher="nearest", eval_spec=small)
    before = signal.getsignal(signal.SIGINT)
    timer = _signal_in(3.0, signal.SIGINT)
    try:
        with pytest.raises(TrainingInterrupted, match="stopped by SIGINT: saved") as exc:
            train(cfg)
    finally:
        timer.cancel()
    assert exc.value.exit_code == 130
    assert signal.getsignal(signal.SIGINT) is before  # the old handler is back
    ckpt = load_checkpoint(tmp_path / "run" / "checkpoint.pt")
    done = ckpt["counters"]["dagger_iterations"]
    assert done < 10_000
    run = train(tiny_config(tmp_path, dagger_iterations=done + 1, teacher="nearest", eval_spec=small), resume=True)
    assert load_checkpoint(run / "checkpoint.pt")["counters"]["dagger_iterations"] == done + 1


def test_stop_handler_survives_a_library_that_replaces_it(tmp_path, monkeypatch):
    """ray.init installs its own SIGTERM handler (which aborts): the run takes its handler back."""
    import deepexplore.rl.train as train_module
    from deepexplore.rl.collector import LocalCollector

    def foreign_handler(signum, frame):
        raise RuntimeError("the library's handler ran: the run lost its own")

    class RayLike(LocalCollector):
        def __init__(self, make_worker, num_workers, address):
            signal.signal(signal.SIGINT, foreign_handler)
            super().__init__(make_worker)

        def run(self, calls):
            os.kill(os.getpid(), signal.SIGINT)  # a stop while the workers play
            return super().run(calls)

    monkeypatch.setattr(train_module, "RayCollector", RayLike)
    before = signal.getsignal(signal.SIGINT)
    with pytest.raises(TrainingInterrupted, match="stopped by SIGINT"):
        train(tiny_config(tmp_path, workers=1, dagger_iterations=5, teacher="nearest"))
    assert signal.getsignal(signal.SIGINT) is before
    assert load_checkpoint(tmp_path / "run" / "checkpoint.pt")["counters"]["dagger_iterations"] == 0


@pytest.mark.slow
def test_sigterm_stops_train_within_seconds_and_resume_works(tmp_path):
    run = tmp_path / "run"
    argv = [sys.executable, "-m", "deepexplore.cli", "train", "--run-dir", str(run), "--workers", "0",
            "--eval-maps", "1", "--max-hours", "0.2", "--episode-steps", "12", "--learning-starts", "20",
            "--batch-size", "4", "--buffer-size", "200", "--updates-per-episode", "2", "--precision", "fp32",
            "--sac-episodes", "100000", "--net", '{"n_layers": 1, "embed_dim": 16, "n_heads": 2, "ff_dim": 32}']
    log = tmp_path / "stderr.txt"
    with open(log, "w") as stderr:  # a file, not a pipe: tqdm's output must never block the run
        proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=stderr)
    try:
        deadline = time.monotonic() + 120
        while not (run / "config.json").exists():  # written once the handler is on
            assert proc.poll() is None and time.monotonic() < deadline, log.read_text()[-2000:]
            time.sleep(0.2)
        time.sleep(1.0)  # into the SAC episodes, long before the first periodic checkpoint (5 min)
        proc.send_signal(signal.SIGTERM)
        t0 = time.monotonic()
        proc.wait(timeout=10)
        assert time.monotonic() - t0 < 10
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    err = log.read_text()
    assert proc.returncode == 128 + signal.SIGTERM, err[-2000:]
    assert "Traceback" not in err
    lines = [line for line in err.splitlines() if line.startswith("stopped by SIGTERM")]
    assert len(lines) == 1 and "--resume" in lines[0]
    saved = load_checkpoint(run / "checkpoint.pt")
    episodes = saved["counters"]["sac_episodes"]
    # Resumable: the run opens from it and saves it back unchanged (the DAgger test goes on training).
    assert cli_main(["train", "--run-dir", str(run), "--resume", "--sac-episodes", str(episodes)]) == 0
    again = load_checkpoint(run / "checkpoint.pt")
    assert again["counters"]["sac_updates"] == saved["counters"]["sac_updates"]
    assert all(torch.equal(v, again["actor"][k]) for k, v in saved["actor"].items())


def test_spec_error_still_names_the_drl_seed():
    with pytest.raises(SpecError, match="'seed=abc' is not a whole number"):
        make_planner("drl:seed=abc")


# ------------------------------------------------------------ issue 35: occupancy values
def test_occupancy_values_above_100_are_occupied_in_any_integer_type():
    """docs/robot.md: values above 100 count as occupied. An int16 200 used to wrap to -56
    (unknown) and from_flat([200]) raised OverflowError."""
    from deepexplore.sensing.belief import FREE, OCCUPIED, UNKNOWN
    from deepexplore.sensing.occupancy import GridError, OccupancyGrid, ros_to_belief
    data = np.array([[200, 101, 1000, 356], [-5, -1, 0, 50]], np.int16)
    grid = OccupancyGrid(data, 0.05)
    assert grid.data.tolist() == [[100, 100, 100, 100], [-1, -1, 0, 50]]
    assert ros_to_belief(grid)[::-1].tolist() == [[OCCUPIED] * 4, [UNKNOWN, UNKNOWN, FREE, UNKNOWN]]
    flat = OccupancyGrid.from_flat([200, 0, -1, 127], 2, 2, 0.05)
    assert flat.data.tolist() == [[100, 0], [-1, 100]]
    assert OccupancyGrid.from_flat(np.array([300, 0], np.int64), 2, 1, 0.05).data.tolist() == [[100, 0]]
    assert OccupancyGrid.from_flat(bytes([255, 0, 100, 101]), 2, 2, 0.05).data.tolist() == [[-1, 0], [100, 101]]
    with pytest.raises(GridError, match="must be integers"):
        OccupancyGrid.from_flat([0.5, 0], 2, 1, 0.05)


def test_an_occupancy_grid_coarser_than_the_limit_is_refused_before_planning():
    from deepexplore.sensing.occupancy import GridError, OccupancyGrid
    with pytest.raises(GridError, match="MAX_RESOLUTION = 2 m"):
        OccupancyGrid(np.zeros((10, 10), np.int8), 1000.0)
    assert OccupancyGrid(np.zeros((10, 10), np.int8), 2.0).resolution == 2.0
