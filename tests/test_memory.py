"""envs.core.memory: freed heap pages of a worker thread go back to the OS."""

from __future__ import annotations

import os
import platform
import threading

import numpy as np
import pytest

from envs.core.memory import _malloc_trim, release_free_heap


def _rss_mb() -> float:
    with open(f"/proc/{os.getpid()}/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def test_release_free_heap_returns_a_bool():
    assert isinstance(release_free_heap(), bool)


@pytest.mark.skipif(platform.system() != "Linux" or platform.libc_ver()[0] != "glibc",
                    reason="malloc_trim is glibc's")
def test_trim_returns_what_a_thread_freed():
    assert _malloc_trim() is not None
    # 16 KB blocks (below glibc's mmap threshold) from a second thread: its own arena,
    # whose pages glibc keeps after the blocks are freed
    def churn():
        blocks = [np.ones(2048) for _ in range(18_000)]  # ~290 MB
        del blocks

    release_free_heap()
    t = threading.Thread(target=churn)
    t.start()
    t.join()
    kept = _rss_mb()
    assert release_free_heap()
    assert kept - _rss_mb() > 100.0  # a third of it at least (a no-op: about 0)
