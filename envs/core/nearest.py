"""Exact nearest neighbours of a fixed cloud: a k-d tree compiled with numba.

The env scores and calibrates every completion with nearest-neighbour distances between
clouds of a few thousand points (completion -> partial, completion -> truth, truth ->
completion), most of them far from the other cloud (the unseen side of a vertebra),
with a tree built for one query batch. ``scipy.spatial.cKDTree`` spends about 1 us of
call and heap overhead per far query there; this tree (bounding boxes per node, no
heap, built in one pass) answers the same queries in about a third of the time.

The answers are exact, and the distances are those of ``cKDTree(points).query(x)``
bit for bit: each is the square root of the smallest ``(dx*dx + dy*dy) + dz*dz`` over
the cloud, the expression and order of cKDTree's own. Among equidistant points the
index may differ. Any unit; 3-D only.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

#: Points per leaf (the far queries of the env's clouds run fastest at 16-32).
LEAF_SIZE = 32


class NearestTree:
    """Exact nearest neighbour of each query point in ``points`` (see the module doc).

    Args:
        points: (P, 3) finite coordinates, P >= 1.
        leaf_size: most points per leaf (>= 1).
    """

    def __init__(self, points: np.ndarray, leaf_size: int = LEAF_SIZE) -> None:
        pts = np.asarray(points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
            raise ValueError(f"points must be a non-empty (P, 3) array, got shape {pts.shape}")
        if not np.isfinite(pts).all():
            raise ValueError("points contain NaN or infinite values")
        if int(leaf_size) < 1:
            raise ValueError(f"leaf_size must be >= 1, got {leaf_size}")
        self.n = len(pts)
        (self._order, self._lo, self._hi, self._start, self._stop,
         self._left) = _build(np.ascontiguousarray(pts), int(leaf_size))
        self._points = np.ascontiguousarray(pts[self._order])  # leaf by leaf

    def query(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(distances (Q,), indices (Q,) into ``points``) of the nearest point to each of
        ``x`` (Q, 3) finite, in the points' unit: ``cKDTree.query(x)`` for k = 1."""
        q = np.ascontiguousarray(x, dtype=np.float64)
        if q.ndim != 2 or q.shape[1] != 3:
            raise ValueError(f"queries must be a (Q, 3) array, got shape {q.shape}")
        if not np.isfinite(q).all():
            raise ValueError("queries contain NaN or infinite values")
        dist, idx = np.empty(len(q)), np.empty(len(q), dtype=np.int64)
        _query(self._points, self._lo, self._hi, self._start, self._stop, self._left, q,
               dist, idx)
        return dist, self._order[idx]


@njit(cache=True, nogil=True)
def _build(pts, leaf):
    """Median splits on the widest axis of each node until ``leaf`` points or fewer.

    Returns (order, lo, hi, start, stop, left): the point order, leaf by leaf, and per
    node its bounding box, its points ``order[start:stop]`` and its first child
    (``left + 1`` the second; -1 for a leaf)."""
    n = pts.shape[0]
    cap = 4 * (n // leaf + 1) + 1
    order = np.arange(n)
    lo, hi = np.empty((cap, 3)), np.empty((cap, 3))
    start, stop = np.zeros(cap, np.int64), np.zeros(cap, np.int64)
    left = np.full(cap, -1, np.int64)
    todo = np.empty(cap, np.int64)
    stop[0], todo[0], n_todo, n_nodes = n, 0, 1, 1
    while n_todo:
        n_todo -= 1
        node = todo[n_todo]
        a, b = start[node], stop[node]
        for k in range(3):
            mn, mx = np.inf, -np.inf
            for i in range(a, b):
                v = pts[order[i], k]
                mn, mx = min(mn, v), max(mx, v)
            lo[node, k], hi[node, k] = mn, mx
        if b - a <= leaf:
            continue
        dim = 0
        for k in (1, 2):
            if hi[node, k] - lo[node, k] > hi[node, dim] - lo[node, dim]:
                dim = k
        mid = (a + b) // 2
        part = np.argpartition(pts[order[a:b], dim], mid - a)
        order[a:b] = order[a:b][part]
        first = n_nodes
        n_nodes += 2
        start[first], stop[first], start[first + 1], stop[first + 1] = a, mid, mid, b
        left[node] = first
        todo[n_todo], todo[n_todo + 1] = first, first + 1
        n_todo += 2
    return (order, lo[:n_nodes].copy(), hi[:n_nodes].copy(), start[:n_nodes].copy(),
            stop[:n_nodes].copy(), left[:n_nodes].copy())


@njit(cache=True, nogil=True, inline="always")
def _box_sq(q0, q1, q2, lo, hi, node):
    """Squared distance from (q0, q1, q2) to the bounding box of ``node``."""
    d0 = max(lo[node, 0] - q0, 0.0, q0 - hi[node, 0])
    d1 = max(lo[node, 1] - q1, 0.0, q1 - hi[node, 1])
    d2 = max(lo[node, 2] - q2, 0.0, q2 - hi[node, 2])
    return d0 * d0 + d1 * d1 + d2 * d2


@njit(cache=True, nogil=True)
def _query(pts, lo, hi, start, stop, left, q, dist, idx):
    """Depth-first search per query, nearer child first, skipping boxes farther than
    the best point so far (a box's distance is a lower bound of its points')."""
    nodes = np.empty(128, np.int64)
    bound = np.empty(128)
    for n in range(q.shape[0]):
        q0, q1, q2 = q[n, 0], q[n, 1], q[n, 2]
        best, best_i = np.inf, 0
        nodes[0], bound[0], top = 0, 0.0, 1
        while top:
            top -= 1
            if bound[top] > best:
                continue
            node = nodes[top]
            first = left[node]
            if first < 0:
                for i in range(start[node], stop[node]):
                    dx, dy, dz = q0 - pts[i, 0], q1 - pts[i, 1], q2 - pts[i, 2]
                    s = dx * dx + dy * dy + dz * dz
                    if s < best:
                        best, best_i = s, i
                continue
            d_a = _box_sq(q0, q1, q2, lo, hi, first)
            d_b = _box_sq(q0, q1, q2, lo, hi, first + 1)
            near, far, d_near, d_far = first, first + 1, d_a, d_b
            if d_b < d_a:
                near, far, d_near, d_far = first + 1, first, d_b, d_a
            nodes[top], bound[top] = far, d_far  # the nearer child is searched first
            nodes[top + 1], bound[top + 1] = near, d_near
            top += 2
        dist[n], idx[n] = math.sqrt(best), best_i
