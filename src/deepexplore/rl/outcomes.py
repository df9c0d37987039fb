"""How a training run ends when it does not finish: stopped by a signal (:class:`TrainingInterrupted`),
unable to write its files (:class:`TrainingSaveFailed`) or diverged (:class:`TrainingDiverged`). Each
carries the process's exit code and a message saying what was saved and how to go on; ``rl/train.py``
raises them and ``rl/command.py`` prints them as one line."""

from __future__ import annotations

from deepexplore.signals import exit_code_of


class TrainingInterrupted(Exception):
    """:func:`train` stopped by a signal after saving; ``message`` says what was saved."""

    def __init__(self, signal_name: str, message: str) -> None:
        super().__init__(message)
        self.signal_name = signal_name
        self.exit_code = exit_code_of(signal_name)  # the shell's code for "killed by it"


class TrainingSaveFailed(Exception):
    """:func:`train` could not write the run's files (a full disk, a quota, a lost mount); the
    message says what is intact, where the current weights went instead, and how to go on."""

    exit_code = 1


class TrainingDiverged(Exception):
    """:func:`train` stopped at the first non-finite loss, gradient norm or weight, after saving
    the last finite state; ``message`` says what was saved and what to change."""

    exit_code = 1
