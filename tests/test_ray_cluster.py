"""The benchmark and training's data collection on a real two-node Ray cluster (``-m ray``).

A head and a second node, each its own ``ray start --block`` with its own ports and
temporary directory, on loopback, started from a directory of their own (so the workers'
working directory is not the driver's: a relative map path resolves on the driver alone,
and only shipping makes it playable). Both are stopped by PID at the end, and the last test
checks that no process of the cluster is left. Run by ``.ci/run``; about a minute on 2 cores.
The unmarked tests at the top need no cluster and run with the default suite.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

import deepexplore
from deepexplore.bench.cluster import ClusterError, connect
from deepexplore.cli import main

RAY = str(Path(sys.executable).with_name("ray"))
CLI = [sys.executable, "-m", "deepexplore.cli"]
# What differs between two runs of the same episodes: wall-clock times (planning, set-up).
WALL_CLOCK = {"planning_ms", "planning_ms_median", "planning_ms_p95", "setup_ms"}
SMALL = ["--profile", "small", "--motion", "discrete"]
MARK = "DEEPEXPLORE_TEST_RAY_CLUSTER"
TINY_NET = json.dumps({"n_layers": 1, "embed_dim": 16, "n_heads": 2, "ff_dim": 32})


# ---------------------------------------------------------------------------------------------
# Without a cluster: refused at once, with the fix in the message


def test_workers_with_address_refused(capsys):
    assert main(["benchmark", "--maps", "generated:0-1", "--planners", "nearest", "--workers", "2",
                 "--address", "127.0.0.1:6379"]) == 2
    err = capsys.readouterr().err
    assert "with --address the cluster's CPUs set how many episodes run at once: leave --workers out" in err


def test_no_cluster_at_the_address_is_one_line_at_once(capsys):
    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    t0 = time.monotonic()
    assert main(["benchmark", "--maps", "generated:0-1", "--planners", "nearest", *SMALL,
                 "--address", f"127.0.0.1:{port}"]) == 2
    assert time.monotonic() - t0 < 30  # ray.init alone retries such an address for minutes
    err = capsys.readouterr().err
    assert err.startswith(f"error: no Ray cluster answers at 127.0.0.1:{port}") and "ray start --head" in err
    assert err.count("\n") == 1
    with pytest.raises(ClusterError, match="is not HOST:PORT"):
        connect("head-without-port")


# ---------------------------------------------------------------------------------------------
# The cluster


def _free_ports(n: int) -> list[int]:
    socks = [socket.socket() for _ in range(n)]
    try:
        for s in socks:
            s.bind(("127.0.0.1", 0))
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def _node_flags(ports: list[int]) -> list[str]:
    """Every port a node opens, its own, so that two nodes (and other clusters) share the host."""
    nm, om, mw, da, dg, me, re = ports
    return ["--node-ip-address", "127.0.0.1", "--num-cpus", "1", "--object-store-memory", str(100 << 20),
            "--node-manager-port", str(nm), "--object-manager-port", str(om),
            "--min-worker-port", str(mw), "--max-worker-port", str(mw + 30),
            "--dashboard-agent-listen-port", str(da), "--dashboard-agent-grpc-port", str(dg),
            "--metrics-export-port", str(me), "--runtime-env-agent-port", str(re),
            "--disable-usage-stats", "--block"]


def _cluster_processes(mark: str) -> list[str]:
    """Live processes of the test's cluster: every one (gcs, raylet, agents, workers, which run in
    sessions of their own) inherits the marker the ``ray start`` commands got in their environment."""
    needle = f"{MARK}={mark}".encode()
    out = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            if needle not in (entry / "environ").read_bytes().split(b"\0"):
                continue
            stat = (entry / "stat").read_text()
            if stat[stat.rindex(")") + 2] != "Z":
                out.append(f"{entry.name} {(entry / 'cmdline').read_text().replace(chr(0), ' ')[:120]}")
        except (OSError, ValueError):
            continue
    return out


def _running_episodes(mark: str) -> list[int]:
    """PIDs of the cluster's Ray workers playing an episode now (their title names the task)."""
    return [int(line.split()[0]) for line in _cluster_processes(mark) if "ray::_episode_task" in line]


class Cluster:
    def __init__(self, root: Path) -> None:
        self.root = root
        p = _free_ports(17)
        self.address = f"127.0.0.1:{p[0]}"
        env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0", MARK: str(root)}
        self.procs: list[subprocess.Popen] = []
        head = [RAY, "start", "--head", "--port", str(p[0]), "--ray-client-server-port", str(p[1]),
                "--include-dashboard", "false", "--dashboard-port", str(p[2]), "--temp-dir", str(root / "h"),
                *_node_flags(p[3:10])]
        node = [RAY, "start", "--address", self.address, "--temp-dir", str(root / "n"), *_node_flags(p[10:17])]
        # cwd: the workers' working directory, not the driver's; a session of their own: a Ctrl-C on the
        # test run reaches the nodes only through the fixture's stop().
        self.procs.append(subprocess.Popen(head, cwd=root, env=env, stdout=open(root / "head.log", "w"),
                                           stderr=subprocess.STDOUT, start_new_session=True))
        self._wait_cpus(1, 60)
        self.procs.append(subprocess.Popen(node, cwd=root, env=env, stdout=open(root / "node.log", "w"),
                                           stderr=subprocess.STDOUT, start_new_session=True))
        self._wait_cpus(2, 60)

    def _wait_cpus(self, cpus: int, timeout_s: float) -> None:
        """Until the cluster reports ``cpus`` CPUs (``ray status`` asks the head's GCS)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if any(p.poll() is not None for p in self.procs):
                raise RuntimeError(f"ray start ended early; see {self.root}/*.log")
            out = subprocess.run([RAY, "status", "--address", self.address], capture_output=True, text=True)
            if f"/{cpus}.0 CPU" in out.stdout:
                return
            time.sleep(1.0)
        raise RuntimeError(f"the cluster did not reach {cpus} CPUs in {timeout_s} s; see {self.root}/*.log")

    def stop(self) -> list[str]:
        """SIGTERM to each ``ray start --block`` (which ends its node's processes); returns what is left."""
        for p in reversed(self.procs):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in self.procs:
            try:
                p.wait(30)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)
        deadline = time.monotonic() + 15
        while (left := _cluster_processes(str(self.root))) and time.monotonic() < deadline:
            time.sleep(0.5)
        return left


@pytest.fixture(scope="module")
def cluster():
    # Short: Ray's unix sockets live under the temporary directory (a 107-byte path limit), which
    # pytest's tmp_path can pass.
    root = Path(tempfile.mkdtemp(prefix="dxray", dir="/tmp"))
    c = Cluster(root)
    try:
        yield c
    finally:
        for line in c.stop():  # the last test fails on these: end them, by PID, before leaving
            os.kill(int(line.split()[0]), signal.SIGKILL)
        shutil.rmtree(root, ignore_errors=True)


def cli(args: list[str], cwd: Path, **kw) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1] / "src")}
    return subprocess.run(CLI + args, cwd=cwd, env=env, capture_output=True, text=True, timeout=240, **kw)


def episodes(path: Path) -> list[dict]:
    return json.loads(path.read_text())["episodes"]


def same_but_wall_clock(a: list[dict], b: list[dict]) -> None:
    assert [(r["map"], r["planner"]) for r in a] == [(r["map"], r["planner"]) for r in b]
    for x, y in zip(a, b, strict=True):
        assert x.keys() == y.keys(), (x["map"], x["planner"])
        assert {k: v for k, v in x.items() if k not in WALL_CLOCK} == {k: v for k, v in y.items()
                                                                       if k not in WALL_CLOCK}


@pytest.mark.ray
def test_benchmark_on_the_cluster_equals_the_local_pool(cluster, tmp_path, monkeypatch):
    """Generated maps built on the workers; map files and a policy file only the driver can read
    (paths relative to the driver's directory), shipped: the records equal the local run's but for
    wall-clock times."""
    from deepexplore.maps import load_map
    from deepexplore.maps.loaders import save_ros_map

    (tmp_path / "maps").mkdir()
    save_ros_map(load_map("generated:7"), tmp_path / "maps" / "seven.yaml")
    for seed in (0, 1):
        save_ros_map(load_map(f"generated:{seed}"), tmp_path / "maps" / f"g{seed}.yaml")
    # A policy file only the driver can read, too (relative, like the maps): shipped as well.
    shutil.copy(Path(deepexplore.__file__).parent / "checkpoints" / "drl_compact.pt", tmp_path / "policy.pt")
    monkeypatch.chdir(tmp_path)  # the local pool runs here, in-process; the driver on the cluster in a process
    args = ["benchmark", "--maps", "maps", "--n", "3", "--planners", "nearest,utility,drl", "--checkpoint",
            "policy.pt", *SMALL, "--json"]
    assert main(args + ["local.json", "--workers", "2"]) == 0
    r = cli(args + ["ray.json", "--address", cluster.address], cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "with Ray tasks on the cluster at" in r.stdout
    local, ray_run = episodes(tmp_path / "local.json"), episodes(tmp_path / "ray.json")
    same_but_wall_clock(local, ray_run)
    assert len(ray_run) == 9 and all(rec["end_reason"] == "done" for rec in ray_run)
    # The shipped maps are the files: g0.yaml plays as generated:0 does (same cells, same start).
    assert main(["benchmark", "--maps", "generated:0-0", "--planners", "nearest", *SMALL, "--json", "g.json"]) == 0
    assert [r["distance"] for r in ray_run if r["map"] == "maps/g0.yaml" and r["planner"] == "nearest"] == \
        [r["distance"] for r in episodes(tmp_path / "g.json")]


@pytest.mark.ray
def test_both_nodes_play_and_a_worker_dying_twice_costs_one_episode(cluster):
    """Ray's retry of a lost worker, then the error record, through the benchmark's own dispatch;
    the episode function is the test's (one that ends its process on one map, every time)."""
    import ray

    from deepexplore.bench.cluster import ray_episodes
    from deepexplore.bench.jobs import Job
    from deepexplore.config import SMALL as SMALL_CONFIG

    starts = Path(cluster.root / "starts")
    starts.mkdir(exist_ok=True)

    def play(job, gridmap):  # defined here: cloudpickle ships it by value to the workers
        (starts / f"{job.map_spec.replace(':', '_')}-{os.getpid()}").touch()
        if job.map_spec == "generated:1":
            os._exit(1)
        node = ray.get_runtime_context().get_node_id()
        (starts / f"node-{node}").touch()
        deadline = time.monotonic() + 60  # hold the CPU until the other node plays one too
        while len(list(starts.glob("node-*"))) < 2 and time.monotonic() < deadline:
            time.sleep(0.05)
        return {"map": job.map_spec, "planner": job.planner, "node": node}

    jobs = [Job(f"generated:{i}", "nearest", SMALL_CONFIG, (), None) for i in range(4)]
    records = {r["map"]: r for r in ray_episodes(jobs, cluster.address, run_job=play)}
    assert not ray.is_initialized()  # the dispatch disconnects the driver it connected
    lost = records.pop("generated:1")
    assert lost["success"] is False and lost["end_reason"].startswith("error: WorkerLost: the Ray worker playing "
                                                                      "this episode died twice")
    assert len({r["node"] for r in records.values()}) == 2  # the head and the second node
    assert len(list(starts.glob("generated_1-*"))) == 2  # tried, and retried once


@pytest.mark.ray
def test_sigterm_cancels_the_tasks_keeps_the_records_and_a_killed_worker_is_retried(cluster, tmp_path, monkeypatch):
    """Generated maps (built on the workers) across the cluster, interrupted, resumed with a worker
    killed: the records equal the local pool's but for wall-clock times."""
    # nbvp: episodes of ~0.5 s, so that the run is still going when the signal comes and a worker is
    # caught playing one.
    args = ["benchmark", "--maps", "generated:0-7", "--n", "8", "--planners", "nearest,nbvp:seed=1", *SMALL,
            "--json", "out.json", "--address", cluster.address]
    log = tmp_path / "out.json.partial.jsonl"
    proc = subprocess.Popen(CLI + args, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and (not log.exists() or log.read_text().count("\n") < 3):
        time.sleep(0.1)  # the header and two episodes
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 143, err
    saved = log.read_text().count("\n") - 1
    assert 2 <= saved < 16 and f"interrupted (SIGTERM): {saved} of 16 episodes saved" in err
    deadline = time.monotonic() + 20  # cancelled with force: no worker goes on playing
    while _running_episodes(str(cluster.root)) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not _running_episodes(str(cluster.root))

    # The rerun resumes; a worker killed mid-episode is replaced and its episode played again.
    proc = subprocess.Popen(CLI + args, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    killed = None
    deadline = time.monotonic() + 120
    while killed is None and proc.poll() is None and time.monotonic() < deadline:
        busy = _running_episodes(str(cluster.root))
        if busy:
            os.kill(busy[0], signal.SIGKILL)
            killed = busy[0]
        time.sleep(0.05)
    out, err = proc.communicate(timeout=180)
    assert killed is not None, "no worker was caught playing an episode"
    assert proc.returncode == 0, err
    assert f"resuming: {saved} of 16 episodes already in" in err
    records = episodes(tmp_path / "out.json")
    assert len(records) == 16 and all(r["end_reason"] == "done" for r in records)
    monkeypatch.chdir(tmp_path)
    assert main(args[:-3] + ["local.json", "--workers", "2"]) == 0
    same_but_wall_clock(episodes(tmp_path / "local.json"), records)


@pytest.mark.ray
def test_dagger_round_on_the_cluster_and_its_resume(cluster, tmp_path):
    """Training's data collection with the same flag: Ray actors on both nodes label DAgger
    episodes on a map directory only the driver has (relative to its folder: shipped through the
    object store); a second invocation resumes the run and collects the next iteration's shard."""
    from deepexplore.maps import load_map
    from deepexplore.maps.loaders import save_ros_map
    (tmp_path / "maps").mkdir()
    for seed in range(3):
        save_ros_map(load_map(f"generated:{seed}"), tmp_path / "maps" / f"g{seed}.yaml")
    common = ["train", "--run-dir", "run", "--address", cluster.address, "--workers", "2", "--eval-maps", "1",
              "--maps", "maps", "--holdout", "1",
              "--dagger-episodes", "2", "--dagger-updates", "2", "--dagger-max-steps", "15", "--bc-batch", "4",
              "--teacher", "nearest", "--sac-episodes", "0", "--net", TINY_NET, "--precision", "fp32"]
    r = cli(common + ["--dagger-iterations", "1"], cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    r = cli(["train", "--run-dir", "run", "--resume", "--address", cluster.address, "--workers", "2",
             "--dagger-iterations", "2"], cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    shards = sorted(p.name for p in (tmp_path / "run" / "dagger_data").iterdir())
    assert shards == ["iter-00000.pt", "iter-00001.pt"]  # written only where labels came in


@pytest.mark.ray
def test_zz_the_cluster_stops_leaving_no_ray_process(cluster):
    """Last (by name and order): stop both nodes by PID; nothing of theirs may be left."""
    assert cluster.stop() == []
