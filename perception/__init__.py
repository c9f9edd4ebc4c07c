"""Perception: B-mode frames -> bone masks -> compounded volume -> labelled surface points.

Stages (each takes and returns plain arrays, world metres; :class:`envs.pipeline.ScanPipeline`
chains them; the trainers are in :mod:`perception.train`):

- :class:`perception.segmentation.BoneSegmenter`: U-Net bone masks of (N, H, W) frames.
- :class:`perception.compounding.Compounder`: max-on-overlap compounding of masks at
  their tracked poses into a block-sparse grid (the scan pipeline uses 1 mm).
- :func:`perception.surface.extract_surface_points`: marching-cubes vertices of the
  compounded masks, farthest point sampled (4096 by default).
- :class:`perception.levels.LevelClassifier`: PointNet labels 1..5 (L1..L5), 0 other;
  :func:`perception.levels.level_crops`: per-level boxes with neighbour context.

The names are importable from this package too; they load on first use, so that
``import perception`` stays light.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "BoneSegmenter": "perception.segmentation",
    "Compounder": "perception.compounding",
    "Volume": "perception.compounding",
    "extract_surface_points": "perception.surface",
    "LevelClassifier": "perception.levels",
    "level_crops": "perception.levels",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'perception' has no attribute {name!r}")
