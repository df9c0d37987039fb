"""Benchmark episodes as Ray tasks on a cluster (``deepexplore benchmark --address``).

The local pool's counterpart in :func:`deepexplore.bench.runner.run_benchmark`: the same
jobs, the same episode function (``bench.jobs.run_job``) and the same records, as they finish;
the record log, resume, progress bar and outputs stay the runner's. What this module adds is
what a cluster needs:

* one Ray task per episode (``num_cpus=1``, so planning times stay per-core), at most
  ``IN_FLIGHT_PER_CPU`` times the cluster's CPUs queued at once, so the driver holds the
  maps of a bounded number of episodes however many the sweep has;
* maps: generator specs (``generated:7``, ``office:2``) are built on the worker from the
  spec; a map file (PNG, ROS YAML + image) is read by the driver, which may be the only
  machine that has it, and its ``GridMap`` is shipped through Ray's object store, put once
  and shared by that map's episodes;
* policy files: a ``--checkpoint`` (``planner_kwargs``' ``checkpoint``) that is a file here
  is shipped the same way and written once per worker node (a settings-embedded path,
  ``drl:checkpoint=PATH``, must be readable on every node);
* a worker that dies (killed, out of memory, its node lost) is retried once by Ray
  (``max_retries=1``); a second loss gives an error record for that episode alone;
* leaving early (an interrupt, the caller stopping) ends every queued and running task (the
  driver disconnects, which ends its job's workers; ``ray.cancel(force=True)`` where the
  caller keeps its own connection), so nothing keeps running on the cluster; the records
  that finished are the caller's already.

:func:`connect` is also what training's Ray collector uses (``train --address``), so both
commands fail the same way, with the fix in the message, when no cluster answers.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import os
import socket
import tempfile
import time
from collections import deque
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

from deepexplore.maps import GridMap, load_map
from deepexplore.maps.catalog import GENERATORS
from deepexplore.signals import Interrupted, handlers_kept, received_signal
from deepexplore.specs import spec_name

if TYPE_CHECKING:
    from deepexplore.bench.jobs import Job

#: Queued episodes per cluster CPU: enough that no CPU idles while the driver hears of a
#: finished task and submits the next, few enough that the driver's shipped maps stay bounded.
IN_FLIGHT_PER_CPU = 2
#: Seconds between re-reads of the cluster's CPU count (nodes may join or leave mid-run).
RESIZE_EVERY_S = 5.0


class ClusterError(ConnectionError):
    """No Ray cluster at the address given (or none could be joined); the message says what to do.
    An OSError, so the commands that catch bad input (``train``'s ``main``) report it as one line."""


class WorkerLost(RuntimeError):
    """The Ray worker of an episode died twice (the first loss is retried); ends up in its error record."""


def connect(address: str) -> bool:
    """Join the Ray cluster at ``address`` (``HOST:PORT`` of its head, or ``auto`` for the one this
    machine's ``ray start`` runs); returns whether this call connected (False: Ray was already
    initialised in this process, e.g. by a library user, who then also disconnects).

    ``ray.init`` puts its own SIGTERM handler in place, which would end the process without
    cancelling the tasks or saying what was saved; the handlers in place before it (the
    benchmark's and training's) are put back.
    """
    import ray  # here: the local pool never loads ray

    if ray.is_initialized():
        return False
    if not address or not isinstance(address, str):
        raise ClusterError(f"--address {address!r} is not a Ray address; give HOST:PORT of the cluster's head "
                           "(what `ray start --head` prints) or auto")
    check_address(address)
    with handlers_kept():
        try:
            ray.init(address=address, include_dashboard=False, log_to_driver=False, configure_logging=False)
        except (ConnectionError, RuntimeError, ValueError) as e:
            where = "on this machine" if address == "auto" else f"at {address}"
            why = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
            raise ClusterError(
                f"could not join a Ray cluster {where} ({why}); where none runs, start one with `ray start --head` "
                "(and `ray start --address HEAD:PORT` on each other node), then give --address HEAD:PORT, or auto "
                "on a node of the cluster; every node needs this Ray version and deepexplore (docs/cluster.md)"
            ) from None
    return True


def check_address(address: str, timeout_s: float = 5.0) -> None:
    """Refuse a ``HOST:PORT`` where nothing listens, at once (``ray.init`` would retry it for minutes),
    without loading Ray: the benchmark calls it with its other checks, before the record log opens."""
    host, sep, port = address.rpartition(":")
    if address == "auto" or "://" in address:  # auto: Ray reads this machine's cluster file; ray://: Ray Client
        return
    if not sep or not host or not port.isdigit():
        raise ClusterError(f"--address {address!r} is not HOST:PORT; give the head's address as `ray start --head` "
                           "prints it (e.g. 10.0.0.5:6379), or auto on a node of the cluster")
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s).close()
    except OSError as e:
        raise ClusterError(f"no Ray cluster answers at {address} ({e.strerror or type(e).__name__}); start its "
                           "head with `ray start --head --port PORT` there (docs/cluster.md), or check the host "
                           "and port") from None


def cluster_cpus() -> int:
    """The CPUs of the cluster's live nodes (at least 1, so a run waits for nodes rather than failing)."""
    import ray

    return max(1, int(ray.cluster_resources().get("CPU", 0)))


def is_generated(spec: str) -> bool:
    """Whether ``spec`` names a generator (``generated:7``): every worker builds it from the spec alone."""
    return ":" in spec and spec_name(spec) in GENERATORS


_worker_ready = False
_local_copies: dict[str, str] = {}  # in a worker: the driver's path of a shipped file -> this node's copy


def _episode_task(run_job: Callable[..., dict], job: Job, gridmap: GridMap | None, files: dict[str, Any]) -> dict:
    """One episode in a Ray worker: the local pool's worker set-up once per process, the shipped
    files of ``job`` written on this node (``files``: the driver's path -> object-store reference),
    then ``run_job``."""
    global _worker_ready
    if not _worker_ready:
        from deepexplore.bench.jobs import init_worker as _init_worker
        _init_worker()
        _worker_ready = True
    if files:
        job = dataclasses.replace(job, planner_kwargs=tuple(
            (name, {**kw, "checkpoint": _local_copy(kw["checkpoint"], files[kw["checkpoint"]])}
             if kw.get("checkpoint") in files else kw) for name, kw in job.planner_kwargs))
    # Arrays out of the object store are read-only views of shared memory; the episode gets its
    # own writable copy, as a map loaded from its file would be.
    return run_job(job, None if gridmap is None else copy.deepcopy(gridmap))


def _local_copy(path: str, ref: Any) -> str:
    """This node's copy of the driver's file ``path``, written once (named by its content, so
    the workers of a node share one copy and a changed file is never mistaken for the old one)."""
    if path not in _local_copies:
        import ray
        data = ray.get(ref)
        folder = Path(tempfile.gettempdir()) / "deepexplore-shipped"
        folder.mkdir(exist_ok=True)
        target = folder / f"{hashlib.sha256(data).hexdigest()[:24]}{Path(path).suffix}"
        if not target.is_file():  # written aside then renamed: a worker beside this one may read it now
            tmp = target.with_name(f"{target.name}.{os.getpid()}.tmp")
            tmp.write_bytes(data)
            os.replace(tmp, target)
        _local_copies[path] = str(target)
    return _local_copies[path]


def _shipped_files(jobs: list[Job]) -> dict[str, Any]:
    """The policy files the jobs name that exist here, each put in the object store once (a
    shipped model's name is not a file, even where a file of that name is here: every node has it)."""
    import ray

    from deepexplore.policy.checkpoint import SHIPPED_MODELS

    paths = {kw["checkpoint"] for job in jobs for _, kw in job.planner_kwargs
             if isinstance(kw.get("checkpoint"), (str, os.PathLike)) and kw["checkpoint"] not in SHIPPED_MODELS
             and Path(kw["checkpoint"]).is_file()}
    return {path: ray.put(Path(path).read_bytes()) for path in paths}


class _MapShipper:
    """Map files read by the driver and put in the object store, once per map, freed when its
    last episode is done (the object store then drops it)."""

    def __init__(self, jobs: list[Job]) -> None:
        self.left: dict[str, int] = {}
        for job in jobs:
            self.left[job.map_spec] = self.left.get(job.map_spec, 0) + 1
        self.refs: dict[str, Any] = {}

    def get(self, spec: str) -> Any:
        """The object-store reference of ``spec``'s map, or None where workers build it from the spec.
        Raises what :func:`load_map` raises for a bad file (the caller makes its error record)."""
        if is_generated(spec):
            return None
        if spec not in self.refs:
            import ray
            self.refs[spec] = ray.put(load_map(spec))
        return self.refs[spec]

    def done(self, spec: str) -> None:
        self.left[spec] -= 1
        if not self.left[spec]:
            self.refs.pop(spec, None)


def ray_episodes(jobs: list[Job], address: str, run_job: Callable[..., dict] | None = None) -> Iterator[dict]:
    """Each job's record as it finishes, played as Ray tasks on the cluster at ``address``.

    ``run_job(job, gridmap_or_None) -> record`` plays one episode (default: the local pool's
    ``bench.jobs.run_job``; tests hand in their own). Closing the generator early cancels every
    task still queued or running.
    """
    from deepexplore.bench.jobs import error_record
    from deepexplore.bench.jobs import run_job as _run_job

    if not jobs:  # everything resumed from the record log: no need of the cluster
        return
    run_job = _run_job if run_job is None else run_job
    connected = connect(address)
    import ray

    task = ray.remote(num_cpus=1, max_retries=1, retry_exceptions=False)(_episode_task)
    queue = deque(jobs)
    maps = _MapShipper(jobs)
    files = _shipped_files(jobs)
    running: dict[Any, Job] = {}  # ObjectRef -> its job
    finished = False
    limit, sized = IN_FLIGHT_PER_CPU * cluster_cpus(), time.monotonic()
    try:
        while queue or running:
            if time.monotonic() - sized > RESIZE_EVERY_S:
                limit, sized = IN_FLIGHT_PER_CPU * cluster_cpus(), time.monotonic()
            while queue and len(running) < limit:
                job = queue.popleft()
                try:
                    gridmap = maps.get(job.map_spec)
                except Exception as e:  # a bad map file: the record the local pool's worker would give
                    maps.done(job.map_spec)
                    yield error_record(job.map_spec, job.planner, e)
                    continue
                needs = {kw.get("checkpoint") for _, kw in job.planner_kwargs} & set(files)
                running[task.remote(run_job, job, gridmap, {p: files[p] for p in needs})] = job
            if not running:
                continue
            # A timeout, so that a resize (nodes joining) is seen while long episodes run.
            ready, _ = ray.wait(list(running), num_returns=1, timeout=RESIZE_EVERY_S)
            for ref in ready:
                job = running.pop(ref)
                maps.done(job.map_spec)
                yield _record(ray, ref, job, error_record)
        finished = True
    except KeyboardInterrupt as e:
        # Ray's blocking calls run signal handlers and turn what they raise into a plain
        # KeyboardInterrupt: give the benchmark's Interrupted back its signal.
        signum = received_signal()
        if signum is not None and not isinstance(e, Interrupted):
            raise Interrupted(signum) from None
        raise
    finally:
        if connected:
            # Disconnecting ends this driver's job, and the cluster ends the job's workers with it: the
            # running tasks stop and the queued ones never start. (ray.cancel(force=True) as well races
            # with tasks finishing at that moment, which aborts the driver inside Ray, 2.61.)
            ray.shutdown()
        elif not finished:  # a connection the caller owns and keeps: cancel what this run queued
            for ref in running:
                ray.cancel(ref, force=True)  # force: end the worker processes running them now


def _record(ray: Any, ref: Any, job: Job, error_record: Callable[[str, str, BaseException], dict]) -> dict:
    """A finished task's record, or the error record of an episode that could not be played."""
    try:
        return ray.get(ref)
    except ray.exceptions.RayTaskError as e:  # what _run_job does not catch (e.g. SystemExit in a planner)
        return error_record(job.map_spec, job.planner, e.cause if isinstance(e.cause, BaseException) else e)
    except ray.exceptions.RayError as e:  # the worker or its node died, and died again on the retry
        return error_record(job.map_spec, job.planner, WorkerLost(
            f"the Ray worker playing this episode died twice ({type(e).__name__}); rerun the same command to try "
            "it again"))
