"""A child interpreter with a memory cap, for the tests of size bounds."""

from __future__ import annotations

import os
import resource
import subprocess
import sys
import textwrap

# Address space of a child that checks a size bound: the interpreter, torch and the package take
# about 1.1 GB; a bound that fails allocates far more and dies here instead of taking the machine.
MEMORY_CAP = 4 * 2**30


def run_capped(code: str, timeout: float = 120) -> subprocess.CompletedProcess:
    """``code`` in a fresh interpreter limited to MEMORY_CAP bytes of address space."""
    def cap() -> None:
        resource.setrlimit(resource.RLIMIT_AS, (MEMORY_CAP, MEMORY_CAP))
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True,
                          timeout=timeout, preexec_fn=cap, env=env)
