"""Procedural lumbar spine (L1-L5, sacrum, optional T12) as watertight meshes.

World frame (DESIGN.md), metres: x to the patient's left, y cranial, z posterior (up,
the patient lies prone).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import trimesh


@dataclass
class Spine:
    """A sampled spine.

    Attributes:
        meshes: level name (``"L1"``..``"L5"``, ``"S"``, ``"T12"`` when present) ->
            watertight trimesh in world metres.
        landmarks: name -> (3,) world metres. Per lumbar level ``Lk``:
            ``Lk/body_center``, ``Lk/spinous_tip`` (posterior tip of the spinous
            process), ``Lk/lamina_center`` (posterior midline of the lamina),
            ``Lk/tp_left``, ``Lk/tp_right`` (transverse-process tips),
            ``Lk/facet_left``, ``Lk/facet_right`` (inferior facet joint centres);
            sacrum: ``S/top`` (centre of the S1 endplate), ``S/crest`` (top of the
            median sacral crest).
        seed: the seed that made it (None for loaded spines).
        params: the sampled parameters (mm / degrees), for provenance.
    """

    meshes: dict[str, trimesh.Trimesh]
    landmarks: dict[str, np.ndarray] = field(default_factory=dict)
    seed: int | None = None
    params: dict[str, Any] = field(default_factory=dict)

    @property
    def levels(self) -> list[str]:
        return list(self.meshes)
