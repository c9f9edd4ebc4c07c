"""What the scan pipeline asks of a shape-completion network (:class:`Completer`).

:class:`completion.model.ShapeCompleter` is the shipped implementation; any object with
these members can stand in (``LumbarSweepEnv(completer=...)``, ``ScanPipeline``).
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class Completer(Protocol):
    """Per-vertebra shape completion in world metres.

    Attributes:
        n_in: points per partial cloud the network takes; the pipeline farthest-point
            resamples every partial to it before calling (so that the completion's own
            normalisation sees the same cloud as the network).
    """

    n_in: int

    def complete_many(self, clouds: list[np.ndarray], levels: list[str]) -> list[np.ndarray]:
        """Completed surfaces ((n_out, 3) world m each) of partials ((N_i, 3) world m) of
        the named levels (``"L1"``..``"L5"``), in one batch."""
        ...

    def complete_with_uncertainty(self, clouds: list[np.ndarray], levels: list[str], k: int,
                                  generators: list | None = None
                                  ) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """As :meth:`complete_many`, with a per-point spread (metres, (n_out,) per cloud)
        from ``k >= 2`` posterior draws; ``generators``, one ``torch.Generator`` per cloud
        (None: torch's global one), seed the draws, clouds sharing one drawing in turn."""
        ...
