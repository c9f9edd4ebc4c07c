"""A closed display mesh of a completed vertebra point cloud (world metres in and out).

:func:`mesh_cloud` turns an (N, 3) cloud sampled over one bone's surface (e.g. the
2048-4096 points of the shape-completion network, with about 0.5-1.5 mm of noise)
into a closed, smooth triangle mesh for drawing. The method is a morphological closing
of the cloud by a ball (the solid that a ball rolled over the cloud from outside never
enters, as in ball pivoting and alpha shapes), evaluated as a distance field on a
voxel grid and meshed by marching cubes:

1. *Denoise*: each point is projected onto the least-squares plane of its
   ``denoise_k`` nearest neighbours (a first-order moving-least-squares step). This
   removes most of the noise across the surface, which would otherwise push the
   surface outwards (the ball rests on the outermost points).
2. *Exterior*: on a ``voxel_m`` grid, the voxels farther than ``alpha_m`` from every
   point are centres of empty balls of radius ``alpha_m``; those connected to the grid
   border are the exterior ball centres ``C``. A ball cannot pass a gap between points
   narrower than about ``2 alpha_m``, so the inside of the cloud is never reached and
   no normals are needed.
3. *Surface*: the solid is ``{x: dist(x, C) > alpha_m}``, with ``dist`` scipy's exact
   Euclidean distance transform, low-passed by a Gaussian of ``field_smooth_m``; its
   ``alpha_m`` iso-surface (``skimage.measure.marching_cubes``) is closed by
   construction. Solid pieces under ``min_part`` of the largest (stray points) are
   dropped.
4. *Smoothing*: ``smooth_iterations`` passes of Taubin's lambda/mu filter
   (``trimesh.smoothing.filter_taubin``, lambda 0.5, mu -0.53), which smooths without
   shrinking.

Why this method. Ball pivoting, Poisson and alpha-shape meshing live in Open3D (a
400 MB wheel) or PyMeshLab (106 MB); this one needs only scipy, scikit-image and
trimesh. It needs no normals: a normal-based implicit surface (IMLS) of the same
clouds tried here grew knobs and bubbles at 1.5 mm noise where noisy normals flip.
The ball must be large: the hollow of a vertebral body joins the hollows of the
pedicles and the arch, and one gap anywhere in that shell that a small ball passes
lets the outside in and leaves a sponge of slivers. A 2-4.5 mm ball did so in at least
one setting of 2048 or 4096 points with 1-2 mm noise (5-20 trials each); a 5 mm ball in
none of 20 trials per setting. A ball of 5 mm keeps the 4-8 mm processes apart (gaps wider
than 10 mm stay open) and rounds concave corners to 5 mm, which partly bridges the
notch under the pedicle.

Measured (``sample_spine(0)`` L1-L5, clouds of evenly spread true-surface samples plus
1 mm Gaussian noise, default parameters, one pinned CPU core of a shared 2-core
machine): 4096 points: 0.22-0.24 s per vertebra (median of the 5 levels, 2 runs);
median distance of the mesh vertices to the true surface 0.38-0.46 mm (95th
percentile 1.3-1.4 mm); 96.6-98.6 % of the true surface within 2 mm of the mesh; volume
+1 to +7 %; one watertight component. 2048 points: 0.17 s, 0.40-0.50 mm, 92-97 %,
volume -4 to -8 %. At 1.5 mm noise and 4096 points the mesh grows (volume +8 to +18 %).
Deterministic: the same points and parameters give the same mesh.
"""

from __future__ import annotations

import numpy as np
import trimesh
from scipy import ndimage
from scipy.spatial import cKDTree
from skimage.measure import marching_cubes

#: Grid spacing (m) of the distance field.
VOXEL_M = 1.25e-3
#: The default ball radius (m): ALPHA_PER_SPACING times the cloud's point spacing (the
#: median distance to the SPACING_NEIGHBOUR-th nearest neighbour, after denoising), and
#: at least ALPHA_MIN_M.
ALPHA_MIN_M = 5.0e-3
ALPHA_PER_SPACING = 1.5
SPACING_NEIGHBOUR = 6
#: Neighbours of the plane fit of the denoising step.
DENOISE_K = 12
#: Standard deviation (m) of the Gaussian low pass of the distance field.
FIELD_SMOOTH_M = 1.25e-3
#: Taubin smoothing passes.
SMOOTH_ITERATIONS = 20
#: Solid pieces with fewer voxels than this fraction of the largest piece are dropped.
MIN_PART = 0.05
#: Fewest points accepted.
MIN_POINTS = 50
#: Most grid voxels (about 0.5 GB of field); a cloud that needs more is refused.
MAX_VOXELS = 64_000_000


def _is_int(x) -> bool:
    return isinstance(x, (int, np.integer)) and not isinstance(x, bool)


def _check(points_m, voxel_m, alpha_m, denoise_k, field_smooth_m, smooth_iterations,
           min_part) -> np.ndarray:
    p = np.asarray(points_m)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points_m must be an (N, 3) array, got shape {p.shape}")
    if p.dtype == bool or not (np.issubdtype(p.dtype, np.integer)
                               or np.issubdtype(p.dtype, np.floating)):
        raise ValueError(f"points_m must hold real numbers, got dtype {p.dtype}")
    p = p.astype(np.float64)
    if len(p) < MIN_POINTS:
        raise ValueError(f"points_m needs at least {MIN_POINTS} points, got {len(p)}")
    bad = ~np.isfinite(p).all(axis=1)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(f"points_m must be finite: {int(bad.sum())} rows are not, "
                         f"e.g. row {i} = {p[i].tolist()}")
    if not (np.isfinite(voxel_m) and voxel_m > 0):
        raise ValueError(f"voxel_m must be a positive number of metres, got {voxel_m}")
    if alpha_m is not None and not (np.isfinite(alpha_m) and alpha_m >= 2 * voxel_m):
        raise ValueError(f"alpha_m must be None or at least 2 * voxel_m = {2 * voxel_m} m, "
                         f"got {alpha_m}")
    if not (_is_int(denoise_k) and (denoise_k == 0 or 3 <= denoise_k <= len(p))):
        raise ValueError(f"denoise_k must be 0 or an integer in [3, {len(p)}], "
                         f"got {denoise_k!r}")
    if not (np.isfinite(field_smooth_m) and field_smooth_m >= 0):
        raise ValueError(f"field_smooth_m must be >= 0 metres, got {field_smooth_m}")
    if not (_is_int(smooth_iterations) and smooth_iterations >= 0):
        raise ValueError(f"smooth_iterations must be a non-negative integer, "
                         f"got {smooth_iterations!r}")
    if not (np.isfinite(min_part) and 0 <= min_part <= 1):
        raise ValueError(f"min_part must be in [0, 1], got {min_part}")
    return p


def _denoise(points: np.ndarray, k: int) -> np.ndarray:
    """Points projected onto the least-squares plane of their ``k`` nearest neighbours
    (themselves included)."""
    _, nb = cKDTree(points).query(points, k=k)
    nbr = points[nb]
    centre = nbr.mean(axis=1)
    x = nbr - centre[:, None]
    _, vecs = np.linalg.eigh(np.einsum("nki,nkj->nij", x, x))
    normal = vecs[:, :, 0]  # the eigenvector of the smallest eigenvalue
    return points - np.sum((points - centre) * normal, axis=1)[:, None] * normal


def _spacing(points: np.ndarray) -> float:
    """Median distance to the SPACING_NEIGHBOUR-th nearest other point."""
    d, _ = cKDTree(points).query(points, k=SPACING_NEIGHBOUR + 1)
    return float(np.median(d[:, -1]))


def _near_points(u: np.ndarray, shape: tuple, radius: float) -> np.ndarray:
    """Boolean grid: the voxels whose centres lie within ``radius`` of a point.

    ``u`` (N, 3) points in voxel units (voxel ``i`` centred at ``i``), ``radius`` in
    voxels; exact distances from each point to the voxel centres about it.
    """
    r = int(np.ceil(radius)) + 1
    ax = np.arange(-r, r + 1)
    off = np.stack(np.meshgrid(ax, ax, ax, indexing="ij"), axis=-1).reshape(-1, 3)
    off = off[np.linalg.norm(off, axis=1) <= radius + 0.87]  # 0.87 > half a diagonal
    base = np.rint(u).astype(np.int64)
    frac = (u - base).astype(np.float32)
    offf = off.astype(np.float32)
    strides = np.array([shape[1] * shape[2], shape[2], 1], dtype=np.int64)
    flat_off = off @ strides
    flat_base = base @ strides
    near = np.zeros(int(np.prod(shape)), dtype=bool)
    r2 = np.float32(radius * radius)
    for s in range(0, len(u), 2048):
        f = frac[s:s + 2048]
        dd = (offf[None, :, 0] - f[:, 0:1]) ** 2
        dd += (offf[None, :, 1] - f[:, 1:2]) ** 2
        dd += (offf[None, :, 2] - f[:, 2:3]) ** 2
        near[(flat_base[s:s + 2048, None] + flat_off[None, :])[dd <= r2]] = True
    return near.reshape(shape)


def mesh_cloud(points_m: np.ndarray, voxel_m: float = VOXEL_M, alpha_m: float | None = None,
               denoise_k: int = DENOISE_K, field_smooth_m: float = FIELD_SMOOTH_M,
               smooth_iterations: int = SMOOTH_ITERATIONS,
               min_part: float = MIN_PART) -> trimesh.Trimesh:
    """A closed, smoothed surface mesh of a point cloud sampled over a solid's surface.

    The closing of the cloud by a ball of radius ``alpha_m``, meshed by marching cubes
    on a distance field (the method and its measured accuracy: the module docstring).

    Args:
        points_m: (N, 3) points in world metres, N >= 50, roughly evenly spread over
            the surface, in any order (e.g. one completed vertebra).
        voxel_m: grid spacing (m) of the distance field: the mesh's resolution (its
            edges are about this long); the run time grows as its inverse cube.
        alpha_m: radius (m) of the ball rolled over the cloud from outside. It must
            exceed the largest hole in the sampling (or the outside leaks into the
            solid); gaps between parts wider than about ``2 alpha_m`` stay open, and
            concave corners are rounded to this radius. ``None``: 1.5 times the
            point spacing (median distance to the 6th nearest neighbour after
            denoising), at least 5 mm.
        denoise_k: neighbours of the plane each point is first projected onto (0: no
            denoising); larger removes more noise and rounds more of the sharp edges.
        field_smooth_m: standard deviation (m) of the Gaussian low pass of the distance
            field before meshing (0: none); it removes the bumps of the residual noise.
        smooth_iterations: Taubin smoothing passes of the mesh (0: none).
        min_part: solid pieces with fewer voxels than this fraction of the largest one
            are dropped (0: keep all).

    Returns:
        A watertight ``trimesh.Trimesh`` in the same world frame and unit (metres),
        faces wound outwards (positive volume).

    Raises:
        ValueError: ``points_m`` is not a real (N, 3) array, has fewer than 50 rows or
            non-finite values, a parameter is out of range, or the cloud's extent
            needs a grid of more than ``MAX_VOXELS`` voxels.
    """
    p = _check(points_m, voxel_m, alpha_m, denoise_k, field_smooth_m, smooth_iterations,
               min_part)
    if denoise_k:
        p = _denoise(p, int(denoise_k))
    if alpha_m is None:
        alpha_m = max(ALPHA_MIN_M, ALPHA_PER_SPACING * _spacing(p), 2 * voxel_m)
    h = float(voxel_m)
    a = float(alpha_m) / h  # ball radius in voxels
    sigma = float(field_smooth_m) / h
    pad = a + 3.0 * sigma + 3.0  # the grid's border layer is exterior and connected
    lo = p.min(axis=0) - pad * h
    shape = tuple(int(n) for n in np.ceil((p.max(axis=0) - lo) / h + pad) + 1)
    if int(np.prod(shape)) > MAX_VOXELS:
        raise ValueError(f"points_m spans {np.ptp(p, axis=0).tolist()} m: its grid of "
                         f"voxel_m = {h} m, {shape}, exceeds {MAX_VOXELS} voxels")
    near = _near_points((p - lo) / h, shape, a)
    free, _ = ndimage.label(~near)
    exterior = free == free[0, 0, 0]
    field = ndimage.distance_transform_edt(~exterior).astype(np.float32)
    level = a
    if sigma > 0:
        field = ndimage.gaussian_filter(field, sigma, truncate=3.0)
    else:
        # the exact transform takes only square roots of integers: keep the level off
        # them, or mesh vertices land on voxel centres (duplicates, non-manifold edges)
        while abs(np.sqrt(np.rint(level * level)) - level) < 1e-3:
            level += 2e-3
    if min_part > 0:
        parts, n = ndimage.label(field > level)
        if n > 1:
            size = np.bincount(parts.ravel())
            size[0] = 0
            small = np.flatnonzero((size > 0) & (size < min_part * size.max()))
            field[np.isin(parts, small)] = 0.0
    verts, faces, _, _ = marching_cubes(field, level=level)
    mesh = trimesh.Trimesh(verts * h + lo, faces[:, ::-1], process=False)
    if smooth_iterations:
        trimesh.smoothing.filter_taubin(mesh, lamb=0.5, nu=0.53,
                                        iterations=int(smooth_iterations))
    return mesh
