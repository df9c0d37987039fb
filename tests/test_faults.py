"""Fault injection (issue 20): training and the benchmark killed at random moments.

- ``kill -9`` of ``deepexplore train`` at seeded random moments, over 20 times, in the DAgger
  and the SAC phase: every file the run has written loads after every kill, each restart resumes
  from the last one, and a final ``--resume`` runs to completion.
- A Ray rollout worker killed mid-episode is replaced and the run finishes.
- ``deepexplore benchmark`` killed at random moments (the whole process group, or the main
  process alone) and rerun: the result holds every episode exactly once, equal to a clean run's,
  and no process of a killed run is left.
- SIGTERM to the benchmark and to training with Ray workers: no process is left 5 s later.
- Issue 35: two benchmarks on one output path at once (started together, and the second while
  the first is saving episodes): the second is refused, and no finished episode is lost; and a
  size bound, ``explore --gif`` of a 2,000-step office episode under a memory cap (``ulimit -v``):
  it finishes with at most ``MAX_GIF_FRAMES`` frames.

Minutes on two shared cores, so behind the ``faults`` marker: the default ``pytest -q``
deselects it (``addopts`` in pyproject.toml) and CI runs ``pytest -q -m faults
tests/test_faults.py``. Each test prints its counts (kills, loadable checkpoints, processes left).
"""

from __future__ import annotations

import json
import os
import random
import re
import resource
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

import deepexplore.rl.train as train_module
from deepexplore.bench import partial_path
from deepexplore.cli import main as cli_main
from deepexplore.policy.checkpoint import POLICY_FORMAT, RUN_FORMAT, CheckpointError, load_checkpoint
from deepexplore.rl.collector import RayCollector
from deepexplore.rl.imitation import SHARD_FORMAT
from deepexplore.rl.train import train
from deepexplore.rl.train_config import TrainConfig
from deepexplore.viz import MAX_GIF_FRAMES

pytestmark = [pytest.mark.faults,
              pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads processes from /proc")]

TINY_NET = {"n_layers": 1, "embed_dim": 16, "n_heads": 2, "ff_dim": 32}
SMALL_EVAL = "generated:0:width=320,height=240,room_count=2-3"  # a quick evaluation and baseline
TINY = dict(workers=0, eval_maps=1, eval_spec=SMALL_EVAL, max_hours=0.2, episode_steps=12, learning_starts=20,
            batch_size=4, buffer_size=200, updates_per_episode=2, dagger_episodes=1, dagger_updates=2,
            dagger_max_steps=15, bc_batch=4, precision="fp32", teacher="nearest")


def tiny_config(tmp_path: Path, **kw) -> TrainConfig:
    return TrainConfig(**{"run_dir": str(tmp_path / "run"), "net": TINY_NET, **TINY, **kw})


def train_argv(run: Path, **kw) -> list[str]:
    """``deepexplore train`` arguments of the tiny run, with ``kw`` (TrainConfig names) on top."""
    argv = ["train", "--run-dir", str(run), "--net", json.dumps(TINY_NET)]
    for name, value in {**TINY, **kw}.items():
        argv += ["--" + name.replace("_", "-"), str(value)]
    return argv


def cli_command(argv: list[str]) -> list[str]:
    return [sys.executable, "-m", "deepexplore.cli", *argv]


def tail(path: Path, chars: int = 3000) -> str:
    return path.read_text(errors="replace")[-chars:] if path.exists() else "(no log)"


# ------------------------------------------------------------------------------------- processes
def process_table() -> dict[int, tuple[int, int, str, int]]:
    """pid -> (parent pid, process group, state, start time) of every process, from /proc."""
    table = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_text().rpartition(")")[2].split()
        except OSError:
            continue
        table[int(entry.name)] = (int(fields[1]), int(fields[2]), fields[0], int(fields[19]))
    return table


def descendants(root: int, table: dict | None = None) -> set[int]:
    table = process_table() if table is None else table
    children: dict[int, list[int]] = {}
    for pid, (ppid, *_) in table.items():
        children.setdefault(ppid, []).append(pid)
    found, todo = set(), [root]
    while todo:
        for child in children.get(todo.pop(), []):
            if child not in found:
                found.add(child)
                todo.append(child)
    return found


def cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


class ProcessWatch:
    """Every process that is, at any moment while watched, ``root`` itself, one of its descendants
    or a member of its process group; :meth:`alive` says which of them still run (not zombies).

    Polled, so that a process reparented to init when its parent dies is still known."""

    def __init__(self, root: int, period: float = 0.05) -> None:
        self.root, self.period = root, period
        self.seen: dict[int, int] = {}  # pid -> start time (a reused pid is another process)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._poll, daemon=True)
        self._thread.start()

    def _poll(self) -> None:
        while not self._stop.is_set():
            self.scan()
            time.sleep(self.period)

    def scan(self) -> None:
        table = process_table()
        for pid in descendants(self.root, table) | {p for p, row in table.items() if row[1] == self.root} | {
                self.root}:
            if pid in table:
                self.seen.setdefault(pid, table[pid][3])

    def alive(self) -> list[int]:
        table = process_table()
        return sorted(p for p, start in self.seen.items()
                      if p in table and table[p][3] == start and table[p][2] != "Z")

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()

    def kill_all(self) -> None:
        """Clean up after a failure: SIGKILL whatever of ours is still running."""
        for pid in self.alive():
            try:
                os.kill(pid, signal.SIGKILL)
            except OSError:
                pass


def left_after(watch: ProcessWatch, signalled_at: float, seconds: float = 5.0) -> list[int]:
    """The watched processes still running ``seconds`` after the signal (returns early once none are)."""
    while watch.alive() and time.monotonic() < signalled_at + seconds:
        time.sleep(0.05)
    return watch.alive()


# ------------------------------------------------------------------------ 1. kill -9 of training
# Starting `deepexplore train` costs 5-15 s on two busy cores (torch, numba), far more than the
# 0.5-4 s each kill waits, so the killed trainers are forked from a process that has imported
# the trainer once: each child runs the CLI's `train` from argument parsing on, in a process of
# its own, and dies by SIGKILL. The last resume is a fresh `deepexplore train` process.
FORK_SERVER = r"""
import json, os, sys, traceback
from deepexplore.cli import main
import deepexplore.rl.train  # noqa: F401  (torch, numba and the trainer, before any fork)
print("ready", flush=True)
for line in sys.stdin:
    request = json.loads(line)
    pid = os.fork()
    if pid == 0:
        code = 70
        try:
            fd = os.open(request["log"], os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
            os.dup2(fd, 1)
            os.dup2(fd, 2)
            sys.argv = ["deepexplore", *request["argv"]]
            code = main(request["argv"])
        except SystemExit as e:
            code = e.code if isinstance(e.code, int) else 2
            if not isinstance(e.code, int):
                print(e.code, file=sys.stderr)
        except BaseException:
            traceback.print_exc()
        finally:
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(code if isinstance(code, int) else 1)
    print(json.dumps({"pid": pid}), flush=True)
    print(json.dumps({"exit": os.waitstatus_to_exitcode(os.waitpid(pid, 0)[1])}), flush=True)
"""

TRAIN_KILLS = 22  # the first half in the DAgger phase, the rest in the SAC phase


def stamp(path: Path) -> tuple[int, int] | None:
    """Which file is at ``path`` now (an atomic save replaces it by a new inode)."""
    try:
        st = path.stat()
    except FileNotFoundError:
        return None
    return st.st_ino, st.st_mtime_ns


def load_run_files(run: Path) -> tuple[dict, list[str]]:
    """Load every checkpoint-like file of the run; returns the run checkpoint and the failures."""
    failures, ckpt = [], {}
    files = [(run / "checkpoint.pt", RUN_FORMAT, True), (run / "policy.pt", POLICY_FORMAT, False),
             (run / "best.pt", POLICY_FORMAT, False), (run / "buffer.pt", "deepexplore-buffer-v1", False)]
    files += [(f, SHARD_FORMAT, False) for f in sorted((run / "dagger_data").glob("iter-*.pt"))]
    for path, kind, required in files:
        if not path.exists():
            if required:
                failures.append(f"{path.name}: missing")
            continue
        try:
            obj = load_checkpoint(path, kind)
        except CheckpointError as e:
            failures.append(f"{path.name}: {e}")
            continue
        if path.name == "checkpoint.pt":
            ckpt = obj
    return ckpt, failures


COUNTERS = ("dagger_iterations", "bc_updates", "sac_episodes", "sac_updates")


class ForkServer:
    """The process that forks the trainers (see FORK_SERVER)."""

    def __init__(self, log: Path) -> None:
        self.log = log
        with open(log, "w") as err:
            self.proc = subprocess.Popen([sys.executable, "-c", FORK_SERVER], stdin=subprocess.PIPE,
                                         stdout=subprocess.PIPE, stderr=err, text=True)
        assert self.proc.stdout.readline().strip() == "ready", tail(log)

    def start(self, argv: list[str], log: Path) -> int:
        """Fork a trainer running ``deepexplore ARGV`` (output to ``log``); its pid."""
        self.proc.stdin.write(json.dumps({"argv": argv, "log": str(log)}) + "\n")
        self.proc.stdin.flush()
        return json.loads(self.proc.stdout.readline())["pid"]

    def exit_code(self) -> int:
        """Wait for the last trainer to end: its exit code (-9: killed by SIGKILL)."""
        return json.loads(self.proc.stdout.readline())["exit"]

    def close(self) -> None:
        self.proc.stdin.close()
        self.proc.wait(timeout=30)


def kill_loop(server: ForkServer, run: Path, logs: Path, rng: random.Random) -> dict:
    """``TRAIN_KILLS`` trainers started (or resumed) and killed; the counts, and the first failure."""
    stats = dict.fromkeys(("kills", "loadable", "after_checkpoint", "from_start", "wrote", "mid_write"), 0)
    stats["progress"], stats["failure"] = dict.fromkeys(COUNTERS, 0), None
    ckpt_path = run / "checkpoint.pt"
    for i in range(TRAIN_KILLS):
        phase = {"dagger_iterations": 100_000} if i < TRAIN_KILLS // 2 else {"dagger_iterations": 0}
        argv = train_argv(run, checkpoint_minutes=0.001, sac_episodes=100_000, **phase)
        argv += ["--resume"] if ckpt_path.exists() else []
        log = logs / f"{i:02d}.txt"
        before, temporaries = stamp(ckpt_path), set(run.rglob("*.tmp"))
        pid = server.start(argv, log)
        started = time.monotonic()
        # The first kill waits for a checkpoint (a run killed before its first one has nothing to
        # load); later ones wait from the start (often while the resume loads) or from the first
        # checkpoint this process writes.
        if i == 0 or rng.random() < 0.5:
            stats["after_checkpoint"] += 1
            while stamp(ckpt_path) == before:
                try:
                    os.kill(pid, 0)
                except ProcessLookupError:
                    break  # ended by itself: the exit code says how
                assert time.monotonic() < started + 120, f"trainer {i} wrote no checkpoint in 120 s:\n{tail(log)}"
                time.sleep(0.01)
        else:
            stats["from_start"] += 1
        time.sleep(rng.uniform(0.5, 4.0))
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        code = server.exit_code()
        if code != -signal.SIGKILL:  # e.g. a resume that refused the last checkpoint
            stats["failure"] = f"trainer {i} ended by itself with exit code {code} before the kill:\n{tail(log)}"
            return stats
        stats["kills"] += 1
        stats["wrote"] += stamp(ckpt_path) != before
        stats["mid_write"] += bool(set(run.rglob("*.tmp")) - temporaries)  # the kill landed inside a save
        ckpt, bad = load_run_files(run)
        if bad:
            stats["failure"] = f"after kill {i}: " + "; ".join(bad)
            return stats
        stats["loadable"] += 1
        counters = {k: ckpt["counters"][k] for k in COUNTERS}
        # Each restart resumed from the last checkpoint: nothing saved is ever lost.
        if any(counters[k] < stats["progress"][k] for k in COUNTERS):
            stats["failure"] = f"after kill {i}: counters went back from {stats['progress']} to {counters}"
            return stats
        stats["progress"] = counters
    return stats


def test_kill_9_of_training_never_leaves_an_unloadable_checkpoint(tmp_path, capsys):
    run, logs = tmp_path / "run", tmp_path / "logs"
    logs.mkdir()
    t0 = time.monotonic()
    server = ForkServer(tmp_path / "fork_server.txt")
    try:
        stats = kill_loop(server, run, logs, random.Random(20))
    finally:
        server.close()
    with capsys.disabled():
        print(f"\n[faults] train kill -9: {stats['kills']} kills ({stats['after_checkpoint']} after the process's "
              f"first checkpoint, {stats['from_start']} from its start; {stats['wrote']} after it wrote one, "
              f"{stats['mid_write']} inside a save), {stats['loadable']} loadable ({time.monotonic() - t0:.0f} s)")
    assert stats["failure"] is None, stats["failure"]
    assert stats["kills"] == stats["loadable"] >= 20
    progress = stats["progress"]
    assert progress["dagger_iterations"] > 0 and progress["sac_episodes"] > 0, progress  # both phases were killed

    # The last resume, run to completion in a fresh `deepexplore train` process.
    target = progress["sac_episodes"] + 2
    final_log = logs / "final.txt"
    with open(final_log, "w") as out:
        done = subprocess.run(cli_command(train_argv(run, dagger_iterations=0, sac_episodes=target) + ["--resume"]),
                              stdout=out, stderr=out, timeout=240)
    assert done.returncode == 0, tail(final_log)
    final = load_checkpoint(run / "checkpoint.pt", RUN_FORMAT)["counters"]
    assert final["sac_episodes"] == target
    assert final["dagger_iterations"] == progress["dagger_iterations"] and final["bc_updates"] == progress["bc_updates"]
    assert final["sac_updates"] >= progress["sac_updates"]
    with capsys.disabled():
        print(f"[faults] train: the final --resume ran from {progress['sac_episodes']} to {target} SAC episodes "
              f"({time.monotonic() - t0:.0f} s in all)")


# -------------------------------------------------------------- 2. a Ray worker killed mid-episode
def test_a_ray_worker_killed_mid_episode_is_replaced_and_the_run_finishes(tmp_path, monkeypatch, capsys):
    ray = pytest.importorskip("ray")
    collectors: list[RayCollector] = []

    class Recorded(RayCollector):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            collectors.append(self)

    monkeypatch.setattr(train_module, "RayCollector", Recorded)
    killed: list[tuple[int, str]] = []
    stop = threading.Event()

    def kill_a_worker_mid_episode() -> None:
        me = os.getpid()  # only this process's Ray: actors are children of its raylet
        while not stop.is_set():
            for pid in descendants(me):
                title = cmdline(pid)
                if title.startswith("ray::_RayWorker.sac_episode"):  # Ray's title while the call runs
                    os.kill(pid, signal.SIGKILL)
                    killed.append((pid, title.strip()))
                    return
            time.sleep(0.01)

    killer = threading.Thread(target=kill_a_worker_mid_episode, daemon=True)
    killer.start()
    episodes = 8
    t0 = time.monotonic()
    try:
        run = train(tiny_config(tmp_path, workers=2, sac_episodes=episodes))
    finally:
        stop.set()
        killer.join()
        if ray.is_initialized():
            ray.shutdown()
    assert killed, "no Ray worker was seen playing an episode"
    replaced = collectors[-1].replaced
    counters = load_checkpoint(run / "checkpoint.pt", RUN_FORMAT)["counters"]
    with capsys.disabled():
        print(f"\n[faults] Ray worker kill -9: killed pid {killed[0][0]} ({killed[0][1]}), replaced {replaced}, "
              f"run finished with {counters['sac_episodes']} of {episodes} SAC episodes "
              f"({time.monotonic() - t0:.0f} s)")
    assert replaced >= 1
    assert counters["sac_episodes"] == episodes


# ------------------------------------------------------------ 3. the benchmark killed and rerun
BENCH = ["benchmark", "--planners", "nearest,utility", "--maps", "generated:0-5", "--max-steps", "30",
         "--workers", "2"]
EPISODES = [(f"generated:{m}", p) for m in range(6) for p in ("nearest", "utility")]
BENCH_KILLS = 6
WALL_CLOCK = ("planning_ms_median", "planning_ms_p95", "planning_ms_mean", "planning_ms", "setup_ms")


def logged_keys(log: Path) -> list[tuple[str, str]]:
    """The (map, planner) of every complete record line of a benchmark log (the header skipped)."""
    if not log.exists():
        return []
    data = log.read_bytes()
    lines = data[:data.rfind(b"\n") + 1].split(b"\n")[1:-1]
    return [(r["map"], r["planner"]) for r in map(json.loads, lines)]


def comparable(records: list[dict]) -> list[dict]:
    return [{k: v for k, v in r.items() if k not in WALL_CLOCK} for r in records]


def test_benchmark_killed_at_random_then_rerun_has_every_episode_once(tmp_path, capsys):
    rng = random.Random(3)
    out = tmp_path / "out.json"
    log, err = partial_path(out), tmp_path / "stderr.txt"
    command = cli_command(BENCH + ["--json", str(out)])
    kills, saved_after, left = [], [], []
    t0 = time.monotonic()
    for i in range(BENCH_KILLS):
        before = len(logged_keys(log))
        with open(err, "w") as stderr:
            proc = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=stderr, start_new_session=True)
        watch = ProcessWatch(proc.pid)
        try:
            # A random moment in the start-up (imports, the pool), or just after the run saved an
            # episode of its own, while there are episodes left to interrupt.
            mid = i % 3 != 1 and len(EPISODES) - before >= 6
            if mid:
                while len(logged_keys(log)) == before:
                    assert proc.poll() is None and time.monotonic() < t0 + 300, tail(err)
                    time.sleep(0.01)
                time.sleep(rng.uniform(0.0, 0.3))
            else:
                time.sleep(rng.uniform(0.3, 3.0))
            whole_group = i % 2 == 0  # or the main process alone: its workers must end with it
            if whole_group:
                os.killpg(proc.pid, signal.SIGKILL)
            else:
                proc.send_signal(signal.SIGKILL)
            killed_at = time.monotonic()
            assert proc.wait(timeout=30) == -signal.SIGKILL, f"run {i} ended before the kill:\n{tail(err)}"
            left.append(len(left_after(watch, killed_at)))
        finally:
            watch.stop()
            watch.kill_all()
        keys = logged_keys(log)
        assert len(keys) == len(set(keys)), f"an episode logged twice after kill {i}: {keys}"
        kills.append(("mid" if mid else "start") + ("/group" if whole_group else "/main"))
        saved_after.append(len(keys))
    assert saved_after[-1] > 0  # the kills interrupted runs that had saved episodes: the rerun resumes

    done = subprocess.run(command, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    assert f"resuming: {saved_after[-1]} of {len(EPISODES)} episodes" in done.stderr
    episodes = json.loads(out.read_text())["episodes"]
    assert sorted((r["map"], r["planner"]) for r in episodes) == sorted(EPISODES)  # each exactly once
    assert not log.exists()  # every output written: the log is gone

    clean = tmp_path / "clean.json"
    assert cli_main(BENCH + ["--json", str(clean)]) == 0
    assert comparable(episodes) == comparable(json.loads(clean.read_text())["episodes"])
    with capsys.disabled():
        print(f"\n[faults] benchmark kill -9: {len(kills)} kills ({', '.join(kills)}), episodes saved after each "
              f"{saved_after} of {len(EPISODES)}, processes left 5 s after each {left}; rerun finished with "
              f"{len(episodes)} episodes, each once, equal to a clean run ({time.monotonic() - t0:.0f} s)")
    assert left == [0] * BENCH_KILLS


# ---------------------------------------------------------------------- 4. orphans after SIGTERM
def sigterm_and_count(proc: subprocess.Popen, watch: ProcessWatch) -> tuple[int, int, int | None]:
    """SIGTERM to the main process alone: (processes seen, processes left 5 s later, its exit code
    or None if it is still running 30 s later)."""
    watch.scan()
    seen = len(watch.seen)
    proc.send_signal(signal.SIGTERM)
    left = left_after(watch, time.monotonic())
    try:
        code = proc.wait(timeout=30)
    except subprocess.TimeoutExpired:
        code = None
    return seen, len(left), code


def test_no_process_is_left_5_s_after_sigterm(tmp_path, capsys):
    counts = {}
    # The benchmark, once it has saved an episode: a rollout episode (~30 s) is then running, so a
    # worker that is not stopped outlives the 5 s.
    out, err = tmp_path / "b.json", tmp_path / "bench.txt"
    with open(err, "w") as stderr:
        proc = subprocess.Popen(cli_command(["benchmark", "--planners", "nearest,rollout", "--maps", "generated:0-5",
                                             "--workers", "2", "--json", str(out)]),
                                stdout=subprocess.DEVNULL, stderr=stderr, start_new_session=True)
    watch = ProcessWatch(proc.pid)
    try:
        deadline = time.monotonic() + 120
        while not logged_keys(partial_path(out)):
            assert proc.poll() is None and time.monotonic() < deadline, tail(err)
            time.sleep(0.02)
        counts["benchmark"] = sigterm_and_count(proc, watch)
    finally:
        watch.stop()
        watch.kill_all()

    # Training with two Ray workers, once one of them plays an episode.
    run, err = tmp_path / "run", tmp_path / "train.txt"
    with open(err, "w") as stderr:
        proc = subprocess.Popen(cli_command(train_argv(run, workers=2, sac_episodes=100_000)),
                                stdout=subprocess.DEVNULL, stderr=stderr, start_new_session=True)
    watch = ProcessWatch(proc.pid)
    try:
        deadline = time.monotonic() + 180
        while not any(cmdline(p).startswith("ray::_RayWorker.sac_episode") for p in descendants(proc.pid)):
            assert proc.poll() is None and time.monotonic() < deadline, tail(err)
            time.sleep(0.05)
        counts["train"] = sigterm_and_count(proc, watch)
    finally:
        watch.stop()
        watch.kill_all()
    with capsys.disabled():
        print(f"\n[faults] processes left 5 s after SIGTERM: benchmark {counts['benchmark'][1]} (of "
              f"{counts['benchmark'][0]} seen), train with 2 Ray workers {counts['train'][1]} (of "
              f"{counts['train'][0]} seen)")
    assert counts["benchmark"][1] == 0 and counts["train"][1] == 0
    # Each stopped as a signal should stop it: the shell's code, and its one line.
    assert counts["benchmark"][2] == 128 + signal.SIGTERM, tail(tmp_path / "bench.txt")
    assert "interrupted (SIGTERM)" in (tmp_path / "bench.txt").read_text()
    assert counts["train"][2] == 128 + signal.SIGTERM, tail(tmp_path / "train.txt")
    assert "stopped by SIGTERM" in (tmp_path / "train.txt").read_text()


# ------------------------------------------------------------------ 5. two writers, a size bound
# 200 episodes (--n 100, the default), ~6 s of playing on one worker: long enough for a second run to start mid-way.
WRITERS = ["benchmark", "--planners", "nearest,utility", "--maps", "generated:0-99", "--workers", "1"]
WRITER_EPISODES = sorted((f"generated:{m}", p) for m in range(100) for p in ("nearest", "utility"))
IN_USE = "is in use: another benchmark is writing this record log"


def test_two_benchmarks_on_one_output_path_refuse_the_second_and_lose_no_episode(tmp_path, capsys):
    """Issue 35: a second benchmark on the same --json deleted the first's .partial.jsonl (34
    finished episodes lost). Started together, one run takes the log and the other is refused;
    started while the first is saving episodes, the second is refused at once and every episode
    the first had saved is still in its log; either way the first finishes with each episode once."""
    out = tmp_path / "two.json"
    log = partial_path(out)
    command = cli_command(WRITERS + ["--json", str(out)])
    t0 = time.monotonic()

    def start(name: str) -> tuple[subprocess.Popen, Path]:
        err = tmp_path / f"{name}.txt"
        with open(err, "w") as stderr:
            return subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=stderr, start_new_session=True), err

    # 1. Both at once.
    runs = [start("a"), start("b")]
    try:
        codes = [proc.wait(timeout=300) for proc, _ in runs]
    finally:
        for proc, _ in runs:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
    assert sorted(codes) == [0, 2], [(c, tail(e)) for c, (_, e) in zip(codes, runs, strict=True)]
    refused = runs[codes.index(2)][1].read_text()
    assert IN_USE in refused and "Traceback" not in refused, refused[-2000:]
    first = json.loads(out.read_text())["episodes"]
    assert sorted((r["map"], r["planner"]) for r in first) == WRITER_EPISODES  # each exactly once
    assert not log.exists()
    together_s = time.monotonic() - t0

    # 2. The second while the first is saving episodes.
    out.unlink()
    one, one_err = start("first")
    try:
        deadline = time.monotonic() + 120
        while not logged_keys(log):
            assert one.poll() is None and time.monotonic() < deadline, tail(one_err)
            time.sleep(0.02)
        saved_before = set(logged_keys(log))
        two, two_err = start("second")
        assert two.wait(timeout=120) == 2, tail(two_err)
        still_running = one.poll() is None
        saved_after = set(logged_keys(log))
        assert still_running, "the first run finished before the second was refused: make the run longer"
        assert saved_before <= saved_after, f"episodes lost: {sorted(saved_before - saved_after)}"
        assert IN_USE in two_err.read_text(), tail(two_err)
        assert one.wait(timeout=300) == 0, tail(one_err)
    finally:
        if one.poll() is None:
            os.killpg(one.pid, signal.SIGKILL)
    episodes = json.loads(out.read_text())["episodes"]
    assert sorted((r["map"], r["planner"]) for r in episodes) == WRITER_EPISODES
    assert comparable(episodes) == comparable(first)
    assert not log.exists()
    with capsys.disabled():
        print(f"\n[faults] two writers: started together, rc {codes}, {len(first)} episodes each once "
              f"({together_s:.0f} s); second started with {len(saved_before)} saved: refused, "
              f"{len(saved_after)} saved then, none lost, first finished with {len(episodes)}")


GIF_MEMORY_CAP = 3 * 2**30  # the bounded run peaks near 2 GB of address space; every frame would need ~4 GB


def test_explore_gif_of_a_long_office_episode_stays_bounded_under_a_memory_cap(tmp_path, capsys):
    """Issue 35: ``explore --profile large --map office:3 --gif`` held every frame of its ~2,000
    to 3,000 steps (7.4 GB) and wrote no GIF. Under ``ulimit -v`` 3 GB it finishes and the GIF has
    at most MAX_GIF_FRAMES frames (~40 s on two shared cores)."""
    from PIL import Image

    def cap() -> None:
        resource.setrlimit(resource.RLIMIT_AS, (GIF_MEMORY_CAP, GIF_MEMORY_CAP))
    gif = tmp_path / "office3.gif"
    t0 = time.monotonic()
    res = subprocess.run(cli_command(["explore", "--profile", "large", "--map", "office:3", "--gif", str(gif)]),
                         capture_output=True, text=True, timeout=300, preexec_fn=cap,
                         env={**os.environ, "OMP_NUM_THREADS": "1"})
    wall = time.monotonic() - t0
    assert res.returncode == 0, (res.stdout[-2000:], res.stderr[-3000:])
    m = re.search(r"wrote \S+ \((\d+) frames: one in (\d+) of ([\d,]+) steps and the last", res.stdout)
    assert m, res.stdout[-2000:]
    frames, stride, steps = int(m[1]), int(m[2]), int(m[3].replace(",", ""))
    assert steps > MAX_GIF_FRAMES and 2 <= frames <= MAX_GIF_FRAMES and stride > 1, m[0]
    with Image.open(gif) as im:
        assert 2 <= im.n_frames <= frames  # the writer may merge identical frames
    with capsys.disabled():
        print(f"\n[faults] explore --gif of office:3 under a {GIF_MEMORY_CAP >> 30} GB address-space cap: "
              f"{steps} steps, {frames} frames kept (one in {stride}), {wall:.0f} s")

