"""level_metrics (the env's per-step figures) against plain k-d tree and brute force."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.distance import cdist

from completion.metrics import F1_THRESHOLD_SQ, Normalization, level_metrics
from envs.core.nearest import NearestTree


def _plain(pred, truth, norm):
    """The figures from two plain queries, the formula written out."""
    d1 = cKDTree(truth).query(pred)[0]
    d2 = cKDTree(pred).query(truth)[0]
    s = norm.scale_per_m
    sq = float(np.mean(d1**2) + np.mean(d2**2))

    def f1(thr):
        p, r = float(np.mean(d1 < thr)), float(np.mean(d2 < thr))
        return 0.0 if p + r == 0 else 2 * p * r / (p + r)

    return {"cd": sq * s * s * 1e4, "emd": None, "f1": f1(math.sqrt(F1_THRESHOLD_SQ) / s),
            "cd_mm": math.sqrt(0.5 * sq) * 1e3, "emd_mm": None, "f1_mm": f1(1e-3)}


@pytest.mark.parametrize("n_pred, n_truth", [(300, 200), (64, 500), (1, 7)])
def test_level_metrics_equal_plain_queries_and_brute_force(n_pred, n_truth):
    rng = np.random.default_rng(n_pred)
    truth = rng.normal(0.0, 0.01, (n_truth, 3)) + [0.01, -0.2, 0.1]
    pred = truth[rng.integers(0, n_truth, n_pred)] + rng.normal(0.0, 0.002, (n_pred, 3))
    norm = Normalization.from_partial(truth[: max(2, n_truth // 2)])
    want = _plain(pred, truth, norm)
    for tree in (None, cKDTree(truth), NearestTree(truth)):
        got = level_metrics(pred, truth, norm, truth_tree=tree, emd=False)
        assert got == want  # bit-identical, key by key
    got32 = level_metrics(pred.astype(np.float32), truth.astype(np.float32), norm, emd=False)
    assert got32 == _plain(pred.astype(np.float32).astype(np.float64),
                           truth.astype(np.float32).astype(np.float64), norm)
    # Brute force (full distance matrix) agrees to rounding.
    d = cdist(pred, truth)
    sq = np.mean(d.min(1) ** 2) + np.mean(d.min(0) ** 2)
    assert got["cd_mm"] == pytest.approx(math.sqrt(0.5 * sq) * 1e3, rel=1e-12)
    assert got["cd"] == pytest.approx(sq * norm.scale_per_m**2 * 1e4, rel=1e-12)
