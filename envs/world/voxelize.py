"""Watertight triangle mesh -> boolean voxel mask, by ray parity along z.

Each voxel column (x_i, y_j) is a vertical ray; the mesh's crossings with it, sorted
in z, pair into inside intervals. The rays are nudged off the lattice by a tiny
irrational fraction of a voxel so that they never pass exactly through a vertex or
an edge of meshes that were themselves made on the lattice (marching cubes).
"""

from __future__ import annotations

import numpy as np
from numba import njit

_NUDGE = (1.37e-4, 2.71e-4)  # of a voxel; keeps rays off lattice-aligned edges


@njit(cache=True)
def _crossings(tri, nx, ny):
    """(column ids, z) of every ray-triangle crossing; ``tri`` (F, 3, 3) in voxel units."""
    nf = tri.shape[0]
    cap = 4 * nf + 16
    cols = np.empty(cap, dtype=np.int64)
    zs = np.empty(cap, dtype=np.float64)
    n = 0
    for f in range(nf):
        ax, ay, az = tri[f, 0, 0], tri[f, 0, 1], tri[f, 0, 2]
        bx, by, bz = tri[f, 1, 0], tri[f, 1, 1], tri[f, 1, 2]
        cx, cy, cz = tri[f, 2, 0], tri[f, 2, 1], tri[f, 2, 2]
        i0 = max(int(np.ceil(min(ax, bx, cx))), 0)
        i1 = min(int(np.floor(max(ax, bx, cx))), nx - 1)
        j0 = max(int(np.ceil(min(ay, by, cy))), 0)
        j1 = min(int(np.floor(max(ay, by, cy))), ny - 1)
        for i in range(i0, i1 + 1):
            for j in range(j0, j1 + 1):
                d1 = (bx - ax) * (j - ay) - (by - ay) * (i - ax)
                d2 = (cx - bx) * (j - by) - (cy - by) * (i - bx)
                d3 = (ax - cx) * (j - cy) - (ay - cy) * (i - cx)
                if not ((d1 > 0 and d2 > 0 and d3 > 0) or (d1 < 0 and d2 < 0 and d3 < 0)):
                    continue
                area = d1 + d2 + d3
                if n == cap:
                    cap *= 2
                    cols2 = np.empty(cap, dtype=np.int64)
                    zs2 = np.empty(cap, dtype=np.float64)
                    cols2[:n] = cols[:n]
                    zs2[:n] = zs[:n]
                    cols, zs = cols2, zs2
                cols[n] = i * ny + j
                zs[n] = (d2 * az + d3 * bz + d1 * cz) / area
                n += 1
    return cols[:n], zs[:n]


@njit(cache=True)
def _fill(mask, cols, zs, ny, nz):
    """Fill the sorted crossings pairwise; returns the number of odd columns."""
    n = cols.shape[0]
    odd = 0
    s = 0
    while s < n:
        e = s
        while e < n and cols[e] == cols[s]:
            e += 1
        count = e - s
        if count % 2 == 1:
            odd += 1
            count -= 1
        i = cols[s] // ny
        j = cols[s] % ny
        for p in range(s, s + count, 2):
            k0 = max(int(np.ceil(zs[p])), 0)
            k1 = min(int(np.floor(zs[p + 1])), nz - 1)
            for k in range(k0, k1 + 1):
                mask[i, j, k] = True
        s = e
    return odd


def voxelize(vertices: np.ndarray, faces: np.ndarray, origin_m: np.ndarray, spacing_m: float,
             shape: tuple[int, int, int]) -> tuple[np.ndarray, int]:
    """Inside mask of a closed mesh on a lattice.

    Args:
        vertices: (V, 3) world metres. faces: (F, 3) vertex indices.
        origin_m: (3,) world position of voxel (0, 0, 0) (its centre).
        spacing_m: voxel size (metres). shape: (nx, ny, nz).

    Returns:
        ((nx, ny, nz) bool mask of voxel centres inside the mesh, number of columns
        with an odd crossing count, whose last crossing was ignored).
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"vertices must be (V, 3) and faces (F, 3), got {v.shape}, {f.shape}")
    if not (np.isfinite(spacing_m) and spacing_m > 0):
        raise ValueError(f"spacing_m must be positive, got {spacing_m}")
    shape = tuple(int(s) for s in shape)
    nx, ny, nz = shape
    q = (v - np.asarray(origin_m, dtype=np.float64)) / spacing_m
    q[:, 0] -= _NUDGE[0]  # moving the mesh by -nudge == moving the rays by +nudge
    q[:, 1] -= _NUDGE[1]
    cols, zs = _crossings(np.ascontiguousarray(q[f]), nx, ny)
    order = np.lexsort((zs, cols))
    mask = np.zeros(shape, dtype=np.bool_)
    odd = _fill(mask, cols[order], zs[order], ny, nz)
    return mask, int(odd)
