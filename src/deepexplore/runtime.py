"""Process-wide runtime settings: things that change the whole process, so only entry points call them.

A library that flips process state as a side effect of building an object surprises every
other user of that process (a test, a notebook, a host application). So nothing in
deepexplore calls these functions on its own: the command line, the benchmark workers and
training call them explicitly, once, at start-up.
"""

from __future__ import annotations

import ctypes
import os

_ALLOCATOR_DONE = False


def configure_allocator() -> bool:
    """Make glibc malloc keep freed memory instead of returning it to the OS (idempotent).

    By default glibc serves allocations above its mmap threshold (128 kB, growing to at most
    32 MB) with fresh ``mmap`` pages and unmaps them on free, so the networks' activations are
    page-faulted in again on every forward: B*N*512 floats = 34 MB in a learner update, 0.5 MB
    for one graph. ``M_MMAP_MAX = 0`` serves them from the heap and a 1 GB
    ``M_TRIM_THRESHOLD`` keeps the heap, so memory is reused warm. Measured here: ReLU / copy
    of a 34 MB tensor 2.5x faster, minor page faults per learner update from ~200k-375k to ~0,
    a whole update ~5-10 % faster (a noisy, shared machine). Cost: the process's RSS stays at
    its peak, which is why it is an explicit call of the processes that run the networks
    (planner, rollout workers, learner) and not something building a network does.
    ``DEEPEXPLORE_NO_MALLOPT=1`` turns the call into a no-op. Returns False where glibc's
    ``mallopt`` is unavailable (nothing changes then).
    """
    global _ALLOCATOR_DONE
    if _ALLOCATOR_DONE:
        return True
    if os.environ.get("DEEPEXPLORE_NO_MALLOPT"):
        return False
    try:
        libc = ctypes.CDLL("libc.so.6")
        m_trim_threshold, m_mmap_max = -1, -4
        ok = bool(libc.mallopt(m_mmap_max, 0)) and bool(libc.mallopt(m_trim_threshold, 1 << 30))
    except (OSError, AttributeError):
        return False
    _ALLOCATOR_DONE = ok
    return ok
