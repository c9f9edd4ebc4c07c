"""Phantom: a label volume of the back (world frame, metres) plus the skin surface.

World frame (DESIGN.md): patient prone on a table, x to the patient's left, y cranial,
z up out of the back. The volume is axis-aligned with the world and isotropic:
voxel ``labels[i, j, k]`` has its centre at ``origin_m + spacing_m * (i, j, k)``.
Labels are those of :mod:`envs.labels`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:  # pragma: no cover
    import trimesh

    from envs.anatomy import Spine


@dataclass
class Phantom:
    """A label volume with its geometry.

    Attributes:
        labels: (nx, ny, nz) uint8 label volume, axes along world x, y, z.
        spacing_m: isotropic voxel size in metres.
        origin_m: (3,) world position (metres) of the centre of voxel (0, 0, 0).
        back_surface: skin (patient) or gel top (phantom) as a trimesh, world metres.
        spine: the :class:`envs.anatomy.Spine` inside, when known.
        kind: ``"patient"``, ``"phantom"`` (gel block) or ``"nifti"``.
        meta: free-form provenance (seed, parameters, source file).
    """

    labels: np.ndarray
    spacing_m: float
    origin_m: np.ndarray
    back_surface: trimesh.Trimesh | None = None
    spine: Spine | None = None
    kind: str = "patient"
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        labels = np.asarray(self.labels)
        if labels.ndim != 3:
            raise ValueError(f"labels must be a 3-D volume, got shape {labels.shape}")
        if labels.dtype != np.uint8:
            if not np.issubdtype(labels.dtype, np.integer):
                raise ValueError(f"labels must be integer, got dtype {labels.dtype}")
            if labels.min() < 0 or labels.max() > 255:
                raise ValueError(f"labels out of uint8 range: [{labels.min()}, {labels.max()}]")
            labels = labels.astype(np.uint8)
        self.labels = labels
        if not np.isfinite(self.spacing_m) or self.spacing_m <= 0:
            raise ValueError(f"spacing_m must be positive, got {self.spacing_m}")
        self.spacing_m = float(self.spacing_m)
        origin = np.asarray(self.origin_m, dtype=np.float64).reshape(-1)
        if origin.shape != (3,) or not np.all(np.isfinite(origin)):
            raise ValueError(f"origin_m must be 3 finite numbers, got {self.origin_m}")
        self.origin_m = origin

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(self.labels.shape)  # type: ignore[return-value]

    @property
    def extent_m(self) -> np.ndarray:
        """(2, 3) world bounds (metres) of the voxel centres: [min, max]."""
        hi = self.origin_m + self.spacing_m * (np.asarray(self.shape) - 1)
        return np.stack([self.origin_m, hi])

    def world_to_index(self, points_m: np.ndarray) -> np.ndarray:
        """(..., 3) world metres -> (..., 3) fractional voxel indices."""
        return (np.asarray(points_m, dtype=np.float64) - self.origin_m) / self.spacing_m

    def index_to_world(self, ijk: np.ndarray) -> np.ndarray:
        """(..., 3) voxel indices -> (..., 3) world metres (voxel centres)."""
        return self.origin_m + self.spacing_m * np.asarray(ijk, dtype=np.float64)

    def label_at(self, points_m: np.ndarray) -> np.ndarray:
        """Nearest-voxel label at (..., 3) world points; AIR outside the volume."""
        idx = np.rint(self.world_to_index(points_m)).astype(np.int64)
        inside = np.all((idx >= 0) & (idx < np.asarray(self.shape)), axis=-1)
        out = np.zeros(idx.shape[:-1], dtype=np.uint8)
        i = idx[inside]
        out[inside] = self.labels[i[:, 0], i[:, 1], i[:, 2]]
        return out
