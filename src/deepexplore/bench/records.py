"""The benchmark's record log: every finished episode, one JSON line each, as it completes.

A benchmark of hundreds of episodes must not lose finished ones to an interrupt, a bad map
or a failing writer, so each record is appended (and flushed) the moment it arrives, and a
rerun with the same log skips the (map, planner) pairs it already holds. The first line is a
header with the run's settings: records are only reused by a run with the same settings.
A process killed mid-line leaves a torn last line; it is dropped when the log is reopened.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import IO, Any

FORMAT = "deepexplore-benchmark-records"
VERSION = 1
PARTIAL_SUFFIX = ".partial.jsonl"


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
    record and flushes it to the OS, which survives a kill of this process.
    """

    def __init__(self, path: str | os.PathLike, settings: dict[str, Any]) -> None:
        self.path = Path(path)
        self.settings = normalized(settings)
        self._file: IO[str] | None = None
        self.count = 0

    def open(self) -> dict[tuple[str, str], dict]:
        """Open the log for appending; return the records already in it, keyed by (map, planner)."""
        done: dict[tuple[str, str], dict] = {}
        good_end = 0
        if self.path.is_file():
            data = self.path.read_bytes()
            good_end = self._read(data, done)
            if good_end < len(data):  # a torn last line (killed mid-write): cut it off before appending
                with open(self.path, "r+b") as f:
                    f.truncate(good_end)
        self._file = open(self.path, "a", encoding="utf-8")
        if good_end == 0:
            self._write({"format": FORMAT, "version": VERSION, "settings": self.settings})
        self.count = len(done)
        return done

    def _read(self, data: bytes, done: dict[tuple[str, str], dict]) -> int:
        """Parse ``data`` into ``done``; return the byte offset after the last complete line."""
        end = data.rfind(b"\n") + 1  # what follows the last newline is torn (or empty)
        lines = data[:end].split(b"\n")[:-1]
        if not lines:
            return 0
        header = _parse(lines[0])
        if not isinstance(header, dict) or header.get("format") != FORMAT:
            raise ValueError(f"{self.path} exists but is not a benchmark record log; move or delete it, or choose "
                             "another --records path")
        stored = header.get("settings") or {}
        if stored != self.settings:
            changed = sorted(k for k in set(self.settings) | set(stored) if stored.get(k) != self.settings.get(k))
            raise ValueError(f"{self.path} holds episodes of a benchmark with other settings ({', '.join(changed)}); "
                             "rerun with the same settings to resume it, or delete it to start afresh")
        done.update(_records(lines[1:]))
        return end

    def append(self, record: dict) -> None:
        """Write one finished episode's record."""
        self._write(record)
        self.count += 1

    def _write(self, obj: dict) -> None:
        if self._file is None:
            raise RuntimeError("RecordLog.append before open()")
        # One write per line: a kill leaves at most the last line torn, which open() drops.
        self._file.write(json.dumps(obj, default=_plain) + "\n")
        self._file.flush()

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None


def _parse(raw: bytes) -> Any:
    try:
        return json.loads(raw)
    except ValueError:  # also UnicodeDecodeError
        return None


def _records(lines: list[bytes]) -> dict[tuple[str, str], dict]:
    """Episode records by (map, planner); a line that does not parse (none should) is skipped."""
    out = {}
    for raw in lines:
        rec = _parse(raw)
        if isinstance(rec, dict) and "map" in rec and "planner" in rec:
            out[(rec["map"], rec["planner"])] = rec
    return out


def saved_pairs(path: str | os.PathLike) -> set[tuple[str, str]]:
    """The (map, planner) pairs a log holds complete records of (none if it cannot be read)."""
    try:
        data = Path(path).read_bytes()
    except OSError:
        return set()
    return set(_records(data[:data.rfind(b"\n") + 1].split(b"\n")[1:-1]))


def _plain(value: Any) -> Any:
    """numpy scalars and arrays as plain JSON values."""
    if hasattr(value, "tolist"):
        return value.tolist()
    raise TypeError(f"cannot store {type(value).__name__} in a record")
