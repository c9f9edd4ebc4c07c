"""The true vertebra level of a point: the one oracle level labeller of the project.

Every place that needs ground-truth levels (the env's oracle perception, the partial
clouds of the completion data, the labels of the PointNet's training clouds) asks a
:class:`LevelOracle` built from the true bone meshes. World frame, metres.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from envs.core.labels import LEVEL_LABELS, LUMBAR, VERSE_LEVELS

#: Surface samples per bone mesh of the nearest-bone lookup.
DEFAULT_SAMPLES = 6000
#: Points farther than this (m) from every bone get level 0 (noise, soft-tissue echoes).
DEFAULT_MAX_DIST_M = 0.004
#: Voxel (m) of the lookup table that answers most queries without the k-d tree.
LOOKUP_VOXEL_M = 1.5e-3
#: Most voxels (one byte each) of a lookup table; a larger box takes coarser voxels.
LOOKUP_MAX_VOXELS = 1 << 24
#: Allowance (m) for rounding in the lookup's bounds, far above float64 error here.
_SLACK_M = 1e-9


class LevelOracle:
    """Level 1..5 (L1..L5) of the nearest bone surface, 0 for other bones or none near;
    :meth:`bones` gives the nearest bone's VerSe label instead (the sacrum, T12, ...).

    Distances go to ``samples`` seeded uniform surface samples of each mesh (k-d tree),
    exact to the sample spacing (about 1 mm on a lumbar vertebra with the default) and
    far faster than exact point-mesh distances. At the oracle's own ``max_dist_m`` a
    voxel table (:class:`_LevelLookup`), filled as queries reach it, answers the points
    whose answer it can prove, with the same result as the tree.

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
        pts, bones = [], []
        for name, mesh in meshes.items():
            p, _ = trimesh.sample.sample_surface(mesh, int(samples), seed=0)
            pts.append(p)
            bones.append(np.full(len(p), LEVEL_LABELS.get(name, 0)))
        self._set(np.concatenate(pts), np.concatenate(bones), max_dist_m)

    def _set(self, points_m: np.ndarray, bones: np.ndarray, max_dist_m: float) -> None:
        """Samples (P, 3) world metres and their (P,) VerSe labels (0: not a VerSe bone)."""
        self.tree = cKDTree(points_m)
        self.sample_bones = np.asarray(bones, dtype=np.int64)
        self.sample_levels = _LEVEL_OF_VERSE[self.sample_bones]
        self.max_dist_m = float(max_dist_m)
        self._lookup: _LevelLookup | None = None  # built by the first predict()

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
        oracle = cls.__new__(cls)
        oracle._set(phantom.origin_m + phantom.spacing_m * ijk, vol[tuple(ijk.T)], max_dist_m)
        return oracle

    def predict(self, points_m: np.ndarray, max_dist_m: float | None = None) -> np.ndarray:
        """(N,) int64 level (1..5 = L1..L5, 0 other) of each (N, 3) world point; 0 beyond
        ``max_dist_m`` (default: the oracle's)."""
        pts = np.asarray(points_m, dtype=np.float64).reshape(-1, 3)
        if len(pts) == 0:
            return np.zeros(0, dtype=np.int64)
        limit = self.max_dist_m if max_dist_m is None else float(max_dist_m)
        if limit != self.max_dist_m:
            return self._query(pts, limit)
        lookup = getattr(self, "_lookup", None)  # None: built now (or unpickled from before)
        if lookup is None:
            lookup = self._lookup = _LevelLookup(self.tree, self.sample_levels, limit)
        out = lookup.levels(pts)
        rest = np.flatnonzero(out < 0)
        if len(rest):
            out[rest] = self._query(pts[rest], limit)
        return out

    def bones(self, points_m: np.ndarray, max_dist_m: float | None = None) -> np.ndarray:
        """(N,) int64 VerSe label (:data:`envs.core.labels.VERSE_LEVELS`: 19 T12, 20-24
        L1-L5, 25 L6, 26 sacrum) of the bone nearest each (N, 3) world point; 0 beyond
        ``max_dist_m`` (default: the oracle's) or for a mesh of another name."""
        pts = np.asarray(points_m, dtype=np.float64).reshape(-1, 3)
        if len(pts) == 0:
            return np.zeros(0, dtype=np.int64)
        limit = self.max_dist_m if max_dist_m is None else float(max_dist_m)
        return self._query(pts, limit, self.sample_bones)

    def _query(self, pts: np.ndarray, limit: float,
               values: np.ndarray | None = None) -> np.ndarray:
        """The k-d tree's answer: ``values`` (default: the level) of the nearest sample,
        0 beyond ``limit`` (m)."""
        dist, idx = self.tree.query(pts)
        values = self.sample_levels if values is None else values
        return np.where(dist <= limit, values[idx], 0).astype(np.int64)


class _LevelLookup:
    """The oracle's answers at one distance limit, cached per voxel as queries reach
    them (world metres).

    A voxel (centre ``c``, half-diagonal ``r``) holds a level only when the tree's
    answer is provably that level for every point in it: all of it lies beyond the
    limit of every sample (level 0), or all of it lies within the limit of its nearest
    sample while every sample of another level is farther from each of its points
    than that one (``d_other(c) - r > d_near(c) + r``). Other voxels, and points
    outside the table, are left to the tree: the answers are exactly the tree's.

    Args:
        tree: k-d tree of the (P, 3) samples (world metres).
        levels: (P,) int64 level of each sample.
        limit_m: largest distance (m) of a labelled point.
        voxel_m: voxel edge (m), coarsened to keep the table under
            :data:`LOOKUP_MAX_VOXELS`.
    """

    def __init__(self, tree: cKDTree, levels: np.ndarray, limit_m: float,
                 voxel_m: float = LOOKUP_VOXEL_M) -> None:
        pts = tree.data
        reach = limit_m + 2 * voxel_m
        while True:
            self.lo = pts.min(axis=0) - reach
            self.shape = np.ceil((pts.max(axis=0) + reach - self.lo) / voxel_m).astype(np.int64)
            if int(np.prod(self.shape)) <= LOOKUP_MAX_VOXELS:
                break
            voxel_m *= 2.0
        self.voxel_m, self.limit_m = voxel_m, limit_m
        self.r = voxel_m * math.sqrt(3.0) / 2.0 + _SLACK_M
        self.tree, self.sample_levels = tree, levels
        # Per level: k-d tree and bounding box (lo, hi) of its samples.
        self.per_level = {}
        for k in np.unique(levels):
            p = pts[levels == k]
            self.per_level[int(k)] = (cKDTree(p), p.min(axis=0), p.max(axis=0))
        self.state = np.full(int(np.prod(self.shape)), -2, dtype=np.int8)  # -2: not yet

    def levels(self, pts: np.ndarray) -> np.ndarray:
        """(N,) int64 level of each (N, 3) point, -1 where the tree must answer."""
        q = np.floor((pts - self.lo) / self.voxel_m)
        ok = np.all((q >= 0) & (q < self.shape), axis=1)
        ids = np.zeros(len(pts), dtype=np.int64)
        ids[ok] = np.ravel_multi_index(q[ok].astype(np.int64).T, self.shape)
        new = np.unique(ids[ok & (self.state[ids] == -2)])
        if len(new):
            self.state[new] = self._fill(new)
        return np.where(ok, self.state[ids], -1).astype(np.int64)

    def _fill(self, ids: np.ndarray) -> np.ndarray:
        """(K,) int8 entries of the voxels ``ids``: a level, or -1 (the tree answers)."""
        c = self.lo + self.voxel_m * (np.stack(np.unravel_index(ids, self.shape), 1) + 0.5)
        r, limit = self.r, self.limit_m
        d, i = self.tree.query(c, distance_upper_bound=limit + r + _SLACK_M)
        out = np.full(len(ids), -1, dtype=np.int8)
        out[~(d - r - _SLACK_M <= limit)] = 0  # every point beyond the limit (inf: none near)
        near = np.flatnonzero(d + r + _SLACK_M <= limit)
        lv, cn = self.sample_levels[i[near]], c[near]
        # Samples of another level beyond ``bound`` of a centre cannot spoil its voxel.
        bound = d[near] + 2 * r + 2 * _SLACK_M
        top, other = float(bound.max(initial=0.0)), np.full(len(near), np.inf)
        for j, (tree, lo, hi) in self.per_level.items():
            box = (cn > lo - bound[:, None]) & (cn < hi + bound[:, None])
            by = np.flatnonzero((lv != j) & box.all(axis=1))
            if len(by):
                dj = tree.query(cn[by], distance_upper_bound=top)[0]
                other[by] = np.minimum(other[by], dj)
        sure = other - r > d[near] + r + _SLACK_M
        out[near[sure]] = lv[sure]
        return out


#: Level class (1..5 for L1..L5, else 0) of each VerSe label.
_LEVEL_OF_VERSE = np.array([LUMBAR.index(VERSE_LEVELS[lab]) + 1
                            if VERSE_LEVELS.get(lab) in LUMBAR else 0
                            for lab in range(max(VERSE_LEVELS) + 1)], dtype=np.int64)
