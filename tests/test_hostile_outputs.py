"""Issue 35 (round 2 of hostile inputs), outputs and sizes: one writer per record log (a second
benchmark on the same output path is refused at once, the first one's episodes kept), a file that
is not a record log never truncated, FIFOs refused before they are opened, a full disk under the
log a clean stop with every saved episode kept, and the episode count and an explore GIF's frames
bounded."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

import deepexplore.bench.pool as bench_pool
from _capped import run_capped
from deepexplore.bench import partial_path, run_benchmark
from deepexplore.bench.records import RecordLog, RecordLogBusy, record_problem, saved_pairs
from deepexplore.cli import main

FAST = ["--maps", "generated", "--n", "2", "--planners", "nearest", "--max-steps", "5"]


def no_episodes(monkeypatch):
    def boom(*args, **kwargs):
        raise AssertionError("an episode ran before the inputs were checked")
    monkeypatch.setattr(bench_pool, "_run_job", boom)


class Holder:
    """Another process holding the record log at ``path`` open, as a running benchmark does:
    its log is opened (locked) and has ``episodes`` records, and it waits until stopped."""

    def __init__(self, path: Path, episodes: int = 1) -> None:
        code = textwrap.dedent(f"""
            import sys
            from deepexplore.bench import run_benchmark
            from deepexplore.bench.records import RecordLog
            from deepexplore.bench.runner import run_settings
            from deepexplore.config import SMALL
            # One real episode, logged with the CLI's settings, then the log is held open.
            recs = run_benchmark(["nearest"], ["generated:0"], max_steps=5, progress=False)
            log = RecordLog({str(path)!r}, run_settings(SMALL, "discrete", 5, {{}}))
            log.open()
            for r in recs[:{episodes}]:
                log.append(r)
            print("held", flush=True)
            sys.stdin.readline()
            log.close()
        """)
        self.proc = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     text=True)
        assert self.proc.stdout.readline().strip() == "held"

    def release(self) -> None:
        self.proc.communicate("\n", timeout=60)
        assert self.proc.returncode == 0


# ------------------------------------------------------------ two writers
def test_a_second_benchmark_on_the_same_output_is_refused_and_loses_nothing(tmp_path, capsys, monkeypatch):
    """Two benchmarks with the same --json: the second deleted the first's .partial.jsonl (34
    finished episodes lost). Now it is refused before any episode, naming the log and the fix."""
    out = tmp_path / "r.json"
    log = partial_path(out)
    first = Holder(log)
    try:
        before = log.read_bytes()
        monkeypatch.setattr(bench_pool, "_run_job", lambda job: pytest.fail("the second run played an episode"))
        t0 = time.monotonic()
        assert main(["benchmark", *FAST, "--json", str(out)]) == 2
        err = capsys.readouterr().err
        assert time.monotonic() - t0 < 10  # refused at once, not after waiting for the lock
        assert f"error: {log} is in use: another benchmark is writing this record log" in err
        assert "--records FILE" in err and err.count("\n") == 1
        assert log.read_bytes() == before and saved_pairs(log) == {("generated:0", "nearest")}
        assert not out.exists()
        # The same through the API, on the explicit log.
        with pytest.raises(RecordLogBusy, match="is in use"):
            run_benchmark(["nearest"], ["generated:0"], max_steps=5, progress=False, records=log)
    finally:
        first.release()
    monkeypatch.undo()
    # Once the first run is done, the command resumes from its episode and finishes.
    assert main(["benchmark", *FAST, "--json", str(out)]) == 0
    assert "resuming: 1 of 2 episodes" in capsys.readouterr().err
    assert out.is_file() and not log.exists()


def test_a_run_refused_by_a_held_explicit_log_leaves_it_alone(tmp_path, capsys):
    log = tmp_path / "keep.jsonl"
    first = Holder(log)
    try:
        before = log.read_bytes()
        assert main(["benchmark", *FAST, "--records", str(log)]) == 2
        assert f"{log} is in use" in capsys.readouterr().err
        assert log.read_bytes() == before
    finally:
        first.release()


def test_one_process_may_nest_its_own_hold(tmp_path):
    """The CLI holds the log for the whole command and the run opens it inside: not refused."""
    from deepexplore.bench.records import hold
    log = tmp_path / "l.jsonl"
    with hold(log):
        run_benchmark(["nearest"], ["generated:0"], max_steps=5, progress=False, records=log)
        assert saved_pairs(log) == {("generated:0", "nearest")}
    with hold(tmp_path / "unused.jsonl"):
        pass
    assert not (tmp_path / "unused.jsonl").exists()  # a hold that logged nothing leaves no file


# ------------------------------------------------------------ a file that is not a log
@pytest.mark.parametrize("content", [b"my notes, one line and no newline", b"a\nb\n", b"\x00\x01binary",
                                     b'{"format": "something-else"}\n', b"[1, 2, 3]"])
def test_records_on_a_file_that_is_not_a_log_is_refused_and_left_as_it_was(tmp_path, capsys, monkeypatch, content):
    path = tmp_path / "notes.txt"
    path.write_bytes(content)
    no_episodes(monkeypatch)
    assert main(["benchmark", *FAST, "--records", str(path)]) == 2
    err = capsys.readouterr().err
    assert f"{path} exists but is not a benchmark record log (it was left as it is)" in err
    assert path.read_bytes() == content
    with pytest.raises(ValueError, match="is not a benchmark record log"):
        RecordLog(path, {}).open()
    assert path.read_bytes() == content


def test_a_torn_header_is_still_cut_off(tmp_path):
    """A log killed while its header was written (no newline yet) is the one unterminated first
    line that may be dropped."""
    path = tmp_path / "l.jsonl"
    path.write_bytes(b'{"format": "deepexplore-benchmark-rec')
    assert RecordLog(path, {"a": 1}).open() == {}
    assert path.read_text().startswith('{"format": "deepexplore-benchmark-records", "version": 1')


# ------------------------------------------------------------ FIFOs
def _fifo(path: Path) -> Path:
    os.mkfifo(path)
    return path


def _run_cli(args: list[str], timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "deepexplore.cli", *args], capture_output=True, text=True,
                          timeout=timeout)


def test_records_on_a_fifo_is_refused_before_it_is_opened(tmp_path):
    """--records on a FIFO blocked (and after SIGTERM blocked again, signals ignored: 731 s)."""
    fifo = _fifo(tmp_path / "log.fifo")
    out = _run_cli(["benchmark", *FAST, "--records", str(fifo)])
    assert out.returncode == 2, out.stderr[-2000:]
    assert f"error: --records {fifo}: is a FIFO (named pipe)" in out.stderr and out.stderr.count("\n") == 1
    with pytest.raises(ValueError, match="is a FIFO"):
        RecordLog(fifo, {}).open()
    assert saved_pairs(fifo) == set()  # read without blocking


@pytest.mark.parametrize("flag", ["--json", "--csv"])
def test_an_output_on_a_fifo_is_refused_before_any_episode(tmp_path, flag):
    fifo = _fifo(tmp_path / ("out" + (".json" if flag == "--json" else ".csv")))
    out = _run_cli(["benchmark", *FAST, flag, str(fifo)])
    assert out.returncode == 2, out.stderr[-2000:]
    assert f"error: {flag} {fifo}: is a FIFO (named pipe), which would block the run" in out.stderr


def test_the_default_log_beside_an_output_on_a_fifo_is_refused(tmp_path):
    out = tmp_path / "r.json"
    _fifo(partial_path(out))
    res = _run_cli(["benchmark", *FAST, "--json", str(out)])
    assert res.returncode == 2 and "is a FIFO" in res.stderr, res.stderr[-2000:]


def test_explore_pictures_on_a_fifo_are_refused(tmp_path):
    fifo = _fifo(tmp_path / "run.gif")
    res = _run_cli(["explore", "--planner", "nearest", "--max-steps", "3", "--gif", str(fifo)])
    assert res.returncode == 2 and "--gif" in res.stderr and "FIFO" in res.stderr, res.stderr[-2000:]


def test_dev_null_is_still_an_output():
    from deepexplore.outputs import check_output_path
    assert check_output_path("/dev/null", "--csv") == Path("/dev/null")


# ------------------------------------------------------------ size bounds
def test_a_billion_maps_are_refused_before_any_spec_is_built(tmp_path):
    """benchmark --n 1000000000 built every spec first (7.2 GB); refused from the count, in a
    child under a memory cap (a missed bound dies there, not on the machine)."""
    for args, fragment in ((["--n", "1000000000"], "1,000,000,000 episodes, more than MAX_EPISODES = 100,000"),
                           (["--n", "60000", "--planners", "nearest,utility"], "120,000 episodes"),
                           (["--n", "10", "--offset", "999999999"], "more than MAX_MAP_LIST = 1,000,000")):
        out = run_capped(f"""
            import sys
            from deepexplore.cli import main
            sys.exit(main(["benchmark", "--maps", "generated", "--planners", "nearest",
                           "--json", {str(tmp_path / "r.json")!r}] + {args!r}))
        """, timeout=60)
        assert out.returncode == 2, (args, out.stderr[-2000:])
        assert fragment in out.stderr and out.stderr.count("\n") == 1, (args, out.stderr)
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(ValueError, match="MAX_EPISODES"):
        run_benchmark(["nearest", "utility"], [f"generated:{i}" for i in range(50_001)], progress=False)


def test_gif_frames_stay_bounded_and_evenly_spaced():
    import numpy as np

    from deepexplore.viz import GifFrames
    g = GifFrames(max_frames=10)
    rendered, most = [], 0
    for step in range(1000):
        g.offer(lambda step=step: rendered.append(step) or np.full((2, 2, 3), step % 256, np.uint8))
        most = max(most, len(g.frames))
    frames = g.finish(lambda: np.zeros((2, 2, 3), np.uint8))
    assert most < 10 and len(frames) <= 10
    assert g.stride == 128 and g._kept == [0, 128, 256, 384, 512, 640, 768, 896, 999]
    assert len(rendered) < 1000 / 4  # skipped steps are not even rendered
    assert "one in 128 of 1,000 steps and the last" in g.describe()
    big = GifFrames(max_frames=400, max_bytes=10 * 12)  # frames of 12 bytes: the byte bound keeps 10
    for _ in range(100):
        big.offer(lambda: np.zeros((2, 2, 3), np.uint8))
        assert len(big.frames) < 10
    short = GifFrames()
    for _ in range(5):
        short.offer(lambda: np.zeros((2, 2, 3), np.uint8))
    assert len(short.finish(lambda: pytest.fail("the last step is kept already"))) == 5
    assert short.describe() == "5 frames"


def test_explore_gif_of_a_long_episode_keeps_a_bounded_number_of_frames(tmp_path, capsys, monkeypatch):
    """explore --gif on a 3,132-step office episode held every frame (7.4 GB) and wrote no GIF."""
    from PIL import Image

    import deepexplore.viz
    monkeypatch.setattr(deepexplore.viz, "MAX_GIF_FRAMES", 6)
    gif = tmp_path / "run.gif"
    main(["explore", "--planner", "nearest", "--map", "generated:0", "--max-steps", "30", "--gif", str(gif)])
    out = capsys.readouterr().out
    assert f"wrote {gif} (" in out and "MAX_GIF_FRAMES = 6" in out and "one in 8 of" in out
    with Image.open(gif) as im:
        assert 2 <= im.n_frames <= 6


# ------------------------------------------------------------ records a resume cannot use
LOG_FAST = ["benchmark", "--maps", "generated", "--n", "2", "--planners", "nearest,utility", "--max-steps", "5"]


def _tampered_log(tmp_path: Path, change) -> Path:
    """A finished run's record log (4 episodes) with ``change(i, record)`` applied to its record lines."""
    log = tmp_path / "l.jsonl"
    assert main([*LOG_FAST, "--records", str(log)]) == 0
    header, *lines = log.read_text().splitlines()
    out = [change(i, json.loads(line)) for i, line in enumerate(lines)]
    log.write_text("\n".join([header, *(json.dumps(r) for r in out)]) + "\n")
    return log


def _missing_or_mistyped(i: int, rec: dict):
    if i == 0:
        rec.pop("distance")
    elif i == 1:
        rec["steps"] = "x"
    elif i == 2:
        rec["success"] = "yes"
    else:
        return [1, 2]
    return rec


def test_log_lines_missing_keys_or_of_the_wrong_type_are_skipped_with_their_line_number(tmp_path, capsys):
    """A resumed log line without 'distance' gave a KeyError, one with 'steps': "x" a TypeError,
    after every episode had run. Now each is skipped with its line number and its episode runs again."""
    log = _tampered_log(tmp_path, _missing_or_mistyped)
    capsys.readouterr()
    out = tmp_path / "r.json"
    assert main([*LOG_FAST, "--records", str(log), "--json", str(out)]) == 0
    err = capsys.readouterr().err
    for line, why in ((2, "'distance' is missing"), (3, "'steps' is 'x', not a number"),
                      (4, "'success' is missing or not true/false"), (5, "not a JSON object")):
        assert f"warning: {log} line {line}: {why}; skipped, its episode runs again" in err, err[-2000:]
    assert "Traceback" not in err
    episodes = json.loads(out.read_text())["episodes"]
    assert len(episodes) == 4 and all(record_problem(r) is None for r in episodes)
    # The reruns' lines now hold those episodes (the keyless line still warns: it names no episode).
    assert main([*LOG_FAST, "--records", str(log), "--json", str(out)]) == 0
    err = capsys.readouterr().err
    assert "resuming: 4 of 4 episodes" in err and err.count("warning:") == 1 and "line 5" in err


def test_an_error_record_in_a_log_runs_again(tmp_path, capsys):
    """A log holding an error record said "only the failed episode runs again", and it never did."""
    def error_first(i, rec):
        return {"map": rec["map"], "planner": rec["planner"], "success": False, "end_reason": "error: boom"} \
            if i == 0 else rec
    log = _tampered_log(tmp_path, error_first)
    capsys.readouterr()
    out = tmp_path / "r.json"
    assert main([*LOG_FAST, "--records", str(log), "--json", str(out)]) == 0
    err = capsys.readouterr().err
    assert "resuming: 3 of 4 episodes" in err and "warning:" not in err, err[-2000:]
    episodes = json.loads(out.read_text())["episodes"]
    assert not any(r["end_reason"].startswith("error") for r in episodes)


def test_every_kind_of_fresh_record_is_one_a_resume_accepts():
    """The resume check must never refuse what a run writes: discrete, continuous and engine
    records, with a trajectory and with a coverage curve."""
    recs = run_benchmark(["nearest"], ["generated:0"], max_steps=3, progress=False, trajectories=1)
    from deepexplore.config import LARGE
    office = ["office:1:width_m=40,height_m=30,corridors_x=1,corridors_y=1"]
    for motion in ("continuous", "engine"):
        recs += run_benchmark(["nearest"], office, config=LARGE, motion=motion, max_steps=3, progress=False)
    assert [r["end_reason"] for r in recs if r["end_reason"].startswith("error")] == []
    assert "trajectory" in recs[0] and all("makespan_s" in r for r in recs[1:])
    assert [record_problem(json.loads(json.dumps(r))) for r in recs] == [None, None, None]
    assert record_problem({"map": "m", "planner": "p", "success": False, "end_reason": "error: x"}) == "an error record"



# ------------------------------------------------------------ a full disk
def _disk_fills(monkeypatch, log: Path, lines: int) -> None:
    """Writes to ``log`` succeed for ``lines`` lines, then one writes half its bytes, then every
    write fails with ENOSPC, as on a disk that fills while the benchmark appends to its log."""
    import errno
    real, calls = os.write, []

    def write(fd, data):
        try:
            target = os.readlink(f"/proc/self/fd/{fd}")
        except OSError:
            target = ""
        if target != str(log):
            return real(fd, data)
        calls.append(len(data))
        if len(calls) <= lines:
            return real(fd, data)
        if len(calls) == lines + 1 and len(data) > 1:
            return real(fd, bytes(data)[:len(data) // 2])
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
    monkeypatch.setattr(os, "write", write)


@pytest.mark.skipif(not os.path.isdir("/proc/self/fd"), reason="needs /proc/self/fd to tell the log's writes")
def test_a_full_disk_while_the_log_is_appended_stops_with_one_line_and_loses_nothing(tmp_path, capsys,
                                                                                       monkeypatch):
    """A disk that filled while the benchmark appended to its record log was an OSError traceback.
    Now the run stops with one line naming the log, the disk and how many episodes it holds (rc 1);
    the part-written line is cut off, and the rerun resumes from the saved episode."""
    out = tmp_path / "r.json"
    log = partial_path(out)
    args = ["benchmark", "--maps", "generated", "--n", "3", "--planners", "nearest", "--max-steps", "5",
            "--json", str(out)]
    _disk_fills(monkeypatch, log, lines=2)  # the header and one episode
    assert main(args) == 1
    err = capsys.readouterr().err
    assert "Traceback" not in err
    line = [x for x in err.splitlines() if x.startswith("error:")]
    assert len(line) == 1, err
    assert f"could not write the record log {log} (No space left on device: the disk holding {tmp_path}" in line[0]
    assert "is full); the run stopped with 1 of 3 episodes saved in" in line[0]
    assert "free some space and rerun the same command to resume" in line[0]
    assert log.read_bytes().endswith(b"\n") and len(log.read_bytes().splitlines()) == 2  # no torn line
    assert not out.exists()
    monkeypatch.undo()
    assert main(args) == 0
    assert "resuming: 1 of 3 episodes" in capsys.readouterr().err
    assert len(json.loads(out.read_text())["episodes"]) == 3 and not log.exists()


@pytest.mark.skipif(not os.path.isdir("/proc/self/fd"), reason="needs /proc/self/fd to tell the log's writes")
def test_a_full_disk_before_the_header_is_written_saves_nothing_and_says_so(tmp_path, capsys, monkeypatch):
    """The API raises RecordLogWriteError (an OSError naming the log); the CLI says 0 episodes saved."""
    from deepexplore.bench.records import RecordLogWriteError
    log = tmp_path / "log.jsonl"
    _disk_fills(monkeypatch, log, lines=0)
    no_episodes(monkeypatch)
    with pytest.raises(RecordLogWriteError, match=f"could not write the record log {log}"):
        run_benchmark(["nearest"], ["generated:0"], max_steps=5, progress=False, records=log)
    assert not log.exists() or log.read_bytes() == b""
    assert main(["benchmark", *FAST, "--records", str(log)]) == 1
    err = capsys.readouterr().err
    assert "Traceback" not in err and "the run stopped with 0 of 2 episodes saved" in err


def test_a_file_size_limit_while_the_log_is_appended_stops_with_one_line(tmp_path):
    """The same through the kernel: under ``ulimit -f`` the log's writes fail with EFBIG (the
    buffered log file gave three chained OSError tracebacks and a KeyError from its lock)."""
    log = tmp_path / "log.jsonl"
    code = f"""
        import resource, signal, sys
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        from deepexplore.cli import main
        resource.setrlimit(resource.RLIMIT_FSIZE, (1500, 1500))
        sys.exit(main(["benchmark", "--maps", "generated", "--n", "4", "--planners", "nearest", "--max-steps", "5",
                       "--records", {str(log)!r}]))
    """
    done = run_capped(code)
    assert done.returncode == 1, done.stderr[-3000:]
    assert "Traceback" not in done.stderr
    line = done.stderr.strip().splitlines()[-1]
    assert line.startswith(f"error: could not write the record log {log} (File too large); the run stopped with ")
    assert f"of 4 episodes saved in {log}" in line
    data = log.read_bytes()
    assert data.endswith(b"\n") and len(saved_pairs(log)) == len(data.splitlines()) - 1 >= 1


# ------------------------------------------------------------ SIGHUP
def _group(pgid: int) -> list[int]:
    """Live (not zombie) processes of a process group, from /proc."""
    found = []
    for entry in Path("/proc").iterdir():
        try:
            fields = (entry / "stat").read_text().rpartition(")")[2].split() if entry.name.isdigit() else None
        except OSError:
            continue
        if fields and fields[0] != "Z" and int(fields[2]) == pgid:
            found.append(int(entry.name))
    return found


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads processes from /proc")
def test_sighup_stops_a_two_worker_benchmark_as_sigterm_does(tmp_path):
    """SIGHUP (the terminal or ssh session closed) ended the benchmark on the spot: no line said,
    the workers left to their parent-death signal. Now as SIGTERM: workers stopped, one line with
    the episodes saved, rc 129."""
    import signal

    j, log = tmp_path / "r.json", partial_path(tmp_path / "r.json")
    cmd = [sys.executable, "-m", "deepexplore.cli", "benchmark", "--maps", "generated", "--n", "8",
           "--planners", "nearest,utility", "--workers", "2", "--json", str(j)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGHUP, signal.SIG_DFL))
    deadline = time.time() + 120
    while not (log.is_file() and log.read_text().count("\n") >= 2):
        assert proc.poll() is None and time.time() < deadline, proc.communicate()
        time.sleep(0.02)
    assert len(_group(proc.pid)) >= 2  # really stopped with workers running
    proc.send_signal(signal.SIGHUP)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 128 + signal.SIGHUP, err[-2000:]
    deadline = time.time() + 5
    while _group(proc.pid) and time.time() < deadline:
        time.sleep(0.05)
    assert _group(proc.pid) == []
    assert "Traceback" not in err
    line = err.strip().splitlines()[-1]
    assert line.startswith("interrupted (SIGHUP): ") and line.endswith(
        f"of 16 episodes saved to {log}; rerun the same command to resume"), err[-2000:]
    assert len(saved_pairs(log)) >= 1 and not j.exists()
