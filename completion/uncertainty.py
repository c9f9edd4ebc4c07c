"""Expected completion error from what the scan saw: the calibrated uncertainty (mm).

The completion network's posterior spread does not predict its error (measured on 12
unseen patients, 2026-12-18: median spread 0.15 mm against a median per-level RMS
Chamfer error of 2.15 mm, Spearman -0.02 at the end of the scan). What does is how much
of the vertebra the scan has seen and how far each completed point lies from the
observed bone. :class:`ErrorModel` maps features of the partial cloud and the completion
(no ground truth) to the expected error in millimetres:

- per level, the expected RMS Chamfer distance to the true surface (``cd_mm`` of
  :func:`completion.metrics.level_metrics`);
- per completed point, the expected distance to the true surface.

Both are ridge least-squares fits of the log error on the features and their pairwise
products (:func:`quadratic`; chosen over plain linear features by 3-fold cross-validation
over the training patients: point AUROC 0.725 against 0.711, final-scan level Spearman
0.64 against 0.58), on scans of held-out patients (``python -m agents.calibrate``),
scaled so that predicted / actual averages 1 on them; the fitted weights ship in
``weights/uncertainty.json`` with their scores in the manifest.

Features (:func:`level_features`, :func:`point_features` of :func:`describe`), world
metres in:
``d_obs`` the distance (mm) from a completed point to the nearest point of the level's
partial cloud, ``spread`` the posterior spread (mm), ``n`` the level's own observed
points.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from numba import njit

from envs.core.io import WEIGHTS_DIR, WeightsError, write_json_atomic
from envs.core.labels import LUMBAR
from envs.core.nearest import NearestTree

#: The shipped fit.
ERROR_MODEL_FILE = WEIGHTS_DIR / "uncertainty.json"
#: Distance (mm) beyond which a completed point counts as unobserved.
FAR_MM = 3.0
LEVEL_FEATURES = ("bias", "log_n", "mean_log_d_obs", "far_fraction", "p90_d_obs",
                  "log_spread", "deep_fraction", "log_extent_x", "log_extent_y",
                  "log_extent_z", *(f"is_{lv}" for lv in LUMBAR[1:]))
POINT_FEATURES = ("bias", "log_d_obs", "log_spread", "log_n", "level_mean_log_d_obs",
                  "log_below", "log_above", "lateral_cm", "cranial_cm", "abs_cranial_cm",
                  "far")


def observed_distance_mm(partial_m: np.ndarray, completion_m: np.ndarray) -> np.ndarray:
    """(n_out,) distance (mm) from each completed point to the nearest partial point."""
    d, _ = NearestTree(partial_m).query(completion_m)
    return d * 1e3


def describe(partial_m: np.ndarray, completion_m: np.ndarray, spread_m: np.ndarray
             ) -> dict[str, np.ndarray]:
    """What the features are made of, per completed point (mm, world axes): ``d_obs``
    (distance to the nearest partial point), ``spread_mm`` (posterior spread), ``below``
    the partial's deepest point, ``above`` its highest, ``lateral`` and ``cranial`` of its
    centre; and the partial's ``extent`` (3,)."""
    p = np.asarray(partial_m, dtype=np.float64)
    c = np.asarray(completion_m, dtype=np.float64)
    centre = np.median(p, axis=0)
    return {"d_obs": observed_distance_mm(p, c),
            "spread_mm": np.asarray(spread_m, dtype=np.float64) * 1e3,
            "below": np.maximum(p[:, 2].min() - c[:, 2], 0.0) * 1e3,
            "above": np.maximum(c[:, 2] - p[:, 2].max(), 0.0) * 1e3,
            "lateral": np.abs(c[:, 0] - centre[0]) * 1e3,
            "cranial": (c[:, 1] - centre[1]) * 1e3,
            "extent": (p.max(axis=0) - p.min(axis=0)) * 1e3}


def level_features(g: dict[str, np.ndarray], n_points: int, level: str) -> np.ndarray:
    """(len(LEVEL_FEATURES),) features of one completed level (``g`` from
    :func:`describe`)."""
    if level not in LUMBAR:
        raise ValueError(f"level must be one of {LUMBAR}, got {level!r}")
    d_obs = g["d_obs"]
    onehot = [float(level == lv) for lv in LUMBAR[1:]]
    return np.array([1.0, np.log1p(n_points), float(np.mean(np.log1p(d_obs))),
                     float(np.mean(d_obs > FAR_MM)), float(np.percentile(d_obs, 90)),
                     float(np.log1p(np.mean(g["spread_mm"]))), float(np.mean(g["below"] > 5.0)),
                     *np.log1p(g["extent"]), *onehot])


def point_features(g: dict[str, np.ndarray], n_points: int) -> np.ndarray:
    """(n_out, len(POINT_FEATURES)) features of each completed point (``g`` from
    :func:`describe`)."""
    d = np.log1p(g["d_obs"])
    n = len(d)
    return np.stack([np.ones(n), d, np.log1p(g["spread_mm"]),
                     np.full(n, np.log1p(n_points)), np.full(n, d.mean()),
                     np.log1p(g["below"]), np.log1p(g["above"]), g["lateral"] / 10.0,
                     g["cranial"] / 10.0, np.abs(g["cranial"]) / 10.0,
                     (g["d_obs"] > FAR_MM).astype(np.float64)], axis=1)


def quadratic(x: np.ndarray) -> np.ndarray:
    """The features (first column the bias) and the products of every pair of the others
    (squares included), pairs (i, j) for i <= j in row-major order:
    (..., F) -> (..., F + (F - 1) F / 2), C-contiguous."""
    x = np.asarray(x, dtype=np.float64)
    rows = _quadratic_rows(np.ascontiguousarray(x.reshape(-1, x.shape[-1])))
    return rows.reshape(*x.shape[:-1], rows.shape[-1])


@njit(cache=True, nogil=True)
def _quadratic_rows(x):
    """:func:`quadratic` of (N, F) rows, written in place of 55 temporary columns and
    their stack (the same products)."""
    n, f = x.shape
    out = np.empty((n, f + (f - 1) * f // 2))
    for r in range(n):
        c = f
        for i in range(f):
            out[r, i] = x[r, i]
        for i in range(1, f):
            for j in range(i, f):
                out[r, c] = x[r, i] * x[r, j]
                c += 1
    return out


def n_weights(n_features: int) -> int:
    """Weights of a model on :func:`quadratic` of ``n_features`` features."""
    return n_features + (n_features - 1) * n_features // 2


#: Ridge penalties of the level and the point fit (3-fold CV over training patients).
LEVEL_RIDGE, POINT_RIDGE = 1.0, 1e-2


def _lstsq(x: np.ndarray, y: np.ndarray, ridge: float = 1e-3) -> np.ndarray:
    """Ridge least squares (the bias unpenalised)."""
    reg = ridge * np.eye(x.shape[1])
    reg[0, 0] = 0.0
    return np.linalg.solve(x.T @ x + reg, x.T @ y)


@dataclass(frozen=True)
class ErrorModel:
    """Expected error (mm) per level and per point (see the module doc).

    Attributes:
        level_weights: weights of :func:`quadratic` of :data:`LEVEL_FEATURES` for
            log(expected RMS CD mm).
        point_weights: weights of :func:`quadratic` of :data:`POINT_FEATURES` for
            log1p(expected distance mm).
        level_scale, point_scale: factors that make predicted / actual average 1.
    """

    level_weights: tuple[float, ...]
    point_weights: tuple[float, ...]
    level_scale: float = 1.0
    point_scale: float = 1.0

    def __post_init__(self) -> None:
        for name, w, n in (("level_weights", self.level_weights, n_weights(len(LEVEL_FEATURES))),
                           ("point_weights", self.point_weights,
                            n_weights(len(POINT_FEATURES)))):
            if len(w) != n or not np.isfinite(w).all():
                raise ValueError(f"{name} must be {n} finite numbers, got {w}")
        for name in ("level_scale", "point_scale"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be positive, got {v}")

    # ------------------------------------------------------------------ predict
    def level_error_mm(self, features: np.ndarray) -> np.ndarray:
        """Expected RMS Chamfer error (mm) of levels with ``features`` ((L, F) or (F,))."""
        return self.level_scale * np.exp(quadratic(features) @ np.asarray(self.level_weights))

    def point_error_mm(self, features: np.ndarray) -> np.ndarray:
        """Expected distance (mm) of points with ``features`` ((N, F))."""
        return self.point_scale * np.expm1(np.maximum(
            quadratic(features) @ np.asarray(self.point_weights), 0.0))

    def predict(self, partial_m: np.ndarray, completion_m: np.ndarray, spread_m: np.ndarray,
                n_points: int, level: str) -> tuple[float, np.ndarray]:
        """(expected RMS error of the level mm, (n_out,) expected error per point mm)
        of one completed level (world metres in)."""
        g = describe(partial_m, completion_m, spread_m)
        return (float(self.level_error_mm(level_features(g, n_points, level))),
                self.point_error_mm(point_features(g, n_points)))

    # ------------------------------------------------------------------ fit
    @classmethod
    def fit(cls, level_x: np.ndarray, level_err_mm: np.ndarray, point_x: np.ndarray,
            point_err_mm: np.ndarray) -> ErrorModel:
        """Least squares of log errors on the features, then the scales that make the
        mean of predicted / actual 1 on the same data."""
        level_err_mm = np.maximum(np.asarray(level_err_mm, dtype=np.float64), 1e-3)
        point_err_mm = np.maximum(np.asarray(point_err_mm, dtype=np.float64), 0.0)
        wl = _lstsq(quadratic(level_x), np.log(level_err_mm), LEVEL_RIDGE)
        wp = _lstsq(quadratic(point_x), np.log1p(point_err_mm), POINT_RIDGE)
        raw = cls(tuple(map(float, wl)), tuple(map(float, wp)))
        ls = 1.0 / float(np.mean(raw.level_error_mm(level_x) / level_err_mm))
        pred_p = raw.point_error_mm(point_x)
        ps = float(np.mean(point_err_mm) / max(np.mean(pred_p), 1e-9))
        return cls(raw.level_weights, raw.point_weights, ls, ps)

    # ------------------------------------------------------------------ files
    def save(self, path: Path | str = ERROR_MODEL_FILE, **record) -> None:
        """Write the weights (and ``record``: command, scores) as JSON, atomically."""
        write_json_atomic(path, {**asdict(self), "level_features": LEVEL_FEATURES,
                                 "point_features": POINT_FEATURES, "expansion": "quadratic",
                                 **record})

    @classmethod
    def load(cls, path: Path | str = ERROR_MODEL_FILE) -> ErrorModel:
        path = Path(path)
        if not path.is_file():
            raise WeightsError(f"no fitted error model at {path}; fit one with "
                               f"`python -m agents.calibrate`")
        data = json.loads(path.read_text())
        if tuple(data.get("level_features", ())) != LEVEL_FEATURES or \
                tuple(data.get("point_features", ())) != POINT_FEATURES or \
                data.get("expansion") != "quadratic":
            raise WeightsError(f"{path} was fitted on other features; fit it again with "
                               f"`python -m agents.calibrate`")
        return cls(tuple(data["level_weights"]), tuple(data["point_weights"]),
                   float(data["level_scale"]), float(data["point_scale"]))

    @classmethod
    def pretrained(cls) -> ErrorModel:
        """The shipped fit (``weights/uncertainty.json``)."""
        return cls.load(ERROR_MODEL_FILE)
