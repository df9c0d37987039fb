"""Output files: checked before any work starts, written atomically when it ends.

Commands that compute for minutes and then write (``benchmark``, ``explore --png/--gif``)
check every output path first with :func:`check_output_path`, so a typo in a path costs a
second, not the run. Files are then written through :func:`atomic_output`: a temporary file
beside the target, renamed over it only once complete, so an interrupt or a full disk never
leaves a half-written file where a good one was (or is expected).
"""

from __future__ import annotations

import os
import stat
import tempfile
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path


class OutputPathError(ValueError):
    """An output path that cannot be written; the message names the flag, the path and the fix."""


def check_output_path(path: str | os.PathLike, flag: str, suffixes: Iterable[str] | None = None) -> Path:
    """Check that ``path`` can be written as a file; raise :class:`OutputPathError` if not.

    Checked: not empty, not a directory, its parent exists and is a directory, a file can be
    created there (tried for real: permission bits do not tell, e.g. ``/proc`` or a read-only
    mount as root), an existing file is writable and not a FIFO or socket (a device such as
    ``/dev/null`` is written in place), and, if ``suffixes`` is given (lowercase,
    without the dot), the file type is one of them. ``flag`` (e.g. ``"--json"``) leads the
    message, so it says which argument to fix. Returns ``path`` as a ``Path``.
    """
    text = os.fspath(path)
    p = Path(text)
    where = f"{flag} {text}"
    if not text.strip():
        raise OutputPathError(f"{flag}: the path is empty; give a file name, e.g. {flag} out{_example(suffixes)}")
    if p.is_dir():
        raise OutputPathError(f"{where}: is a directory; give a file inside it, e.g. "
                              f"{flag} {p / ('out' + _example(suffixes))}")
    if suffixes is not None:
        allowed = sorted({s.lower().lstrip(".") for s in suffixes})
        if p.suffix.lower().lstrip(".") not in allowed:
            raise OutputPathError(f"{where}: unsupported file type {p.suffix or '(none)'!r}; end the name with one "
                                  f"of {', '.join('.' + s for s in allowed)}")
    parent = p.parent
    if not parent.exists():
        raise OutputPathError(f"{where}: directory {parent} does not exist; create it first (mkdir -p {parent}) "
                              "or choose another path")
    if not parent.is_dir():
        raise OutputPathError(f"{where}: {parent} is not a directory; choose a path in an existing directory")
    if p.exists():
        if not os.access(p, os.W_OK):
            raise OutputPathError(f"{where}: the file exists and is not writable; choose another path or make it "
                                  "writable")
        mode = p.stat().st_mode
        if stat.S_ISFIFO(mode) or stat.S_ISSOCK(mode):  # opening it would wait for a reader
            raise OutputPathError(f"{where}: is a {'FIFO (named pipe)' if stat.S_ISFIFO(mode) else 'socket'}, "
                                  "which would block the run until something reads it; give a regular file")
        if not p.is_file():
            return p  # a device (/dev/null): written in place, nothing is created beside it
    _probe(parent, where)
    return p


def _example(suffixes: Iterable[str] | None) -> str:
    first = sorted(s.lower().lstrip(".") for s in suffixes)[0] if suffixes else ""
    return "." + first if first else ".json"


def _probe(directory: Path, where: str) -> None:
    """Create and remove a file in ``directory``: the only reliable test that writing works."""
    try:
        fd, name = tempfile.mkstemp(prefix=".deepexplore-probe-", dir=directory)
    except OSError as e:
        raise OutputPathError(f"{where}: cannot create files in {directory} ({e.strerror or e}); choose a writable "
                              "directory") from None
    os.close(fd)
    os.unlink(name)


@contextmanager
def atomic_output(path: str | os.PathLike, suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; once the body succeeds, rename it over ``path``.

    The temporary file ends with ``suffix`` (default: ``path``'s own), for writers that pick
    the format from the name (matplotlib, PIL). If the body raises, the temporary file is
    removed and ``path`` is left as it was. An existing device or FIFO (``/dev/null``) is
    yielded as it is: renaming over it would replace the device.
    """
    target = Path(path)
    if target.exists() and not target.is_file():
        yield target
        return
    fd, name = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp" + (target.suffix if suffix is None
                                                                              else suffix), dir=target.parent)
    os.close(fd)
    tmp = Path(name)
    try:
        # mkstemp makes the file 0600; the result should have the mode a plain open() gives.
        os.chmod(tmp, target.stat().st_mode & 0o7777 if target.exists() else 0o666 & ~_umask())
        yield tmp
        with open(tmp, "rb") as f:  # on disk before the rename, so a crash cannot leave an empty file
            os.fsync(f.fileno())
        os.replace(tmp, target)
    finally:
        tmp.unlink(missing_ok=True)


def write_text_atomic(path: str | os.PathLike, text: str, newline: str | None = None) -> None:
    """Write ``text`` to ``path`` through :func:`atomic_output`."""
    with atomic_output(path) as tmp, open(tmp, "w", encoding="utf-8", newline=newline) as f:
        f.write(text)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask
