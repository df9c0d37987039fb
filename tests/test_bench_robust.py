"""The benchmark loses nothing and hangs on nothing (issue 20): output paths and settings checked
before the first episode, each finished episode logged as it completes and resumed on a rerun,
a bad map reported without discarding the others, atomic final files, and SIGINT / SIGTERM
ending every process with one line saying what was saved."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

import deepexplore.bench.pool as bench_pool
import deepexplore.bench.runner as runner
import deepexplore.cli as cli
from deepexplore.bench import partial_path, run_benchmark
from deepexplore.bench.records import saved_pairs
from deepexplore.cli import main
from deepexplore.outputs import OutputPathError, atomic_output, check_output_path

FAST = ["--maps", "generated", "--n", "2", "--planners", "nearest,utility", "--max-steps", "5"]
FREE_RGBA, WALL_RGBA, YELLOW_RGBA = (195, 195, 194, 255), (127, 127, 127, 255), (255, 216, 0, 255)


def no_episodes(monkeypatch):
    """Make any episode (or the whole run) fail the test: what is checked must be checked first."""
    def boom(*args, **kwargs):
        raise AssertionError("an episode ran before the inputs were checked")
    monkeypatch.setattr(cli, "run_benchmark", boom)  # the command's own reference
    monkeypatch.setattr(bench_pool, "_run_job", boom)


def keys(records):
    return [(r["map"], r["planner"]) for r in records]


def drop_timing(records):
    return [{k: v for k, v in r.items() if "ms" not in k} for r in records]


# ---------------------------------------------------------------------------------------------
# 1. Output paths, checked before the first episode


@pytest.mark.parametrize("flag,path,fragment", [
    ("--json", "/proc/x.json", "cannot create files in /proc"),
    ("--csv", "/nonexistent/a.csv", "directory /nonexistent does not exist"),
    ("--json", "{tmp}", "is a directory"),
    ("--plot", "{tmp}/box.xyz", "unsupported file type '.xyz'"),
    ("--coverage", "{tmp}/cov.xyz", "unsupported file type '.xyz'"),
    ("--trajectories", "/nonexistent/t.png", "does not exist"),
    ("--records", "{tmp}", "is a directory"),
])
def test_output_paths_checked_before_any_episode(flag, path, fragment, tmp_path, capsys, monkeypatch):
    no_episodes(monkeypatch)
    path = path.format(tmp=tmp_path)
    assert main(["benchmark", *FAST, flag, path]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: {flag} {path}: ") and fragment in err
    assert err.count("\n") == 1 and "Traceback" not in err


def test_two_outputs_on_one_path_are_refused(tmp_path, capsys, monkeypatch):
    no_episodes(monkeypatch)
    same = str(tmp_path / "r.json")
    assert main(["benchmark", *FAST, "--json", same, "--csv", same]) == 2
    assert "--json and --csv both write" in capsys.readouterr().err


def test_check_output_path(tmp_path):
    assert check_output_path(tmp_path / "a.json", "--json") == tmp_path / "a.json"
    assert check_output_path("/dev/null", "--csv") == Path("/dev/null")  # written in place
    assert check_output_path(tmp_path / "a.PNG", "--plot", {"png"}).name == "a.PNG"
    with pytest.raises(OutputPathError, match=r"--png .*: unsupported file type '\(none\)'; end the name with one of"):
        check_output_path(tmp_path / "a", "--png", ["png", "gif"])
    with pytest.raises(OutputPathError, match="--json: the path is empty"):
        check_output_path("", "--json")
    (tmp_path / "f").write_text("x")
    with pytest.raises(OutputPathError, match="is not a directory"):
        check_output_path(tmp_path / "f" / "a.json", "--json")
    assert list(tmp_path.iterdir()) == [tmp_path / "f"]  # the probe leaves nothing behind


def test_atomic_output_keeps_the_old_file_on_failure(tmp_path):
    target = tmp_path / "r.json"
    target.write_text("old")
    with pytest.raises(RuntimeError), atomic_output(target) as tmp:
        tmp.write_text("half")
        raise RuntimeError("disk full")
    assert target.read_text() == "old" and list(tmp_path.iterdir()) == [target]
    with atomic_output(target) as tmp:
        assert tmp.parent == tmp_path and tmp.suffix == ".json"
        tmp.write_text("new")
    assert target.read_text() == "new" and list(tmp_path.iterdir()) == [target]
    assert target.stat().st_mode & 0o777 == 0o666 & ~_umask()


def _umask():
    mask = os.umask(0)
    os.umask(mask)
    return mask


def test_failing_csv_does_not_cost_the_json(tmp_path, capsys, monkeypatch):
    j, c = tmp_path / "r.json", tmp_path / "r.csv"

    def full_disk(records, path):
        raise OSError(28, "No space left on device")
    monkeypatch.setattr(cli, "write_csv", full_disk)
    assert main(["benchmark", *FAST, "--csv", str(c), "--json", str(j)]) == 1
    err = capsys.readouterr().err
    assert f"error: could not write --csv {c}: " in err and "No space left" in err
    assert len(json.loads(j.read_text())["episodes"]) == 4 and not c.exists()
    log = partial_path(j)  # kept: the CSV can still be written from it, without rerunning
    assert log.is_file() and "rerun the same command to write the outputs" in err
    monkeypatch.undo()
    t0 = time.time()
    assert main(["benchmark", *FAST, "--csv", str(c), "--json", str(j)]) == 0
    assert "resuming: 4 of 4 episodes" in capsys.readouterr().err and time.time() - t0 < 5
    with c.open() as f:
        assert len(list(csv.DictReader(f))) == 4
    assert not log.exists()


# ---------------------------------------------------------------------------------------------
# 2. Planner settings and counts, checked before the first episode


@pytest.mark.parametrize("planners,fragment", [
    ("nearest,utility:potential_scale=abc", "potential_scale=abc' is not a number"),
    (",", "names no planner"),
    ("", "names no planner"),
    ("nearest,nearest", "listed more than once"),
])
def test_bad_planner_lists_fail_before_any_episode(planners, fragment, capsys, monkeypatch):
    monkeypatch.setattr(bench_pool, "_run_job", lambda job: pytest.fail("an episode ran"))
    assert main(["benchmark", "--maps", "generated", "--n", "1", "--planners", planners]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error:") and fragment in err and "Traceback" not in err


@pytest.mark.parametrize("argv,fragment", [
    (["--n", "1", "--offset", "-3"], "--offset: must be a whole number >= 0, got '-3'"),
    (["--n", "0"], "--n: must be a whole number >= 1, got '0'"),
    (["--max-steps", "0"], "--max-steps: must be a whole number >= 1"),
    (["--workers", "0"], "--workers: must be a whole number from 1 to"),
    (["--workers", "-1"], "--workers: must be a whole number from 1 to"),
    (["--workers", "100000"], "per CPU here"),
])
def test_bad_counts_are_argument_errors(argv, fragment, capsys):
    with pytest.raises(SystemExit) as e:
        main(["benchmark", "--planners", "nearest", *argv])
    assert e.value.code == 2 and fragment in capsys.readouterr().err


@pytest.mark.parametrize("value", ["0", "-5", "1.5"])
def test_explore_max_steps_must_be_a_positive_whole_number(value, capsys):
    with pytest.raises(SystemExit) as e:
        main(["explore", "--planner", "nearest", "--map", "generated:0", "--max-steps", value])
    assert e.value.code == 2 and "--max-steps: must be a whole number >= 1" in capsys.readouterr().err


def test_offset_past_the_set_is_refused(capsys, tmp_path):
    for i in range(2):
        write_room(tmp_path / f"{i}.png")
    assert main(["benchmark", "--maps", str(tmp_path), "--offset", "5", "--n", "1", "--planners", "nearest"]) == 2
    assert "has no maps after --offset 5" in capsys.readouterr().err


# ---------------------------------------------------------------------------------------------
# 3. Workers


def test_workers_never_outnumber_episodes_and_warn_beyond_cpus(capsys, monkeypatch):
    started = []
    real = bench_pool.ProcessPoolExecutor

    def pool(max_workers, **kwargs):
        started.append(max_workers)
        return real(max_workers=max_workers, **kwargs)
    monkeypatch.setattr(bench_pool, "ProcessPoolExecutor", pool)
    monkeypatch.setattr(cli, "_available_cpus", lambda: 2)
    assert main(["benchmark", "--maps", "generated", "--n", "1", "--planners", "nearest", "--max-steps", "5",
                 "--workers", "8"]) == 0
    out, err = capsys.readouterr()
    assert started == [] and "with 1 worker(s)" in out  # one episode: run in this process
    assert "warning" not in err
    monkeypatch.setattr(cli, "_available_cpus", lambda: 1)
    assert main(["benchmark", *FAST, "--workers", "3"]) == 0
    out, err = capsys.readouterr()
    assert started == [3] and "with 3 worker(s)" in out
    assert "warning: --workers 3 is more than the 1 CPUs here" in err
    with pytest.raises(ValueError, match="workers must be a whole number >= 1"):
        run_benchmark(["nearest"], ["generated:0"], workers=0, progress=False)
    assert runner.worker_count(1000, 2) == 2 and runner.worker_count(2, 0) == 1


# ---------------------------------------------------------------------------------------------
# 4. Each episode logged as it finishes; a rerun resumes


def test_record_log_resumes_exactly_once(tmp_path, monkeypatch):
    log = tmp_path / "run.jsonl"
    maps, planners = ["generated:0", "generated:1"], ["nearest", "utility"]
    first = run_benchmark(planners, maps, max_steps=5, progress=False, records=log)
    lines = log.read_text().splitlines()
    assert len(lines) == 5 and json.loads(lines[0])["format"] == "deepexplore-benchmark-records"
    assert keys(first) == [(m, p) for m in maps for p in planners]
    assert drop_timing(first) == drop_timing(run_benchmark(planners, maps, max_steps=5, progress=False))

    ran = []
    real = bench_pool._run_job

    def counting(job):
        ran.append(job.key)
        return real(job)
    monkeypatch.setattr(bench_pool, "_run_job", counting)
    assert run_benchmark(planners, maps, max_steps=5, progress=False, records=log) == first and ran == []

    # A run killed mid-write: two records saved, the third torn halfway through its line.
    log.write_text("\n".join(lines[:3]) + "\n" + lines[3][: len(lines[3]) // 2])
    again = run_benchmark(planners, maps, max_steps=5, progress=False, records=log)
    assert ran == keys(first)[2:]
    assert keys(again) == keys(first) and drop_timing(again) == drop_timing(first)
    assert [json.loads(line) for line in log.read_text().splitlines()[1:3]] == first[:2]
    assert sorted(keys(json.loads(line) for line in log.read_text().splitlines()[1:])) == sorted(keys(first))

    with pytest.raises(ValueError, match=r"other settings \(max_steps\); rerun with the same settings"):
        run_benchmark(planners, maps, max_steps=6, progress=False, records=log)
    (tmp_path / "other.jsonl").write_text('{"hello": 1}\n')
    with pytest.raises(ValueError, match="is not a benchmark record log"):
        run_benchmark(planners, maps, progress=False, records=tmp_path / "other.jsonl")


def test_cli_keeps_a_partial_log_until_the_outputs_are_written(tmp_path, capsys):
    j = tmp_path / "r.json"
    # An earlier run stopped after one episode (same settings as the command below).
    run_benchmark(["nearest"], ["generated:0"], max_steps=5, progress=False, records=partial_path(j))
    assert main(["benchmark", *FAST, "--json", str(j)]) == 0
    assert "resuming: 1 of 4 episodes" in capsys.readouterr().err
    data = json.loads(j.read_text())
    assert keys(data["episodes"]) == [(f"generated:{i}", p) for i in range(2) for p in ("nearest", "utility")]
    assert not partial_path(j).exists()  # every record is in r.json now
    explicit = tmp_path / "keep.jsonl"
    assert main(["benchmark", *FAST, "--records", str(explicit)]) == 0
    assert len(explicit.read_text().splitlines()) == 5  # asked for: kept


# ---------------------------------------------------------------------------------------------
# 5. A bad map mid-run


def write_room(path: Path) -> None:
    """A 400 x 96 Dungeon-style PNG: a wall border around one long room, the start marker at
    one end (so the robot has to drive to see the other)."""
    a = np.empty((96, 400, 4), np.uint8)
    a[:] = WALL_RGBA
    a[16:80, 16:384] = FREE_RGBA
    a[40:56, 24:40] = YELLOW_RGBA
    Image.fromarray(a, "RGBA").save(path)


def test_bad_map_mid_run_keeps_the_other_episodes(tmp_path, capsys):
    maps = tmp_path / "maps"
    maps.mkdir()
    for i in range(4):
        write_room(maps / f"{i}.png")
    bad = maps / "2.png"
    bad.write_bytes(bad.read_bytes()[:60])  # truncated
    j, c = tmp_path / "r.json", tmp_path / "r.csv"
    argv = ["benchmark", "--maps", str(maps), "--n", "4", "--planners", "nearest,utility", "--json", str(j),
            "--csv", str(c)]
    assert main(argv) == 1
    out, err = capsys.readouterr()
    episodes = json.loads(j.read_text())["episodes"]
    assert keys(episodes) == [(str(maps / f"{i}.png"), p) for i in range(4) for p in ("nearest", "utility")]
    for e in episodes:
        if e["map"] == str(bad):
            assert e["success"] is False and e["end_reason"].startswith("error: ") and "2.png" in e["end_reason"]
        else:
            assert e["success"] is True and e["end_reason"] == "done"
    assert "2 episode(s) could not run" in out and "Traceback" not in err
    assert f"(map {bad}; planners nearest, utility)" in err and "only the 2 failed episode(s) run again" in err
    with c.open() as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0])[:3] == ["map", "planner", "distance"] and len(rows) == 8
    assert [r["end_reason"].startswith("error") for r in rows] == [False] * 4 + [True] * 2 + [False] * 2
    assert len(partial_path(j).read_text().splitlines()) == 1 + 6  # the errors are not logged: retried

    write_room(bad)  # fixed: the rerun plays only its two episodes
    assert main(argv) == 0
    assert "resuming: 6 of 8 episodes" in capsys.readouterr().err
    assert all(e["success"] for e in json.loads(j.read_text())["episodes"]) and not partial_path(j).exists()


def dies_on_map_1(job):
    """A worker that dies outright (as a segfault or the OOM killer would) on generated:1."""
    if job.map_spec == "generated:1":
        os._exit(1)
    return REAL_RUN_JOB(job)


REAL_RUN_JOB = bench_pool._run_job


def test_a_dead_worker_stops_the_run_and_keeps_what_finished(tmp_path, capsys, monkeypatch):
    j = tmp_path / "r.json"
    monkeypatch.setattr(bench_pool, "_run_job", dies_on_map_1)  # forked workers see it too
    argv = ["benchmark", *FAST, "--workers", "2", "--json", str(j)]
    assert main(argv) == 1
    err = capsys.readouterr().err
    assert "error: a worker process died" in err and f"finished episodes are in {partial_path(j)}" in err
    assert "Traceback" not in err and not j.exists()
    saved = saved_pairs(partial_path(j))
    assert all(m == "generated:0" for m, _ in saved)
    monkeypatch.undo()
    assert main(argv) == 0
    assert keys(json.loads(j.read_text())["episodes"]) == [(f"generated:{i}", p) for i in range(2)
                                                           for p in ("nearest", "utility")]


# ---------------------------------------------------------------------------------------------
# 7. end_reason in every record, JSON and CSV, both motions


@pytest.mark.parametrize("argv", [
    ["--maps", "generated", "--n", "1", "--max-steps", "5"],
    ["--profile", "large", "--maps", "office:1-1:width_m=40,height_m=30,corridors_x=1,corridors_y=1", "--n", "1",
     "--max-steps", "5"],
])
def test_end_reason_in_json_and_csv(argv, tmp_path):
    j, c = tmp_path / "r.json", tmp_path / "r.csv"
    assert main(["benchmark", *argv, "--planners", "nearest", "--json", str(j), "--csv", str(c)]) == 0
    [episode] = json.loads(j.read_text())["episodes"]
    with c.open() as f:
        [row] = list(csv.DictReader(f))
    # discrete: max_steps; the large profile's default motion (the robot engine): max_decisions
    assert episode["end_reason"] == row["end_reason"] in ("max_steps", "max_decisions")


# ---------------------------------------------------------------------------------------------
# 6. SIGINT / SIGTERM / SIGKILL with worker processes


def group_members(pgid: int) -> list[int]:
    """Live (not zombie) processes of a process group, from /proc."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_text().rpartition(")")[2].split()
        except OSError:
            continue
        if fields[0] != "Z" and int(fields[2]) == pgid:
            found.append(int(entry.name))
    return found


def start_benchmark(j: Path, n: int = 5) -> tuple[subprocess.Popen, list[int]]:
    """A two-worker benchmark of ``n`` maps in its own process group, once it has saved two
    episodes. A test that must interrupt it asks for more maps than it can finish before the
    signal lands (on a quiet machine 5 maps can end within the polling interval)."""
    cmd = [sys.executable, "-m", "deepexplore.cli", "benchmark", "--maps", "generated", "--n", str(n),
           "--planners", "nearest,utility", "--workers", "2", "--json", str(j)]
    env = {**os.environ, "NUMBA_CACHE_DIR": os.environ.get("NUMBA_CACHE_DIR", str(j.parent / "numba"))}
    # SIGINT at its default, as for a command typed in a terminal: a shell starts background
    # jobs with SIGINT ignored, and a Python started so never turns Ctrl-C into KeyboardInterrupt
    # (the tests would then time out when the suite itself runs in the background).
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                            start_new_session=True, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    log, deadline = partial_path(j), time.time() + 120
    while not (log.is_file() and log.read_text().count("\n") >= 2):
        assert proc.poll() is None and time.time() < deadline, proc.communicate()
        time.sleep(0.02)
    return proc, [p for p in group_members(proc.pid) if p != proc.pid]


def wait_gone(pgid: int, seconds: float) -> list[int]:
    deadline = time.time() + seconds
    while group_members(pgid) and time.time() < deadline:
        time.sleep(0.05)
    return group_members(pgid)


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads processes from /proc")
def test_sigterm_ends_every_process_and_a_rerun_resumes(tmp_path, capsys):
    j = tmp_path / "r.json"
    proc, workers = start_benchmark(j)
    assert len(workers) >= 1  # really interrupted with workers running
    t0 = time.time()
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=15)
    assert time.time() - t0 < 10 and proc.returncode == 128 + signal.SIGTERM
    assert wait_gone(proc.pid, 5) == []
    assert "Traceback" not in err
    line = err.strip().splitlines()[-1]
    assert line.startswith("interrupted (SIGTERM): ") and line.endswith(
        f"of 10 episodes saved to {partial_path(j)}; rerun the same command to resume")
    saved = int(line.split(": ")[1].split()[0])
    assert 1 <= saved < 10 and not j.exists()

    assert main(["benchmark", "--maps", "generated", "--n", "5", "--planners", "nearest,utility", "--workers", "2",
                 "--json", str(j)]) == 0
    assert f"resuming: {saved} of 10 episodes" in capsys.readouterr().err
    episodes = json.loads(j.read_text())["episodes"]
    assert keys(episodes) == [(f"generated:{i}", p) for i in range(5) for p in ("nearest", "utility")]


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads processes from /proc")
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGKILL])
def test_ctrl_c_and_kill_leave_no_process(sig, tmp_path):
    """Ctrl-C reaches the whole process group: the workers ignore it, the main process stops
    them and says so. SIGKILL gives the main process no say: the workers end with it."""
    j = tmp_path / "r.json"
    proc, _ = start_benchmark(j, n=60)
    if sig == signal.SIGINT:
        os.killpg(proc.pid, sig)
    else:
        proc.send_signal(sig)
    _, err = proc.communicate(timeout=15)
    assert proc.returncode == (130 if sig == signal.SIGINT else -signal.SIGKILL)
    assert wait_gone(proc.pid, 5) == []
    if sig == signal.SIGINT:
        assert "Traceback" not in err and err.strip().splitlines()[-1].startswith("interrupted (SIGINT): ")
    assert len(saved_pairs(partial_path(j))) >= 1  # what was saved reads back: a rerun resumes from it
