"""Geometry shared by every layer: rigid and similarity fits, rotations.

All points are (N, 3) arrays in one frame (world metres unless a caller says otherwise);
transforms are (4, 4) homogeneous matrices ``T_a_b`` taking b coordinates to a.
"""

from __future__ import annotations

import fpsample
import numpy as np
import trimesh
from numba import njit
from scipy.spatial import cKDTree


def similarity_icp(source: np.ndarray, target: np.ndarray, iters: int = 40,
                   trim: float = 0.9, init: str = "centroid", scale: bool = True) -> np.ndarray:
    """(4, 4) scaled rigid transform taking the ``source`` cloud onto ``target``.

    Both (N, 3) world metres, already roughly in place (vertebrae of any spine share
    the world frame's orientation); starts from the centroid offset
    (``init="centroid"``) or from no motion (``"identity"``). Each iteration
    matches every source point to its nearest target point, drops the worst
    ``1 - trim`` of the pairs (a partly wrong shape should not drag the fit) and
    solves the Umeyama least-squares similarity (``scale=False``: rigid).
    """
    src = np.asarray(source, dtype=np.float64)
    dst = np.asarray(target, dtype=np.float64)
    for name, a in (("source", src), ("target", dst)):
        if a.ndim != 2 or a.shape[1] != 3 or len(a) < 4 or not np.isfinite(a).all():
            raise ValueError(f"{name} must be finite (N >= 4, 3) points, got {a.shape}")
    if not 0.1 <= trim <= 1.0:
        raise ValueError(f"trim must be in [0.1, 1], got {trim}")
    if init not in ("centroid", "identity"):
        raise ValueError(f"init must be 'centroid' or 'identity', got {init!r}")
    tree = cKDTree(dst)
    T = np.eye(4)
    if init == "centroid":
        T[:3, 3] = dst.mean(0) - src.mean(0)
    for _ in range(int(iters)):
        moved = apply_transform(T, src)
        dist, idx = tree.query(moved)
        keep = dist <= np.quantile(dist, trim)
        T_new = umeyama(src[keep], dst[idx[keep]], scale)
        if np.abs(T_new - T).max() < 1e-7:
            T = T_new
            break
        T = T_new
    return T


def apply_transform(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """A (4, 4) transform applied to (3,) or (N, 3) points."""
    return points @ T[:3, :3].T + T[:3, 3]


def umeyama(a: np.ndarray, b: np.ndarray, scale: bool = True) -> np.ndarray:
    """Least-squares similarity (scale, rotation, translation) with b ~ s R a + t;
    s = 1 when not ``scale``."""
    ma, mb = a.mean(0), b.mean(0)
    A, B = a - ma, b - mb
    R, S, D = kabsch_rotation(B.T @ A / len(a))
    s = float(np.trace(np.diag(S) @ D) / (A**2).sum(1).mean()) if scale else 1.0
    T = np.eye(4)
    T[:3, :3] = s * R
    T[:3, 3] = mb - s * R @ ma
    return T


@njit(cache=True, nogil=True)
def kabsch_rotation(H: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(R, S, D)`` of the cross-covariance ``H = B^T A / n`` (3, 3) of two centred
    clouds: the proper rotation ``R = U D Vt`` that best takes A onto B (Kabsch), the
    singular values ``S`` of ``H`` and the reflection fix ``D`` (for :func:`umeyama`'s
    scale). Compiled, so that compiled fits (the template ICP) share it."""
    U, S, Vt = np.linalg.svd(H)
    D = np.eye(3)
    D[2, 2] = np.sign(np.linalg.det(U @ Vt))
    return U @ D @ Vt, S, D


def rotvec_to_matrix(w: np.ndarray) -> np.ndarray:
    """(N, 3) rotation vectors -> (N, 3, 3) matrices (Rodrigues)."""
    theta = np.linalg.norm(w, axis=1)[:, None, None]
    k = np.zeros((w.shape[0], 3, 3))
    k[:, 0, 1], k[:, 0, 2], k[:, 1, 2] = -w[:, 2], w[:, 1], -w[:, 0]
    k = k - k.transpose(0, 2, 1)
    safe = np.where(theta > 1e-12, theta, 1.0)
    a = np.where(theta > 1e-12, np.sin(theta) / safe, 1.0)
    b = np.where(theta > 1e-12, (1 - np.cos(theta)) / safe**2, 0.5)
    return np.eye(3) + a * k + b * (k @ k)


def farthest_points(points: np.ndarray, n: int, start: int = 0) -> np.ndarray:
    """Indices (n,) of a farthest point sample of ``points`` (P, 3); all of them if P <= n.

    The one farthest point sampler of the project: fpsample's bucket/kd-line variant,
    near-exact FPS at a fraction of the O(P n) cost (its tree height 5, or less for
    fewer than 64 points), on float32 coordinates.

    Args:
        points: (P, 3) float coordinates (any unit).
        n: number of points wanted (>= 1).
        start: index of the first sampled point, for reproducibility.
    """
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (P, 3), got shape {points.shape}")
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    if points.shape[0] <= n:
        return np.arange(points.shape[0])
    h = int(min(5, max(1, np.log2(points.shape[0]) - 1)))
    idx = fpsample.bucket_fps_kdline_sampling(points.astype(np.float32), n, h=h,
                                              start_idx=int(start) % len(points))
    return np.asarray(idx, dtype=np.int64)


def sample_complete(mesh: trimesh.Trimesh, n: int = 4096, seed: int = 0,
                    oversample: int = 4) -> np.ndarray:
    """(n, 3) evenly spread surface samples: dense uniform samples thinned by FPS.

    FPS of a dense uniform sample gives a blue-noise (Poisson-disk-like) spacing.
    """
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ValueError("mesh must be a non-empty trimesh.Trimesh")
    if n < 1 or oversample < 1:
        raise ValueError(f"n and oversample must be >= 1, got {n}, {oversample}")
    dense, _ = trimesh.sample.sample_surface(mesh, n * oversample, seed=seed)
    return dense[farthest_points(dense, n)]
