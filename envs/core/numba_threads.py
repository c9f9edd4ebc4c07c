"""Run the simulator's compiled loops on as many threads as torch uses.

The loops (numba, ``nogil``) take a row range ``[start, stop)`` of their outermost
loop as their last two arguments; :func:`run_rows` splits the rows into one
contiguous block per torch thread and runs the blocks on a small thread pool, so that
``torch.set_num_threads(1)`` in an env worker holds for the compiled stages too.
Each row writes only its own outputs, so the result does not depend on the split.

Python threads rather than numba's parallel layer: GNU OpenMP, numba's default on
Linux, makes a process that forks after using it abort, and vector envs and data
loaders fork; numba's fork-safe layer costs more per call than the loops take. The
pool is made again in a forked child (threads do not survive a fork).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

import torch

_POOL: tuple[int, int, ThreadPoolExecutor] | None = None
#: Below this many rows one thread runs them all (a split costs more than it saves).
MIN_ROWS = 64


def _pool(n: int) -> ThreadPoolExecutor:
    global _POOL
    pid = os.getpid()
    if _POOL is None or _POOL[0] != pid or _POOL[1] != n:
        _POOL = (pid, n, ThreadPoolExecutor(max_workers=n, thread_name_prefix="robous-loop"))
    return _POOL[2]


def run_rows(kernel: Callable, n_rows: int, *args) -> None:
    """``kernel(*args, start, stop)`` over ``[0, n_rows)``, in one block per torch
    thread (one call when torch uses one thread or there are few rows)."""
    n = max(1, min(torch.get_num_threads(), n_rows // MIN_ROWS))
    if n == 1:
        kernel(*args, 0, n_rows)
        return
    edges = [n_rows * i // n for i in range(n + 1)]
    pool = _pool(n)
    futures = [pool.submit(kernel, *args, a, b)
               for a, b in zip(edges[:-1], edges[1:], strict=True)]
    for f in futures:
        f.result()
