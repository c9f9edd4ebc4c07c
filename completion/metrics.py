"""Shape-completion metrics in the paper's units and in millimetres.

The paper's figures (FACTS.md section 2, from the authors' public code) are computed on
clouds normalised per vertebra: centred on the *partial* cloud's centroid and scaled by
``1 / (left-right extent of the partial in mm + 30 mm)``, so one unit is about 100 mm.

* Chamfer distance (printed): ``(mean d1^2 + mean d2^2) * 1e4`` with d1 the nearest
  distances pred -> truth and d2 truth -> pred, in units (about mm^2).
* EMD (printed): the mean matched distance (not squared) of an optimal one-to-one
  matching between equal-size clouds, in units (0.1 ~ 10 mm). Here the matching is
  *exact*: the optimal assignment on the full distance matrix (POT's network simplex,
  checked to be a permutation, else :func:`scipy.optimize.linear_sum_assignment`).
  Clouds larger than ``max_points`` are first subsampled (seeded, without replacement)
  to keep the cubic cost down; the authors use an approximate auction matching instead.
* F1: precision = share of predicted points whose squared distance to the truth is
  below ``1e-4`` units^2 (distance < 0.01, about 1 mm), recall the same truth -> pred,
  F1 their harmonic mean.

The ``*_mm`` versions take world metres and report plain millimetres: the RMS Chamfer
distance ``sqrt((mean d1^2 + mean d2^2) / 2)``, the EMD in mm and F1 at a threshold in mm.
:func:`split_metrics` gives the same figures for the vertebral arch and the body apart.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree
from scipy.spatial.distance import cdist

from envs.core.nearest import NearestTree

#: Squared-distance threshold (units^2) of the paper's F1.
F1_THRESHOLD_SQ = 1e-4
#: Padding (mm) added to the partial's left-right extent in the normalisation.
NORM_PAD_MM = 30.0
#: Default cap on the cloud size of the exact EMD (cubic cost).
EMD_MAX_POINTS = 1024


def _cloud(points: np.ndarray, name: str) -> np.ndarray:
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name} must be an (N, 3) array, got shape {arr.shape}")
    if arr.shape[0] == 0:
        raise ValueError(f"{name} is empty")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or infinite values")
    return arr


@dataclass(frozen=True)
class Normalization:
    """Per-vertebra normalisation: ``units = (world_m - center_m) * scale_per_m``.

    Attributes:
        center_m: (3,) centroid of the partial cloud, world metres.
        scale_per_m: units per metre, ``1000 / (x extent of the partial in mm + 30)``.
    """

    center_m: np.ndarray
    scale_per_m: float

    @classmethod
    def from_partial(cls, partial_m: np.ndarray, pad_mm: float = NORM_PAD_MM) -> Normalization:
        """The paper's normalisation of a partial cloud (N, 3) in world metres.

        The left-right extent is taken along world x (the patient's left-right axis).
        """
        p = _cloud(partial_m, "partial_m")
        if not np.isfinite(pad_mm) or pad_mm < 0:
            raise ValueError(f"pad_mm must be >= 0, got {pad_mm}")
        extent_mm = float(np.ptp(p[:, 0])) * 1000.0
        denom_mm = extent_mm + pad_mm
        if denom_mm <= 0:
            raise ValueError("partial_m has zero left-right extent and pad_mm is 0")
        return cls(center_m=p.mean(axis=0), scale_per_m=1000.0 / denom_mm)

    @property
    def mm_per_unit(self) -> float:
        return 1000.0 / self.scale_per_m

    def apply(self, points_m: np.ndarray) -> np.ndarray:
        """(..., 3) world metres -> normalised units."""
        return (np.asarray(points_m, dtype=np.float64) - self.center_m) * self.scale_per_m

    def invert(self, points_u: np.ndarray) -> np.ndarray:
        """(..., 3) normalised units -> world metres."""
        return np.asarray(points_u, dtype=np.float64) / self.scale_per_m + self.center_m


def normalize(points_m: np.ndarray, partial_m: np.ndarray) -> np.ndarray:
    """``points_m`` (N, 3) world metres in the paper's units defined by ``partial_m``."""
    return Normalization.from_partial(partial_m).apply(_cloud(points_m, "points_m"))


def nearest_sq(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N,) squared distance from each point of ``a`` to its nearest point of ``b``."""
    d, _ = cKDTree(b).query(a, k=1)
    return d * d


def chamfer(pred: np.ndarray, truth: np.ndarray) -> float:
    """The paper's Chamfer distance ``(mean d1^2 + mean d2^2) * 1e4`` (clouds in units)."""
    p, t = _cloud(pred, "pred"), _cloud(truth, "truth")
    return float((nearest_sq(p, t).mean() + nearest_sq(t, p).mean()) * 1e4)


def chamfer_mm(pred_m: np.ndarray, truth_m: np.ndarray) -> float:
    """RMS Chamfer distance in mm, ``sqrt((mean d1^2 + mean d2^2) / 2)`` (inputs metres)."""
    p, t = _cloud(pred_m, "pred_m"), _cloud(truth_m, "truth_m")
    return float(np.sqrt(0.5 * (nearest_sq(p, t).mean() + nearest_sq(t, p).mean())) * 1000.0)


def _equal_size(p: np.ndarray, t: np.ndarray, max_points: int, seed: int):
    if max_points < 1:
        raise ValueError(f"max_points must be >= 1, got {max_points}")
    n = min(len(p), len(t), max_points)
    rng = np.random.default_rng(seed)
    if len(p) > n:
        p = p[rng.choice(len(p), n, replace=False)]
    if len(t) > n:
        t = t[rng.choice(len(t), n, replace=False)]
    return p, t


def matched_distances(pred: np.ndarray, truth: np.ndarray, max_points: int = EMD_MAX_POINTS,
                      seed: int = 0) -> np.ndarray:
    """Distances of the exact optimal one-to-one matching (Hungarian, equal-size clouds).

    Unequal or large clouds are subsampled to ``min(len(pred), len(truth), max_points)``
    points each (seeded).
    """
    import ot

    p, t = _equal_size(_cloud(pred, "pred"), _cloud(truth, "truth"), max_points, seed)
    cost = cdist(p, t)
    # Exact optimal transport with uniform weights (POT's network simplex) is the
    # assignment problem: its optimal vertex is a permutation, found about twice as
    # fast as the Hungarian method on these clouds. Anything else falls back to it.
    n = len(p)
    w = np.full(n, 1.0 / n)
    plan = ot.emd(w, w, cost)
    cols = plan.argmax(axis=1)
    if len(np.unique(cols)) == n and np.allclose(plan[np.arange(n), cols], 1.0 / n):
        return cost[np.arange(n), cols]
    rows, cols = linear_sum_assignment(cost)
    return cost[rows, cols]


def emd(pred: np.ndarray, truth: np.ndarray, max_points: int = EMD_MAX_POINTS,
        seed: int = 0) -> float:
    """The paper's EMD: mean matched distance in units (clouds in units), exact matching."""
    return float(matched_distances(pred, truth, max_points, seed).mean())


def emd_mm(pred_m: np.ndarray, truth_m: np.ndarray, max_points: int = EMD_MAX_POINTS,
           seed: int = 0) -> float:
    """EMD in mm (inputs world metres), exact matching."""
    return float(matched_distances(pred_m, truth_m, max_points, seed).mean() * 1000.0)


def _f1(d1_sq: np.ndarray, d2_sq: np.ndarray, thr_sq: float) -> float:
    precision = float((d1_sq < thr_sq).mean())
    recall = float((d2_sq < thr_sq).mean())
    if precision + recall == 0:
        return 0.0
    return 2 * precision * recall / (precision + recall)


def fscore(pred: np.ndarray, truth: np.ndarray, threshold_sq: float = F1_THRESHOLD_SQ) -> float:
    """The paper's F1 at squared distance ``threshold_sq`` units^2 (clouds in units)."""
    if not threshold_sq > 0:
        raise ValueError(f"threshold_sq must be > 0, got {threshold_sq}")
    p, t = _cloud(pred, "pred"), _cloud(truth, "truth")
    return _f1(nearest_sq(p, t), nearest_sq(t, p), threshold_sq)


def fscore_mm(pred_m: np.ndarray, truth_m: np.ndarray, threshold_mm: float = 1.0) -> float:
    """F1 at a distance threshold in mm (inputs world metres)."""
    if not threshold_mm > 0:
        raise ValueError(f"threshold_mm must be > 0, got {threshold_mm}")
    p, t = _cloud(pred_m, "pred_m"), _cloud(truth_m, "truth_m")
    thr = (threshold_mm / 1000.0) ** 2
    return _f1(nearest_sq(p, t), nearest_sq(t, p), thr)


def all_metrics(pred_m: np.ndarray, truth_m: np.ndarray, partial_m: np.ndarray | Normalization,
                emd_points: int = EMD_MAX_POINTS) -> dict[str, float]:
    """Every figure for one vertebra: paper units and mm (inputs world metres).

    ``partial_m`` is the partial cloud that defines the normalisation, or the
    :class:`Normalization` itself. Returns keys ``cd``, ``emd``, ``f1`` (paper) and
    ``cd_mm``, ``emd_mm``, ``f1_mm``.
    """
    norm = (partial_m if isinstance(partial_m, Normalization)
            else Normalization.from_partial(partial_m))
    pu, tu = norm.apply(_cloud(pred_m, "pred_m")), norm.apply(_cloud(truth_m, "truth_m"))
    return {
        "cd": chamfer(pu, tu), "emd": emd(pu, tu, emd_points), "f1": fscore(pu, tu),
        "cd_mm": chamfer_mm(pred_m, truth_m), "emd_mm": emd_mm(pred_m, truth_m, emd_points),
        "f1_mm": fscore_mm(pred_m, truth_m),
    }


def arch_mask(points_m: np.ndarray, body_center_m: np.ndarray, lamina_center_m: np.ndarray,
              split: float = 0.45) -> np.ndarray:
    """(N,) True for points of the vertebral arch, False for the body.

    The split is the plane normal to the body-centre -> lamina-centre axis at fraction
    ``split`` of the way (about the posterior wall of the body): points beyond it are arch.
    """
    p = _cloud(points_m, "points_m")
    b = np.asarray(body_center_m, dtype=np.float64).reshape(3)
    axis = np.asarray(lamina_center_m, dtype=np.float64).reshape(3) - b
    length = float(np.linalg.norm(axis))
    if length == 0:
        raise ValueError("body_center_m and lamina_center_m coincide")
    if not 0 < split < 1:
        raise ValueError(f"split must be in (0, 1), got {split}")
    t = (p - b) @ (axis / length) / length
    return t > split


def split_metrics(pred_m: np.ndarray, truth_m: np.ndarray,
                  partial_m: np.ndarray | Normalization, truth_is_arch: np.ndarray,
                  emd_points: int = EMD_MAX_POINTS) -> dict[str, dict[str, float]]:
    """:func:`all_metrics` for the arch and the body apart.

    Truth points carry the region (``truth_is_arch``, (M,) bool); each predicted point
    takes the region of its nearest truth point. A region with no point on either side
    is left out of the result.
    """
    pred = _cloud(pred_m, "pred_m")
    truth = _cloud(truth_m, "truth_m")
    mask_t = np.asarray(truth_is_arch, dtype=bool).reshape(-1)
    if mask_t.shape[0] != truth.shape[0]:
        raise ValueError(f"truth_is_arch has {mask_t.shape[0]} entries for {len(truth)} points")
    _, nn = cKDTree(truth).query(pred, k=1)
    mask_p = mask_t[nn]
    out = {}
    for name, sel_t, sel_p in (("arch", mask_t, mask_p), ("body", ~mask_t, ~mask_p)):
        if sel_t.any() and sel_p.any():
            out[name] = all_metrics(pred[sel_p], truth[sel_t], partial_m, emd_points)
    return out


def level_metrics(pred_m: np.ndarray, truth_m: np.ndarray, norm, emd_points: int = 256,
                  truth_tree=None, emd: bool = True) -> dict[str, float | None]:
    """The figures of :func:`completion.metrics.all_metrics` from one pair of
    nearest-neighbour queries and one matching.

    The paper's normalisation is a translation and a uniform scale, so distances in its
    units are the metric distances times ``norm.scale_per_m``; computing them once in
    metres gives both unit systems at a sixth of the cost.

    Args:
        pred_m, truth_m: (N, 3) and (M, 3) world metres.
        norm: the :class:`completion.metrics.Normalization` of the level's partial.
        emd_points: points per cloud of the exact EMD matching.
        truth_tree: an :class:`envs.core.nearest.NearestTree` of ``truth_m`` (or any
            index with cKDTree's ``query``), when already built.
        emd: compute the EMD (the costliest figure: an exact matching); None without.

    Returns:
        ``cd``, ``emd``, ``f1`` (paper units) and ``cd_mm``, ``emd_mm``, ``f1_mm``.
    """
    pred_m = np.asarray(pred_m, dtype=np.float64)
    truth_m = np.asarray(truth_m, dtype=np.float64)
    if truth_tree is None:
        truth_tree = NearestTree(truth_m)
    d1 = truth_tree.query(pred_m)[0]
    d2 = NearestTree(pred_m).query(truth_m)[0]
    s = float(norm.scale_per_m)
    sq = float(np.mean(d1**2) + np.mean(d2**2))

    def f1(thr_m: float) -> float:
        p, r = float(np.mean(d1 < thr_m)), float(np.mean(d2 < thr_m))
        return 0.0 if p + r == 0 else 2 * p * r / (p + r)

    out = {"cd": sq * s * s * 1e4, "emd": None, "f1": f1(math.sqrt(F1_THRESHOLD_SQ) / s),
           "cd_mm": math.sqrt(0.5 * sq) * 1e3, "emd_mm": None, "f1_mm": f1(1e-3)}
    if emd:
        out.update(level_emd(pred_m, truth_m, s, emd_points))
    return out


def level_emd(pred_m: np.ndarray, truth_m: np.ndarray, scale_per_m: float,
              emd_points: int = 256) -> dict[str, float]:
    """``emd`` (paper units, ``scale_per_m`` of the level's normalisation) and ``emd_mm``
    of one exact matching of ``emd_points`` points per cloud (world metres in)."""
    matched = float(matched_distances(pred_m, truth_m, emd_points).mean())
    return {"emd": matched * float(scale_per_m), "emd_mm": matched * 1e3}
