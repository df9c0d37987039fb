"""The benchmark's local worker pool: each job's record as it finishes, in this process, in worker
processes, or as Ray tasks on a cluster (:mod:`deepexplore.bench.cluster`), and the process plumbing
around it: a worker leaves interrupts to the main process and dies with it (the parent-death signal of
:func:`deepexplore.signals.worker_signals`), plans on one core (:func:`deepexplore.bench.jobs.init_worker`),
and on any exit other than the end of the run the workers are terminated at once; how many workers a run
starts (:func:`worker_count`).
"""

from __future__ import annotations

import os
import time
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed

from deepexplore.bench.jobs import Job
from deepexplore.bench.jobs import init_worker as _init_worker
from deepexplore.bench.jobs import run_job as _run_job  # looked up here at each call (tests replace it)
from deepexplore.signals import worker_signals


def _init_pool_worker(main_pid: int) -> None:
    """A worker process of the local pool: the main process alone handles interrupts, and stops
    the workers (:func:`deepexplore.signals.worker_signals`); then one core per worker."""
    worker_signals(main_pid)
    _init_worker()


def worker_count(workers: int, jobs: int) -> int:
    """Workers actually started: never more than there are episodes to run, at least 1."""
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers must be a whole number >= 1, got {workers!r}")
    return max(1, min(workers, jobs))


def episodes(jobs: list[Job], workers: int, address: str | None = None) -> Iterator[dict]:
    """Each job's record as it finishes: in order in this process, as completed in workers, or
    as completed in Ray tasks on the cluster at ``address`` (:mod:`deepexplore.bench.cluster`).

    On any exit other than running to the end (an interrupt, the caller stopping early, a
    worker dying) the workers are terminated at once (on a cluster: its tasks cancelled):
    nothing waits for their episodes.
    """
    if address is not None:
        from deepexplore.bench.cluster import ray_episodes
        yield from ray_episodes(jobs, address)
        return
    if workers <= 1:
        _init_worker()
        for job in jobs:
            yield _run_job(job)
        return
    pool = ProcessPoolExecutor(max_workers=workers, initializer=_init_pool_worker, initargs=(os.getpid(),))
    finished = False
    try:
        futures = [pool.submit(_run_job, job) for job in jobs]
        for future in as_completed(futures):
            yield future.result()
        finished = True
    finally:
        if finished:
            pool.shutdown()
        else:
            _terminate(pool)


def _terminate(pool: ProcessPoolExecutor) -> None:
    """Stop a pool now: cancel queued jobs and end the running ones' processes."""
    # The executor has no public way to stop running calls before Python 3.14 (terminate_workers),
    # so its process table is read directly; shutdown() below drops it.
    processes = list((getattr(pool, "_processes", None) or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for p in processes:
        if p.is_alive():
            p.terminate()
    deadline = time.monotonic() + 3.0
    for p in processes:
        p.join(max(0.0, deadline - time.monotonic()))
        if p.is_alive():  # SIGTERM is not ignored in workers, but a process stuck in the kernel may linger
            p.kill()
            p.join(1.0)
    # Let the executor's manager thread see its dead workers and close its wake-up pipe now:
    # otherwise the interpreter's exit hook can write to that pipe while the thread closes it,
    # and prints "OSError: Bad file descriptor" after the run's last line.
    manager = getattr(pool, "_executor_manager_thread", None)
    if manager is not None:
        manager.join(3.0)
