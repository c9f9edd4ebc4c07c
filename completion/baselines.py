"""Two simple baselines the network must beat.

* :func:`partial_as_prediction`: the observed partial itself.
* :class:`MeanShapeTemplate`: a per-level mean surface of training vertebrae, placed on
  the partial and fitted by rigid ICP (partial -> template, so only the observed side
  pulls).

All clouds are (N, 3) world metres.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import trimesh
from numba import njit
from scipy import ndimage
from scipy.spatial import cKDTree

from envs.core.geometry import farthest_points, kabsch_rotation, umeyama


def partial_as_prediction(partial_m: np.ndarray) -> np.ndarray:
    """The partial cloud used as the completion (copy, (N, 3) metres)."""
    pts = np.asarray(partial_m, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
        raise ValueError(f"partial_m must be a non-empty (N, 3) array, got {pts.shape}")
    return pts.copy()


#: Share of the partial's points the template fit's trimmed ICP fits (the nearest ones).
TRIM_KEEP = 0.7


class NearestGrid:
    """Approximate nearest neighbours of a fixed cloud by a voxel lookup table.

    Every voxel of a ``voxel_m`` grid over the cloud's box (grown by ``margin_m``) holds
    the index of the cloud point nearest to it (Euclidean distance transform), so a
    query is one array lookup: about ten times faster than a k-d tree for the few
    hundred points of an ICP iteration, exact to within about one voxel. Queries
    outside the box take the nearest box voxel.
    """

    def __init__(self, points: np.ndarray, voxel_m: float = 1e-3, margin_m: float = 0.02):
        self.points = np.asarray(points, dtype=np.float64)
        self.voxel = float(voxel_m)
        self.lo = self.points.min(0) - margin_m
        shape = np.ceil((self.points.max(0) + margin_m - self.lo) / self.voxel).astype(int) + 1
        ijk = np.floor((self.points - self.lo) / self.voxel).astype(np.int64)
        owner = np.full(tuple(shape), -1, dtype=np.int32)
        owner[tuple(ijk.T)] = np.arange(len(ijk), dtype=np.int32)
        near = ndimage.distance_transform_edt(owner < 0, return_distances=False,
                                              return_indices=True)
        self.table = owner[tuple(near)]
        self.hi = np.asarray(shape) - 1

    def query(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(distances (m), indices) of the (approximately) nearest points to ``x`` (N, 3)."""
        x = np.ascontiguousarray(x, dtype=np.float64)
        dist, nn = np.empty(len(x)), np.empty(len(x), dtype=self.table.dtype)
        _grid_query(x, self.lo, self.voxel, self.hi, self.table, self.points, dist, nn)
        return dist, nn


@njit(cache=True, nogil=True)
def _grid_query(x, lo, voxel, hi, table, points, dist, nn):
    """:meth:`NearestGrid.query` into ``dist`` and ``nn``: each point's voxel (clipped to
    the table), its owner, and the distance to it, by the same float operations as the
    NumPy expression ``norm(x - points[table[clip(floor((x - lo) / voxel))]], axis=1)``
    (bit-identical results, without its dozen temporary arrays per call)."""
    for n in range(x.shape[0]):
        i = min(max(int(math.floor((x[n, 0] - lo[0]) / voxel)), 0), hi[0])
        j = min(max(int(math.floor((x[n, 1] - lo[1]) / voxel)), 0), hi[1])
        k = min(max(int(math.floor((x[n, 2] - lo[2]) / voxel)), 0), hi[2])
        owner = table[i, j, k]
        dx = x[n, 0] - points[owner, 0]
        dy = x[n, 1] - points[owner, 1]
        dz = x[n, 2] - points[owner, 2]
        dist[n] = math.sqrt(dx * dx + dy * dy + dz * dz)
        nn[n] = owner


def _icp(source: np.ndarray, target: np.ndarray, iterations: int = 30,
         keep: float = 1.0, tree: cKDTree | NearestGrid | None = None) -> np.ndarray:
    """4x4 rigid transform taking ``source`` onto ``target`` (point-to-point ICP).

    With ``keep < 1`` it is trimmed ICP: each iteration fits only the ``keep`` share of
    source points closest to the target, so points of other bones (the neighbour
    context of a crop) do not drag the fit. ``tree`` is a k-d tree of ``target`` when
    the caller already has one; a :class:`NearestGrid` of it runs the whole loop
    compiled (:func:`_icp_grid`: the same steps, equal up to float rounding).
    """
    tree = cKDTree(target) if tree is None else tree
    src = np.asarray(source, dtype=np.float64)
    n_keep = max(3, int(keep * len(src)))
    if isinstance(tree, NearestGrid):
        return _icp_grid(np.ascontiguousarray(src), tree.lo, tree.voxel, tree.hi, tree.table,
                         tree.points, int(iterations), min(n_keep, len(src)))
    T = np.eye(4)
    prev = np.inf
    for _ in range(iterations):
        moved = src @ T[:3, :3].T + T[:3, 3]
        d, nn = tree.query(moved)
        sel = np.argpartition(d, n_keep - 1)[:n_keep] if n_keep < len(d) else slice(None)
        T = umeyama(moved[sel], target[nn[sel]], scale=False) @ T
        err = float(np.mean(d[sel]))
        if prev - err < 1e-7:
            break
        prev = err
    return T


@njit(cache=True, nogil=True)
def _icp_grid(src, lo, voxel, hi, table, points, iterations, n_keep):
    """:func:`_icp` onto the target ``points`` of a :class:`NearestGrid` (its ``lo``,
    ``voxel``, ``hi`` and ``table``), compiled: per iteration the moved source, its
    grid neighbours, the ``n_keep`` nearest (ties by index), their Kabsch fit
    (:func:`envs.core.geometry.kabsch_rotation`, as ``umeyama`` without scale) and the
    stop on a mean distance gain under 1e-7 m. About 20 times faster than the NumPy
    loop's few hundred small calls per iteration."""
    n = src.shape[0]
    T = np.eye(4)
    moved = np.empty((n, 3))
    dist = np.empty(n)
    nn = np.empty(n, dtype=table.dtype)
    sel = np.empty(n_keep, dtype=np.int64)
    prev = np.inf
    for _ in range(iterations):
        for i in range(n):
            for a in range(3):
                moved[i, a] = (src[i, 0] * T[a, 0] + src[i, 1] * T[a, 1] + src[i, 2] * T[a, 2]
                               + T[a, 3])
        _grid_query(moved, lo, voxel, hi, table, points, dist, nn)
        if n_keep < n:
            cut = np.partition(dist, n_keep - 1)[n_keep - 1]
            k = 0
            for i in range(n):
                if dist[i] < cut:
                    sel[k] = i
                    k += 1
            for i in range(n):
                if k == n_keep:
                    break
                if dist[i] == cut:
                    sel[k] = i
                    k += 1
        else:
            for i in range(n):
                sel[i] = i
        ma, mb, err = np.zeros(3), np.zeros(3), 0.0
        for k in range(n_keep):
            i = sel[k]
            err += dist[i]
            for a in range(3):
                ma[a] += moved[i, a]
                mb[a] += points[nn[i], a]
        ma /= n_keep
        mb /= n_keep
        err /= n_keep
        H = np.zeros((3, 3))  # (b - mb)^T (a - ma) / n, as umeyama's B.T @ A / n
        for k in range(n_keep):
            i = sel[k]
            for r in range(3):
                br = points[nn[i], r] - mb[r]
                for c in range(3):
                    H[r, c] += br * (moved[i, c] - ma[c])
        H /= n_keep
        R = kabsch_rotation(H)[0]
        step = np.eye(4)
        step[:3, :3] = R
        step[:3, 3] = mb - R @ ma
        T = step @ T
        if prev - err < 1e-7:
            break
        prev = err
    return T


class MeanShapeTemplate:
    """Per-level mean shapes (each (n, 3), centred on its centroid, world orientation)."""

    def __init__(self, templates: dict[str, np.ndarray]):
        if not templates:
            raise ValueError("templates is empty")
        self.templates = {k: np.asarray(v, dtype=np.float64) for k, v in templates.items()}
        self._visible_cache: dict = {}  # (level, cell, grid) -> (visible points, index)

    @classmethod
    def fit(cls, clouds: dict[str, list[np.ndarray]], n_points: int = 4096,
            icp_iterations: int = 20) -> MeanShapeTemplate:
        """Average complete clouds per level after rigid alignment to the first one.

        Correspondences are nearest neighbours of the reference's points on each aligned
        cloud, so the mean keeps the reference's sampling.
        """
        out = {}
        for level, items in clouds.items():
            if not items:
                raise ValueError(f"no cloud for level {level!r}")
            ref = np.asarray(items[0], dtype=np.float64)
            ref = ref[farthest_points(ref, min(n_points, len(ref)))] - ref.mean(0)
            acc = ref.copy()
            for c in items[1:]:
                c = np.asarray(c, dtype=np.float64) - np.mean(c, axis=0)
                T = _icp(c, ref, icp_iterations)
                aligned = trimesh.transform_points(c, T)
                _, nn = cKDTree(aligned).query(ref)
                acc += aligned[nn]
            out[level] = acc / len(items)
        return cls(out)

    def _visible(self, level: str, cell_m: float, grid: bool = False):
        """The template's view from the back (highest point per x-y cell) and a
        nearest-neighbour index of it (a k-d tree, or a :class:`NearestGrid`)."""
        key = (level, cell_m, grid)
        cache = self._visible_cache
        if key not in cache:
            tpl = self.templates[level]
            cells = np.floor(tpl[:, :2] / cell_m).astype(np.int64)
            order = np.lexsort((-tpl[:, 2], cells[:, 1], cells[:, 0]))
            _, first = np.unique(cells[order], axis=0, return_index=True)
            seen = tpl[order[first]]
            cache[key] = (seen, NearestGrid(seen) if grid else cKDTree(seen))
        return cache[key]

    def fit_to(self, partial_m: np.ndarray, level: str, iterations: int = 40,
               cell_m: float = 0.003, max_points: int | None = None,
               grid: bool = False, starts_m: Sequence[float] = (0.0,)) -> np.ndarray:
        """(n, 3) world metres: the level's template fitted to ``partial_m`` by ICP.

        The partial is matched to the template's view from the back (the highest point
        of each ``cell_m`` x-y cell, what a probe on the skin sees first); the transform
        then moves the whole template. Each ICP starts with both centroids together,
        moved along world y (cranial) by one offset of ``starts_m`` (metres), and the fit
        kept is the one whose trimmed mean distance (the share the trimmed ICP fits) is
        least, the earlier start on a tie. A partial's centroid is not its vertebra's: a
        sweep that covers one end of it, or a crop's neighbour context, moves it along
        the spine, and one ICP from there can stop a quarter of a level off (a 5-10x
        larger Chamfer distance; docs/results.md, 2026-12-25, late night).
        The fast path of the network: ``max_points`` fits an evenly strided subset of
        about that many points, ``grid`` finds neighbours by a :class:`NearestGrid`.
        """
        if level not in self.templates:
            raise ValueError(f"no template for level {level!r}; have {sorted(self.templates)}")
        starts = np.asarray(starts_m, dtype=np.float64).reshape(-1)
        if len(starts) == 0 or not np.all(np.isfinite(starts)):
            raise ValueError(f"starts_m must be one or more finite offsets (m), got {starts_m}")
        partial = partial_as_prediction(partial_m)
        if max_points is not None and len(partial) > max_points:
            partial = partial[:: int(np.ceil(len(partial) / max_points))]
        seen, index = self._visible(level, cell_m, grid)
        n_keep = max(3, int(TRIM_KEEP * len(partial)))
        best_err, T = np.inf, None
        for dy in starts:
            shift = partial.mean(0) - seen.mean(0) + np.array([0.0, dy, 0.0])
            # partial -> visible template (shifted), i.e. (partial - shift) -> visible
            moved = partial - shift
            Ts = _icp(moved, seen, iterations, keep=TRIM_KEEP, tree=index)
            if len(starts) > 1:
                d, _ = index.query(moved @ Ts[:3, :3].T + Ts[:3, 3])
                err = float(np.partition(d, n_keep - 1)[:n_keep].mean()) \
                    if n_keep < len(d) else float(d.mean())
                if not err < best_err:
                    continue
                best_err = err
            Ts[:3, 3] -= Ts[:3, :3] @ shift  # x -> R (x - shift) + t
            T = Ts
        Tinv = np.linalg.inv(T)
        return self.templates[level] @ Tinv[:3, :3].T + Tinv[:3, 3]
