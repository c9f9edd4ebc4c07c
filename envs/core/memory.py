"""Hand the C heap's free memory back to the operating system (glibc ``malloc_trim``).

A batched vector env steps its envs on several threads of one process. glibc gives
each thread its own heap arena and keeps the pages of freed blocks, so a worker's
resident memory creeps up over thousands of steps (measured: +164 MB in 1,000 env
steps of 4 envs in one process) although nothing stays allocated: after a trim it is
back at its level after warm-up, and the Python-level allocations grew by 6 MB. The
batched env trims after each step in which an episode ended.

Elsewhere than glibc (macOS, Windows, musl) :func:`release_free_heap` does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools


@functools.cache
def _malloc_trim():
    """glibc's ``malloc_trim`` or None where the C library has none."""
    name = ctypes.util.find_library("c")
    if name is None:
        return None
    try:
        fn = ctypes.CDLL(name).malloc_trim
    except (OSError, AttributeError):
        return None
    fn.argtypes, fn.restype = [ctypes.c_size_t], ctypes.c_int
    return fn


def release_free_heap() -> bool:
    """Return the heap's free pages to the OS; True if the C library could trim (and
    some memory was released), False where it cannot or nothing was released."""
    fn = _malloc_trim()
    return bool(fn(0)) if fn is not None else False
