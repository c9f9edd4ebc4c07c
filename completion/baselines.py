"""Two simple baselines the network must beat.

* :func:`partial_as_prediction`: the observed partial itself.
* :class:`MeanShapeTemplate`: a per-level mean surface of training vertebrae, placed on
  the partial and fitted by rigid ICP (partial -> template, so only the observed side
  pulls).

All clouds are (N, 3) world metres.
"""

from __future__ import annotations

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from completion.partial import fps


def partial_as_prediction(partial_m: np.ndarray) -> np.ndarray:
    """The partial cloud used as the completion (copy, (N, 3) metres)."""
    pts = np.asarray(partial_m, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
        raise ValueError(f"partial_m must be a non-empty (N, 3) array, got {pts.shape}")
    return pts.copy()


def _icp(source: np.ndarray, target: np.ndarray, iterations: int = 30,
         keep: float = 1.0) -> np.ndarray:
    """4x4 rigid transform taking ``source`` onto ``target`` (point-to-point ICP).

    With ``keep < 1`` it is trimmed ICP: each iteration fits only the ``keep`` share of
    source points closest to the target, so points of other bones (the neighbour
    context of a crop) do not drag the fit.
    """
    tree = cKDTree(target)
    T = np.eye(4)
    src = np.asarray(source, dtype=np.float64)
    n_keep = max(3, int(keep * len(src)))
    prev = np.inf
    for _ in range(iterations):
        moved = trimesh.transform_points(src, T)
        d, nn = tree.query(moved)
        sel = np.argsort(d)[:n_keep]
        step, _, _ = trimesh.registration.procrustes(moved[sel], target[nn[sel]],
                                                     reflection=False, scale=False)
        T = step @ T
        err = float(np.mean(d[sel]))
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
            ref = fps(ref, min(n_points, len(ref))) - ref.mean(0)
            acc = ref.copy()
            for c in items[1:]:
                c = np.asarray(c, dtype=np.float64) - np.mean(c, axis=0)
                T = _icp(c, ref, icp_iterations)
                aligned = trimesh.transform_points(c, T)
                _, nn = cKDTree(aligned).query(ref)
                acc += aligned[nn]
            out[level] = acc / len(items)
        return cls(out)

    def fit_to(self, partial_m: np.ndarray, level: str, iterations: int = 40,
               cell_m: float = 0.003) -> np.ndarray:
        """(n, 3) world metres: the level's template fitted to ``partial_m`` by ICP.

        The partial is matched to the template's view from the back (the highest point
        of each ``cell_m`` x-y cell, what a probe on the skin sees first), starting with
        both centroids together; the transform then moves the whole template.
        """
        if level not in self.templates:
            raise ValueError(f"no template for level {level!r}; have {sorted(self.templates)}")
        partial = partial_as_prediction(partial_m)
        tpl = self.templates[level]
        cells = np.floor(tpl[:, :2] / cell_m).astype(np.int64)
        order = np.lexsort((-tpl[:, 2], cells[:, 1], cells[:, 0]))
        _, first = np.unique(cells[order], axis=0, return_index=True)
        seen = tpl[order[first]]
        shift = partial.mean(0) - seen.mean(0)
        T = _icp(partial, seen + shift, iterations, keep=0.7)  # partial -> visible template
        return trimesh.transform_points(tpl + shift, np.linalg.inv(T))
