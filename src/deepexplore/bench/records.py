"""The benchmark's record log: every finished episode, one JSON line each, as it completes.

A benchmark of hundreds of episodes must not lose finished ones to an interrupt, a bad map
or a failing writer, so each record is appended (and flushed) the moment it arrives, and a
rerun with the same log skips the (map, planner) pairs it already holds. The first line is a
header with the run's settings: records are only reused by a run with the same settings.
A process killed mid-line leaves a torn last line; it is dropped when the log is reopened. A
record line a resume cannot use (a field missing or of the wrong type, an error record) is
skipped, so its episode runs again; the run says which line and why (:func:`record_problem`).
A write that fails (a full disk) cuts off its part-written line and raises
:class:`RecordLogWriteError`: the run stops, and the lines before it are kept for the rerun.

One log has one writer: a run holds an exclusive lock on it (``flock``, see :func:`hold`) from
before it reads the log until its command is done with it, so a second benchmark on the same
output path is refused at once instead of deleting or truncating the first one's episodes. Only
a regular file is a log: a FIFO or a device is refused before it is opened (a FIFO would block
the run, and a signal's report after it), and so is an existing file that is not a record log.
"""

from __future__ import annotations

import errno
import fcntl
import json
import os
import stat
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any

FORMAT = "deepexplore-benchmark-records"
VERSION = 1
PARTIAL_SUFFIX = ".partial.jsonl"
#: How a log's header line starts (``json.dumps`` of the header): an unterminated first line
#: that starts so is a header torn by a kill and may be cut off; any other is somebody's file.
_HEADER_START = json.dumps({"format": FORMAT})[:-1].encode()


class RecordLogBusy(ValueError):
    """The record log is held by another run (another benchmark writing the same outputs)."""


class RecordLogWriteError(OSError):
    """A record could not be written to the log (a full disk, a quota, an I/O error). The
    log keeps every line written before it (a part-written line is cut off again), so the run
    stops here and a rerun resumes from the log once the disk has room. The message names the
    log, the cause and, for a full disk, the file system (its mount point)."""

    def __init__(self, path: Path, error: OSError) -> None:
        self.path = path
        cause = error.strerror or str(error)
        if error.errno in (errno.ENOSPC, errno.EDQUOT):
            cause += f": the disk holding {path.parent} (mounted at {mount_point(path)}) is full"
        super().__init__(error.errno, f"could not write the record log {path} ({cause})")


def mount_point(path: str | os.PathLike) -> str:
    """The mount point of the file system holding ``path`` (or its folder)."""
    p = Path(os.path.realpath(path))
    if not p.exists():
        p = p.parent
    try:
        dev = p.stat().st_dev
        while p.parent != p and p.parent.stat().st_dev == dev:
            p = p.parent
    except OSError:
        pass
    return str(p)


def check_regular(path: str | os.PathLike, what: str = "--records") -> None:
    """Refuse a ``path`` that exists and is not a regular file (a FIFO, a socket, a device),
    from its ``stat``, without opening it: a log is read, cut and appended to."""
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        return
    if not stat.S_ISREG(mode):
        kind = ("a FIFO (named pipe)" if stat.S_ISFIFO(mode) else "a socket" if stat.S_ISSOCK(mode)
                else "a directory" if stat.S_ISDIR(mode) else "a device" if stat.S_ISCHR(mode) or stat.S_ISBLK(mode)
                else "not a regular file")
        raise ValueError(f"{what} {os.fspath(path)}: is {kind}, not a regular file; a record log must be a plain "
                         "file: choose another path")


# Locks this process holds, by the log's real path: [fd, holders]. flock belongs to an open file,
# so a second open() of the same log in this process would be refused by this process's own lock.
_HELD: dict[str, list[int]] = {}


@contextmanager
def hold(path: str | os.PathLike) -> Iterator[None]:
    """Hold the exclusive lock on the record log ``path`` (created if missing) for the body.

    A second holder in another process is refused at once with :class:`RecordLogBusy`, which
    names the path and the fix; the same process may nest holds (the command, then its log).
    A log this hold created and left empty is removed again.
    """
    key = os.path.realpath(path)
    if key in _HELD:
        _HELD[key][1] += 1
        try:
            yield
        finally:
            _HELD[key][1] -= 1
        return
    fd, created = _lock(Path(path))
    _HELD[key] = [fd, 1]
    try:
        yield
    finally:
        del _HELD[key]
        try:
            if created and os.fstat(fd).st_size == 0 and os.fstat(fd).st_nlink:
                os.unlink(path)  # nothing was logged: leave no empty file behind
        except OSError:
            pass
        os.close(fd)  # releases the lock


def _lock(path: Path) -> tuple[int, bool]:
    """Open ``path`` (no truncation; O_NONBLOCK, so a FIFO swapped in after the check cannot
    block) and take its lock; (fd, whether this call created the file)."""
    check_regular(path)
    for _ in range(10):
        created = not path.exists()
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_NONBLOCK | os.O_CLOEXEC, 0o666)
        try:
            if not stat.S_ISREG(os.fstat(fd).st_mode):
                raise ValueError(f"--records {path}: is not a regular file; a record log must be a plain file")
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as e:
                if e.errno in (errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOTSUP, errno.EINVAL):
                    return fd, created  # a file system without locks: the run goes on unguarded
                if e.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                    raise
                raise RecordLogBusy(
                    f"{path} is in use: another benchmark is writing this record log (the same --records, or "
                    "the same first output file, whose log is OUT.partial.jsonl); wait for it to finish, or give "
                    "this run other output paths or its own --records FILE") from None
            try:
                same = os.stat(path).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if same:  # not a file the previous holder removed while this one waited for it
                return fd, created
        except BaseException:
            os.close(fd)
            raise
        os.close(fd)
    raise RecordLogBusy(f"{path} keeps being replaced by another process; give this run its own --records FILE")


def partial_path(output: str | os.PathLike) -> Path:
    """The log kept beside a final output file: ``out.json`` -> ``out.json.partial.jsonl``."""
    return Path(os.fspath(output) + PARTIAL_SUFFIX)


def normalized(settings: dict[str, Any]) -> dict[str, Any]:
    """``settings`` as they read back from JSON (tuples become lists, odd values strings), so a
    fresh run's settings compare equal to the ones stored in a log."""
    return json.loads(json.dumps(settings, default=str))


def is_error(record: dict) -> bool:
    """Whether a record stands for an episode that could not run (a bad map, a crash)."""
    return str(record.get("end_reason", "")).startswith("error")


class RecordLog:
    """An append-only JSONL file of benchmark records for one set of run settings.

    ``open()`` reads what an earlier run saved (checking its header against ``settings``),
    drops a torn last line and returns the records by (map, planner); ``append`` writes one
    record straight to the OS (no buffer in this process), which survives a kill of this process.
    A write that fails (a full disk) cuts off what it wrote of its line and raises
    :class:`RecordLogWriteError`; the lines before it are kept.
    """

    def __init__(self, path: str | os.PathLike, settings: dict[str, Any]) -> None:
        self.path = Path(path)
        self.settings = normalized(settings)
        self._file: IO[bytes] | None = None
        self._end = 0  # the byte offset after the last complete line
        self._hold: Any = None
        self.count = 0
        self.skipped: list[tuple[int, str]] = []  # (line number, why) of the records open() could not use

    def open(self) -> dict[tuple[str, str], dict]:
        """Lock the log (:func:`hold`, until ``close``) and open it for appending; return the
        records already in it, keyed by (map, planner). Raises ValueError (:class:`RecordLogBusy`
        when another run holds it) before anything in the file is changed."""
        self._hold = hold(self.path)
        self._hold.__enter__()
        try:
            return self._open()
        except BaseException:
            self.close()
            raise

    def _open(self) -> dict[tuple[str, str], dict]:
        done: dict[tuple[str, str], dict] = {}
        good_end = 0
        data = self.path.read_bytes()
        if data:
            good_end = self._read(data, done)
            if good_end < len(data):  # a torn last line (killed mid-write): cut it off before appending
                with open(self.path, "r+b") as f:
                    f.truncate(good_end)
        self._file = open(self.path, "ab", buffering=0)
        self._end = good_end
        if good_end == 0:
            self._write({"format": FORMAT, "version": VERSION, "settings": self.settings})
        self.count = len(done)
        return done

    def _read(self, data: bytes, done: dict[tuple[str, str], dict]) -> int:
        """Parse ``data`` into ``done``; return the byte offset after the last complete line."""
        end = data.rfind(b"\n") + 1  # what follows the last newline is torn (or empty)
        lines = data[:end].split(b"\n")[:-1]
        if not lines:  # one unterminated line: a header torn by a kill, or somebody else's file
            if data.startswith(_HEADER_START) or _HEADER_START.startswith(data):
                return 0
            raise ValueError(self._not_a_log())
        header = _parse(lines[0])
        if not isinstance(header, dict) or header.get("format") != FORMAT:
            raise ValueError(self._not_a_log())
        stored = header.get("settings") or {}
        if stored != self.settings:
            changed = sorted(k for k in set(self.settings) | set(stored) if stored.get(k) != self.settings.get(k))
            raise ValueError(f"{self.path} holds episodes of a benchmark with other settings ({', '.join(changed)}); "
                             "rerun with the same settings to resume it, or delete it to start afresh")
        done.update(_records(lines[1:], self.skipped))
        return end

    def skipped_notes(self, most: int = 5) -> list[str]:
        """One line per record ``open`` skipped (at most ``most``, then a count), for stderr."""
        notes = [f"warning: {self.path} line {n}: {why}; skipped, its episode runs again"
                 for n, why in self.skipped[:most]]
        if len(self.skipped) > most:
            notes.append(f"warning: {self.path}: {len(self.skipped) - most} more record line(s) skipped")
        return notes

    def _not_a_log(self) -> str:
        return (f"{self.path} exists but is not a benchmark record log (it was left as it is); move or delete "
                "it, or choose another --records path")

    def append(self, record: dict) -> None:
        """Write one finished episode's record."""
        self._write(record)
        self.count += 1

    def _write(self, obj: dict) -> None:
        if self._file is None:
            raise RuntimeError("RecordLog.append before open()")
        # One line at a time, unbuffered: a kill leaves at most the last line torn, which open()
        # drops; a failed write (a full disk) has what it wrote of the line cut off here.
        line = (json.dumps(obj, default=_plain) + "\n").encode("utf-8")
        fd, left = self._file.fileno(), memoryview(line)
        try:
            while left:
                left = left[os.write(fd, left):]
        except OSError as e:
            try:
                os.ftruncate(fd, self._end)
            except OSError:
                pass
            raise RecordLogWriteError(self.path, e) from None
        self._end += len(line)

    def close(self) -> None:
        file, self._file = self._file, None
        try:
            if file is not None:
                file.close()
        finally:  # the lock is let go whatever closing the file said
            self._release()

    def _release(self) -> None:
        held, self._hold = self._hold, None
        if held is not None:
            held.__exit__(None, None, None)


def _parse(raw: bytes) -> Any:
    try:
        return json.loads(raw)
    except ValueError:  # also UnicodeDecodeError
        return None


# What a resumed record must hold, as the summary and the outputs read it (discrete and
# continuous records share the first group), and the types of the fields it may hold.
_COMMON = ("explored", "planning_ms_median")
_DISCRETE = ("distance", "steps")
_CONTINUOUS = ("distance_m", "makespan_s", "m2_per_m", "m2_per_s")
_OPTIONAL_NUMBERS = ("planning_ms_p95", "setup_ms", "rescues", "decisions", "fallback_decisions", "gap_anchors",
                     "explored_disc", "robot_done_m", "robot_done_s", "explored_m2", "replans", "waypoint_changes",
                     "guard_fired", "planner_guard_fired", "reroutes", "escapes")
_OPTIONAL_TEXT = ("end_reason", "loop", "inference")


def _number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _points(value: Any) -> bool:
    """A list of [number, number] (a coverage curve, a trajectory)."""
    return isinstance(value, list) and all(isinstance(p, list) and len(p) == 2 and all(map(_number, p))
                                           for p in value)


def record_problem(rec: Any) -> str | None:
    """Why ``rec`` (one parsed log line) cannot be resumed, or None for a usable episode
    record. Error records (an episode that could not run) are not usable: they run again."""
    if not isinstance(rec, dict):
        return "not a JSON object"
    for key in ("map", "planner"):
        if not isinstance(rec.get(key), str):
            return f"{key!r} is missing or not a string"
    if is_error(rec):
        return "an error record"
    if not isinstance(rec.get("success"), bool):
        return "'success' is missing or not true/false"
    needed = _COMMON + (_CONTINUOUS if "makespan_s" in rec else _DISCRETE)
    for key in needed:
        if key not in rec:
            return f"{key!r} is missing"
    for key in needed + _OPTIONAL_NUMBERS:
        if key in rec and not (_number(rec[key]) or (rec[key] is None and key in _OPTIONAL_NUMBERS)):
            return f"{key!r} is {rec[key]!r}, not a number"
    for key in _OPTIONAL_TEXT:
        if key in rec and not isinstance(rec[key], str):
            return f"{key!r} is {rec[key]!r}, not a string"
    if "makespan_s" in rec and not (isinstance(rec.get("planning_ms"), list) and all(map(_number, rec["planning_ms"]))):
        return "'planning_ms' is missing or not a list of numbers"
    for key in ("coverage", "trajectory"):
        if key in rec and not _points(rec[key]):
            return f"{key!r} is not a list of [x, y] points"
    return None


def _records(lines: list[bytes], skipped: list[tuple[int, str]] | None = None) -> dict[tuple[str, str], dict]:
    """Episode records by (map, planner) of ``lines`` (the lines after the header). A line
    that does not parse, misses a field or holds one of the wrong type is skipped, so its
    episode runs again, and noted in ``skipped`` as (line number in the file, why); so is an
    error record, without a note (the run that wrote it said it would run again)."""
    out, notes = {}, []
    for number, raw in enumerate(lines, start=2):
        if not raw.strip():
            continue
        rec = _parse(raw)
        problem = "not JSON" if rec is None else record_problem(rec)
        if problem is None:
            out[(rec["map"], rec["planner"])] = rec
        elif problem != "an error record":
            key = (rec.get("map"), rec.get("planner")) if isinstance(rec, dict) else None
            notes.append((number, problem, key))
    if skipped is not None:  # a line whose episode a later line holds (the rerun's) is no news
        skipped.extend((n, why) for n, why, key in notes if key not in out)
    return out


def saved_pairs(path: str | os.PathLike) -> set[tuple[str, str]]:
    """The (map, planner) pairs a log holds complete records of (none if it cannot be read)."""
    try:
        if not stat.S_ISREG(os.stat(path).st_mode):  # reading a FIFO would block
            return set()
        data = Path(path).read_bytes()
    except OSError:
        return set()
    return set(_records(data[:data.rfind(b"\n") + 1].split(b"\n")[1:-1]))


def _plain(value: Any) -> Any:
    """numpy scalars and arrays as plain JSON values."""
    if hasattr(value, "tolist"):
        return value.tolist()
    raise TypeError(f"cannot store {type(value).__name__} in a record")
