"""Surface points from a compounded bone volume: marching cubes, then farthest points.

The paper converts the compounded label map to a mesh with marching cubes and samples
its vertices by farthest point sampling; the result is a world-frame point cloud.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from envs.core.geometry import farthest_points
from perception.compounding import Compounder, Volume


def _surface_edges(binary: np.ndarray, facing_step: np.ndarray | None
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Edges from inside voxels to outside neighbours: the marching-cubes vertices.

    Each edge comes once, from its inside end: (E, 3) int index of the inside voxel
    and (E, 3) int unit step to the outside one (the array's outside counts as
    outside), grouped by step (+x, +y, +z, -x, -y, -z), each group in the voxels' C
    order. With ``facing_step`` (a neighbour offset, components in -1..1), only inside
    voxels whose neighbour that way is outside count: the face of a segmented band that
    looks towards the probe; the face behind it lies at the mask's arbitrary thickness
    inside the bone.
    """
    binary = np.ascontiguousarray(binary, dtype=np.bool_)
    step = np.zeros(3, np.int64) if facing_step is None else np.asarray(facing_step, np.int64)
    return _edges(binary, np.flatnonzero(binary), step, facing_step is not None)


@njit(cache=True, nogil=True)
def _outside(binary, i, j, k):
    """Voxel (i, j, k) is outside: beyond the array, or False in it."""
    nx, ny, nz = binary.shape
    return not (0 <= i < nx and 0 <= j < ny and 0 <= k < nz and binary[i, j, k])


@njit(cache=True, nogil=True)
def _edges(binary, inside, facing, use_facing):
    """:func:`_surface_edges` from the flat indices of the inside voxels, in C order."""
    ny, nz = binary.shape[1], binary.shape[2]
    cells = np.empty((len(inside), 3), np.int64)
    n = 0
    for f in inside:
        i, j, k = f // (ny * nz), (f // nz) % ny, f % nz
        if not use_facing or _outside(binary, i + facing[0], j + facing[1], k + facing[2]):
            cells[n, 0], cells[n, 1], cells[n, 2] = i, j, k
            n += 1
    dirs = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [-1, 0, 0], [0, -1, 0], [0, 0, -1]])
    out = np.zeros((6, n), np.bool_)
    e = 0
    for d in range(6):
        for c in range(n):
            if _outside(binary, cells[c, 0] + dirs[d, 0], cells[c, 1] + dirs[d, 1],
                        cells[c, 2] + dirs[d, 2]):
                out[d, c] = True
                e += 1
    ijk, steps = np.empty((e, 3), np.int64), np.empty((e, 3), np.int64)
    e = 0
    for d in range(6):
        for c in range(n):
            if out[d, c]:
                for a in range(3):
                    ijk[e, a], steps[e, a] = cells[c, a], dirs[d, a]
                e += 1
    return ijk, steps


def _inside(values: np.ndarray, level: float) -> np.ndarray:
    """``values >= level`` (bool, same shape). Integer values compare with the integer
    ``ceil(level)`` in their own dtype: the same mask without a float64 copy."""
    if not np.issubdtype(values.dtype, np.integer):
        return values >= level
    info, thr = np.iinfo(values.dtype), math.ceil(level)
    if thr > info.max:
        return np.zeros(values.shape, dtype=bool)
    if thr <= info.min:
        return np.ones(values.shape, dtype=bool)
    return values >= values.dtype.type(thr)


def _edge_midpoints(ijk: np.ndarray, steps: np.ndarray) -> np.ndarray:
    return ijk + 0.5 * steps


def marching_cubes_vertices(binary: np.ndarray) -> np.ndarray:
    """Vertices (V, 3) in voxel index units of marching cubes on a binary volume.

    For a 0/1 volume at level 0.5, marching cubes puts one vertex at the midpoint of
    every voxel edge joining an inside and an outside voxel; so the edge vertices of
    ``skimage.measure.marching_cubes`` (zero-padded, level 0.5) are exactly those
    midpoints (the tests check this against scikit-image, whose Lewiner variant only
    adds a cube-centre vertex in a few ambiguous configurations). Finding the crossing
    edges directly skips the triangulation, which the point sample does not use, at a
    fraction of the cost.

    Args:
        binary: (nx, ny, nz) bool, True inside; the outside of the array counts as
            outside, as if zero-padded.

    Returns:
        (V, 3) float64 vertex coordinates in the index frame of ``binary``.
    """
    binary = np.asarray(binary, dtype=bool)
    if binary.ndim != 3:
        raise ValueError(f"binary must be a 3-D volume, got shape {binary.shape}")
    return _edge_midpoints(*_surface_edges(binary, None))


def _thin(idx: np.ndarray, cell: int) -> np.ndarray:
    """Indices of one row of ``idx`` (E, 3) int per ``cell``-voxel cube, in input order."""
    q = idx // cell
    q -= q.min(axis=0)
    shape = q.max(axis=0) + 1
    flat = np.ravel_multi_index(q.T, shape)
    # A scatter into a dense cell array is O(E), unlike a sort-based unique.
    owner = np.full(int(np.prod(shape)), -1, dtype=np.int64)
    owner[flat] = np.arange(len(idx))
    return np.sort(owner[owner >= 0])


def extract_surface_points(volume: Volume | Compounder, n: int = 4096, level: float = 0.5,
                           dedup_m: float = 2e-3,
                           facing: tuple[float, float, float] | None = (0.0, 0.0, 1.0)
                           ) -> np.ndarray:
    """World-frame surface points of a compounded volume.

    Args:
        volume: a :class:`~perception.compounding.Volume` or a
            :class:`~perception.compounding.Compounder` (its current volume is used).
        n: number of points (>= 1); fewer come back when the surface has fewer vertices.
        level: voxels with value >= ``level`` are inside (0.5 for 0/1 masks; e.g. 128
            for compounded uint8 intensities).
        dedup_m: largest cell (metres) for thinning the marching-cubes vertices
            before FPS (FPS of the thinned set is the same sample to within a cell, at
            a fraction of the cost); the cell shrinks so that about 4 n vertices stay,
            and cells under two voxels disable it. Default 2 mm, half the spacing of
            4096 points over a lumbar sweep (about 4 mm).
        facing: world direction towards the probe (default +z, posterior: the back
            is scanned from above). Only the vertices on the side of the bone masks
            that faces it are kept: the bone surface the beam reached. The far side of
            a segmented band is the mask's thickness inside the bone, not a surface.
            None keeps every marching-cubes vertex (both sides), as the plain
            label-map meshing does.

    Returns:
        (m, 3) float64 world metres, m = min(n, number of surface vertices); an empty
        volume gives a (0, 3) array.
    """
    if isinstance(volume, Compounder):
        volume = volume.volume()
    if not isinstance(volume, Volume):
        raise ValueError(f"volume must be a Volume or Compounder, got {type(volume).__name__}")
    if not np.isfinite(level):
        raise ValueError(f"level must be finite, got {level}")
    if not np.isfinite(dedup_m) or dedup_m < 0:
        raise ValueError(f"dedup_m must be >= 0, got {dedup_m}")
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    if facing is not None:
        facing_vec = np.asarray(facing, dtype=np.float64).reshape(-1)
        if facing_vec.shape != (3,) or not np.all(np.isfinite(facing_vec)) \
                or not np.any(facing_vec):
            raise ValueError(f"facing must be a non-zero 3-vector or None, got {facing}")
    if volume.values.size == 0:
        return np.zeros((0, 3))
    binary = _inside(volume.values, level)
    if not binary.any():
        return np.zeros((0, 3))
    step = None
    if facing is not None:
        step = np.rint(facing_vec / np.abs(facing_vec).max()).astype(np.int64)
    ijk, steps = _surface_edges(binary, step)
    if len(ijk) == 0:
        return np.zeros((0, 3))
    # Thin only as far as leaves about 4 n vertices (a surface's vertex count falls with
    # the square of the cell), so small surfaces still give n well-spread points.
    cell = min(int(round(dedup_m / volume.spacing_m)), int(np.sqrt(len(ijk) / (4 * n))))
    if cell >= 2:
        keep = _thin(ijk, cell)
        ijk, steps = ijk[keep], steps[keep]
    pts = volume.index_to_world(_edge_midpoints(ijk, steps))
    return pts[farthest_points(pts, n)]
