"""Stopping a training run on SIGINT / SIGTERM / SIGHUP: the signal as a flag, and what ``train`` raises.

The handler only records the signal; the run's loops check it between updates and episodes,
and a section that can be dropped without harm (playing episodes, evaluating) is cut short at
once (:meth:`StopSignals.droppable`). ``train`` then saves and raises
:class:`TrainingInterrupted`, whose exit code is the shell's for "killed by that signal".
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager


class StopTraining(KeyboardInterrupt):
    """Raised by the signal handler inside a section that can be dropped (see StopSignals).

    A KeyboardInterrupt: no ``except Exception`` on the way (a rollout, a planner) takes it for
    an error of its own, and Ray's blocking calls (``ray.wait`` / ``ray.get``), which run signal
    handlers while they wait, turn any other exception into a SystemError (and this one into a
    plain KeyboardInterrupt): catch KeyboardInterrupt and look at ``StopSignals.signal``."""



class TrainingInterrupted(Exception):
    """:func:`train` stopped by a signal after saving; ``message`` says what was saved."""

    def __init__(self, signal_name: str, message: str) -> None:
        super().__init__(message)
        self.signal_name = signal_name
        self.exit_code = 128 + int(signal.Signals[signal_name])  # the shell's code for "killed by it"


class StopSignals:
    """SIGINT / SIGTERM / SIGHUP (a closed terminal) as a flag the training loops check.

    The handler does no work of its own (saving inside a handler could interleave with a
    half-done update): it records the first signal in ``signal`` and, only while the run is
    inside :meth:`droppable` (playing episodes, evaluating: nothing there changes what a
    checkpoint holds), raises :class:`StopTraining` to cut that section short. Everywhere
    else the loops see the flag at their next check (between updates, between episodes).
    """

    SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)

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
        if threading.current_thread() is not threading.main_thread():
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
