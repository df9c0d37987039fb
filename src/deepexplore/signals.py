"""SIGINT, SIGTERM and SIGHUP: how a long run stops cleanly on them, and the exit code it gives.

SIGTERM's default, and SIGHUP's (the terminal or ssh session closed), would end the process on
the spot: workers orphaned, nothing saved, nothing said. The package's runs stop in one of two
ways instead, both on :data:`STOP_SIGNALS` and in the main thread only:

- the benchmark: :func:`interrupts_raise` turns a signal into :class:`Interrupted` at once, so the
  run stops its workers and says what was saved (:func:`received_signal`: the signal, where Ray's
  blocking calls lose it);
- training: :class:`StopSignals` records the signal as a flag that the loops check between
  updates and episodes, and cuts short only a section that can be dropped (:class:`StopTraining`).

Either exits with :func:`exit_code_of` (the shell's code for "killed by that signal", 128 + n).
:func:`handlers_kept` puts the handlers back after a library replaced them (``ray.init``);
:func:`worker_signals` sets up a forked worker process, so that the main process alone handles
the signals and no worker outlives it.
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager

#: The signals that stop a run cleanly (SIGHUP where the platform has it).
STOP_SIGNALS = tuple(getattr(signal, name) for name in ("SIGINT", "SIGTERM", "SIGHUP") if hasattr(signal, name))

PR_SET_PDEATHSIG = 1  # from <sys/prctl.h>


def exit_code_of(sig: int | str) -> int:
    """The shell's exit code for "killed by ``sig``" (a number, or a name such as ``"SIGTERM"``): 128 + n."""
    return 128 + int(signal.Signals[sig] if isinstance(sig, str) else sig)


def _in_main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()  # signals reach the main thread only


# ---------------------------------------------------------------------- the benchmark: raise at once
class Interrupted(KeyboardInterrupt):
    """SIGINT, SIGTERM or SIGHUP during a benchmark (a KeyboardInterrupt, so ``except Exception``
    lets it by)."""

    def __init__(self, signum: int = signal.SIGINT) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


@contextmanager
def interrupts_raise() -> Iterator[None]:
    """Within the block, SIGINT, SIGTERM and SIGHUP (:data:`STOP_SIGNALS`) raise
    :class:`Interrupted` in the main thread.

    SIGTERM's default, and SIGHUP's (the terminal or ssh session closed), would end the process
    on the spot, leaving the workers orphaned and nothing said; raising lets ``run_benchmark``
    stop its workers and the caller report what was saved. A second signal while that cleanup
    runs is ignored, so it cannot cut the cleanup short with a second traceback. The previous
    handlers come back on exit; a signal ignored on entry stays ignored.
    """
    def handler(signum, frame):
        for s in STOP_SIGNALS:
            signal.signal(s, signal.SIG_IGN)
        _received[:] = [signum]
        raise Interrupted(signum)

    if not _in_main_thread():
        yield
        return
    # A signal the parent set to be ignored (e.g. SIGINT for a background job) stays ignored.
    before = {s: signal.signal(s, handler) for s in STOP_SIGNALS if signal.getsignal(s) is not signal.SIG_IGN}
    _received.clear()
    try:
        yield
    finally:
        _received.clear()  # read inside the block only: a later run must not inherit this one's signal
        for s, h in before.items():
            signal.signal(s, signal.SIG_DFL if h is None else h)  # None: a handler set outside Python


_received: list[int] = []  # the signal interrupts_raise's handler last turned into Interrupted


def received_signal() -> int | None:
    """The signal that interrupted the benchmark, if one did: what Ray's blocking calls lose when
    they turn :class:`Interrupted` into a plain KeyboardInterrupt (see ``bench.cluster``)."""
    return _received[0] if _received else None


# ---------------------------------------------------------------------- training: a flag
class StopTraining(KeyboardInterrupt):
    """Raised by the signal handler inside a section that can be dropped (see StopSignals).

    A KeyboardInterrupt: no ``except Exception`` on the way (a rollout, a planner) takes it for
    an error of its own, and Ray's blocking calls (``ray.wait`` / ``ray.get``), which run signal
    handlers while they wait, turn any other exception into a SystemError (and this one into a
    plain KeyboardInterrupt): catch KeyboardInterrupt and look at ``StopSignals.signal``."""


class StopSignals:
    """SIGINT / SIGTERM / SIGHUP (a closed terminal) as a flag the training loops check.

    The handler does no work of its own (saving inside a handler could interleave with a
    half-done update): it records the first signal in ``signal`` and, only while the run is
    inside :meth:`droppable` (playing episodes, evaluating: nothing there changes what a
    checkpoint holds), raises :class:`StopTraining` to cut that section short. Everywhere
    else the loops see the flag at their next check (between updates, between episodes).
    """

    SIGNALS = STOP_SIGNALS

    def __init__(self) -> None:
        self.signal: str | None = None
        self._droppable = 0
        self._installed = False

    def __call__(self, signum: int, frame) -> None:
        self.signal = self.signal or signal.Signals(signum).name
        if self._droppable:
            raise StopTraining(self.signal)

    @contextmanager
    def droppable(self) -> Iterator[None]:
        """A section that a signal abandons at once (and that is not entered after one)."""
        if self.signal:
            raise StopTraining(self.signal)
        self._droppable += 1
        try:
            yield
        finally:
            self._droppable -= 1

    @contextmanager
    def installed(self) -> Iterator["StopSignals"]:
        """The handler on ``SIGNALS`` for the body (main thread only), then the old ones."""
        if not _in_main_thread():
            yield self  # signal.signal works only there; a run in a thread stops as before
            return
        previous = {s: signal.signal(s, self) for s in self.SIGNALS}
        self._installed = True
        try:
            yield self
        finally:
            self._installed = False
            for s, handler in previous.items():
                signal.signal(s, handler)

    def reclaim(self) -> None:
        """Put the handler back after a library replaced it: ``ray.init`` installs its own
        SIGTERM handler, which aborts the process (no checkpoint, no worker shutdown)."""
        if self._installed:
            for s in self.SIGNALS:
                signal.signal(s, self)


# ---------------------------------------------------------------------- libraries and workers
@contextmanager
def handlers_kept() -> Iterator[None]:
    """The handlers of :data:`STOP_SIGNALS` in place before the body are put back after it (in
    the main thread): ``ray.init`` installs its own, which would end the run without cancelling
    its tasks or saying what was saved. A handler set outside Python (None) cannot be put back."""
    handlers = {s: signal.getsignal(s) for s in STOP_SIGNALS} if _in_main_thread() else {}
    try:
        yield
    finally:
        for s, h in handlers.items():
            if h is not None:  # None: a handler set outside Python, which cannot be put back from here
                signal.signal(s, h)


def worker_signals(main_pid: int) -> None:
    """A forked worker process: the main process alone handles interrupts, and stops the workers.

    Forked workers inherit the main process's handlers: SIGINT (Ctrl-C reaches the whole
    process group) is ignored and SIGTERM ends the worker at once. On Linux the worker also
    gets SIGTERM when the main process dies, even by SIGKILL, so no worker outlives it.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    if sys.platform.startswith("linux"):
        try:
            ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM))
        except (OSError, AttributeError):  # no prctl: the main process's shutdown still stops the workers
            pass
        if os.getppid() != main_pid:  # the main process died before prctl took effect
            os._exit(1)
