"""Wall-clock time per pipeline stage, for benchmarks and ``info["timings_s"]``."""

from __future__ import annotations

import time
from collections.abc import Iterable, Iterator
from contextlib import contextmanager


class StageTimes(dict):
    """Seconds spent per named stage since the last :meth:`zero` (a ``dict`` of floats).

    ``with times.timed("surface"): ...`` adds the block's wall time to ``times["surface"]``.
    """

    def __init__(self, stages: Iterable[str] = ()) -> None:
        super().__init__(dict.fromkeys(stages, 0.0))

    @contextmanager
    def timed(self, stage: str) -> Iterator[None]:
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self[stage] = self.get(stage, 0.0) + time.perf_counter() - t0

    def zero(self) -> None:
        """Every stage back to 0 s (the keys stay)."""
        for k in self:
            self[k] = 0.0
