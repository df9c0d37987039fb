"""Runs rollout workers in this process (``workers=0``) or as Ray actors, replacing dead ones."""

from __future__ import annotations

import logging
import os
from typing import Any, Callable

from deepexplore.rl.workers import RolloutWorker

log = logging.getLogger(__name__)


class LocalCollector:
    """Everything in the learner's process: deterministic, for debugging and tests."""

    def __init__(self, make_worker: Callable[[int], RolloutWorker]):
        self.worker = make_worker(0)
        self.num_workers = 1
        self.replaced = 0

    def broadcast(self, state_dict: dict, version: int) -> None:
        self.worker.set_weights(state_dict, version)

    def run(self, calls: list[tuple[str, tuple]]) -> list[Any]:
        return [getattr(self.worker, name)(*args) for name, args in calls]

    def close(self) -> None:
        pass


class RayCollector:
    """N Ray actors; calls are spread round-robin; an actor that dies is replaced and its call re-run."""

    def __init__(self, make_worker: Callable[[int], RolloutWorker], num_workers: int, address: str | None):
        import ray  # here: in-process training (--workers 0) never loads ray
        self.ray = ray
        if address is not None:  # the benchmark's way in: same errors (no cluster there: the fix said)
            from deepexplore.bench.cluster import connect
            connect(address)
        elif not ray.is_initialized():  # a Ray instance of this machine's own, started here
            ray.init(address=None, include_dashboard=False, log_to_driver=False,
                     ignore_reinit_error=True, configure_logging=False)
        self._make = make_worker
        self._remote_cls = ray.remote(num_cpus=1)(_RayWorker)
        self.num_workers = num_workers
        self.workers = [self._spawn(i) for i in range(num_workers)]
        self.replaced = 0
        self._weights = None
        self._version = -1
        self._next = 0
        self.pending: dict[Any, tuple[int, str, tuple]] = {}

    def _spawn(self, i: int):
        return self._remote_cls.remote(self._make, i)

    def broadcast(self, state_dict: dict, version: int) -> None:
        self._weights = self.ray.put(state_dict)
        self._version = version
        for w in self.workers:
            w.set_weights.remote(self._weights, version)

    def submit(self, name: str, args: tuple, worker: int | None = None):
        if worker is None:
            worker = self._next
            self._next = (self._next + 1) % self.num_workers
        ref = getattr(self.workers[worker], name).remote(*args)
        self.pending[ref] = (worker, name, args)
        return ref

    def _replace(self, worker: int) -> None:
        log.warning("rollout worker %d died; starting a replacement", worker)
        self.replaced += 1
        self.workers[worker] = self._spawn(worker)
        if self._weights is not None:
            self.workers[worker].set_weights.remote(self._weights, self._version)

    def wait_one(self) -> tuple[int, Any]:
        """Block until one submitted call finishes; returns (worker, result)."""
        ray = self.ray
        while True:
            done, _ = ray.wait(list(self.pending), num_returns=1)
            ref = done[0]
            worker, name, args = self.pending.pop(ref)
            try:
                return worker, ray.get(ref)
            except (ray.exceptions.RayActorError, ray.exceptions.WorkerCrashedError):
                self._replace(worker)
                self.submit(name, args, worker)

    def run(self, calls: list[tuple[str, tuple]]) -> list[Any]:
        for name, args in calls:
            self.submit(name, args)
        out = []
        while self.pending:
            out.append(self.wait_one()[1])
        return out

    def close(self) -> None:
        for w in self.workers:
            self.ray.kill(w)
        self.workers = []


class _RayWorker:
    """Ray actor shell: builds the worker inside the actor's process."""

    def __init__(self, make_worker, index):
        self.worker = make_worker(index)

    def set_weights(self, state_dict, version):
        self.worker.set_weights(state_dict, version)

    def dagger_episode(self, *args):
        return self.worker.dagger_episode(*args)

    def sac_episode(self, *args):
        return self.worker.sac_episode(*args)

    def pid(self):
        return os.getpid()
