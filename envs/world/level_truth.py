"""The true vertebra level of a point: the one oracle level labeller of the project.

Every place that needs ground-truth levels (the env's oracle perception, the partial
clouds of the completion data, the labels of the PointNet's training clouds) asks a
:class:`LevelOracle` built from the true bone meshes. World frame, metres.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from envs.core.labels import LUMBAR, VERSE_LEVELS

#: Surface samples per bone mesh of the nearest-bone lookup.
DEFAULT_SAMPLES = 6000
#: Points farther than this (m) from every bone get level 0 (noise, soft-tissue echoes).
DEFAULT_MAX_DIST_M = 0.004


class LevelOracle:
    """Level 1..5 (L1..L5) of the nearest bone surface, 0 for other bones or none near.

    Distances go to ``samples`` seeded uniform surface samples of each mesh (k-d tree),
    exact to the sample spacing (about 1 mm on a lumbar vertebra with the default) and
    far faster than exact point-mesh distances.

    Args:
        meshes: level name (``"L1"``.. ``"L5"``, ``"S"``, ``"T12"``, ...) -> mesh in
            world metres; names outside L1..L5 are bone of level 0.
        samples: surface samples per mesh (>= 1).
        max_dist_m: default largest distance (m) of a labelled point.
    """

    def __init__(self, meshes: Mapping[str, trimesh.Trimesh], samples: int = DEFAULT_SAMPLES,
                 max_dist_m: float = DEFAULT_MAX_DIST_M) -> None:
        if not meshes:
            raise ValueError("a LevelOracle needs at least one bone mesh")
        if isinstance(samples, bool) or int(samples) < 1:
            raise ValueError(f"samples must be an integer >= 1, got {samples!r}")
        if not (np.isfinite(max_dist_m) and max_dist_m > 0):
            raise ValueError(f"max_dist_m must be positive, got {max_dist_m}")
        pts, levels = [], []
        for name, mesh in meshes.items():
            p, _ = trimesh.sample.sample_surface(mesh, int(samples), seed=0)
            pts.append(p)
            levels.append(np.full(len(p), _level_class(name)))
        self._set(np.concatenate(pts), np.concatenate(levels), max_dist_m)

    def _set(self, points_m: np.ndarray, levels: np.ndarray, max_dist_m: float) -> None:
        self.tree = cKDTree(points_m)
        self.sample_levels = np.asarray(levels, dtype=np.int64)
        self.max_dist_m = float(max_dist_m)

    @classmethod
    def from_phantom(cls, phantom, samples: int = DEFAULT_SAMPLES,
                     max_dist_m: float = DEFAULT_MAX_DIST_M) -> LevelOracle:
        """The oracle of a phantom: its spine's meshes, or (a label volume without a
        spine) the centres of its bone voxels that touch another label."""
        spine = getattr(phantom, "spine", None)
        if spine is not None and spine.meshes:
            return cls(spine.meshes, samples, max_dist_m)
        vol = np.asarray(phantom.labels)
        bone = np.isin(vol, list(VERSE_LEVELS))
        edge = np.zeros_like(bone)
        for axis in range(3):
            for shift in (1, -1):
                edge |= bone & (np.roll(vol, shift, axis=axis) != vol)
        ijk = np.argwhere(edge)
        if len(ijk) == 0:
            raise ValueError("the phantom has no bone voxels and no spine meshes")
        class_of = {lab: _level_class(name) for lab, name in VERSE_LEVELS.items()}
        levels = np.vectorize(class_of.get)(vol[tuple(ijk.T)])
        oracle = cls.__new__(cls)
        oracle._set(phantom.origin_m + phantom.spacing_m * ijk, levels, max_dist_m)
        return oracle

    def predict(self, points_m: np.ndarray, max_dist_m: float | None = None) -> np.ndarray:
        """(N,) int64 level (1..5 = L1..L5, 0 other) of each (N, 3) world point; 0 beyond
        ``max_dist_m`` (default: the oracle's)."""
        pts = np.asarray(points_m, dtype=np.float64).reshape(-1, 3)
        if len(pts) == 0:
            return np.zeros(0, dtype=np.int64)
        limit = self.max_dist_m if max_dist_m is None else float(max_dist_m)
        dist, idx = self.tree.query(pts)
        return np.where(dist <= limit, self.sample_levels[idx], 0).astype(np.int64)


def _level_class(name: str) -> int:
    """1..5 for ``"L1"``..``"L5"``, 0 for any other bone."""
    return LUMBAR.index(name) + 1 if name in LUMBAR else 0
