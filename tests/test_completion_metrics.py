"""completion.metrics against brute-force references on small clouds."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment
from scipy.spatial.distance import cdist

from completion import metrics as M
from completion.metrics import matched_distances


def _brute_nn_sq(a, b):
    return np.array([min(float(((p - q) ** 2).sum()) for q in b) for p in a])


@pytest.fixture
def clouds():
    rng = np.random.default_rng(3)
    return rng.normal(size=(40, 3)) * 0.1, rng.normal(size=(55, 3)) * 0.1 + 0.02


def test_chamfer_matches_brute_force(clouds):
    a, b = clouds
    ref = (_brute_nn_sq(a, b).mean() + _brute_nn_sq(b, a).mean()) * 1e4
    assert M.chamfer(a, b) == pytest.approx(ref, rel=1e-12)
    assert M.chamfer(a, a) == 0.0
    assert M.chamfer(a, b) == pytest.approx(M.chamfer(b, a))


def test_chamfer_mm_is_rms_in_mm(clouds):
    a, b = clouds
    ref = np.sqrt(0.5 * (_brute_nn_sq(a, b).mean() + _brute_nn_sq(b, a).mean())) * 1000
    assert M.chamfer_mm(a, b) == pytest.approx(ref, rel=1e-12)
    # A uniform 2 mm shift of a dense cloud is close to 2 mm RMS.
    assert M.chamfer_mm(a, a + [0.002, 0, 0]) <= 2.0 + 1e-9


def test_emd_exact_against_permutations():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(6, 3)), rng.normal(size=(6, 3))
    best = min(np.mean([np.linalg.norm(a[i] - b[j]) for i, j in enumerate(perm)])
               for perm in itertools.permutations(range(6)))
    assert M.emd(a, b) == pytest.approx(best, rel=1e-12)
    assert M.emd_mm(a, b) == pytest.approx(best * 1000, rel=1e-12)


def test_emd_agrees_with_pot():
    ot = pytest.importorskip("ot")
    rng = np.random.default_rng(1)
    a, b = rng.random((64, 3)), rng.random((64, 3)) + 0.1
    cost = ot.dist(a, b, metric="euclidean")
    ref = float((ot.emd(np.full(64, 1 / 64), np.full(64, 1 / 64), cost) * cost).sum())
    assert M.emd(a, b) == pytest.approx(ref, rel=1e-9)


def test_emd_translation_and_subsampling():
    rng = np.random.default_rng(2)
    a = rng.random((30, 3))
    assert M.emd(a, a + [0.05, 0, 0]) == pytest.approx(0.05, rel=1e-9)
    big = rng.random((3000, 3))
    # Subsampled to max_points per side; still a finite mean distance.
    assert 0 < M.emd(big, big[::-1] + 0.01, max_points=256) < 1


def test_fscore_brute_force(clouds):
    a, b = clouds
    thr = 0.05 ** 2
    p = (_brute_nn_sq(a, b) < thr).mean()
    r = (_brute_nn_sq(b, a) < thr).mean()
    ref = 2 * p * r / (p + r)
    assert M.fscore(a, b, threshold_sq=thr) == pytest.approx(ref)
    assert M.fscore(a, a) == 1.0
    assert M.fscore(a, a + 1.0) == 0.0


def test_fscore_mm_threshold():
    a = np.zeros((1, 3))
    assert M.fscore_mm(a, a + [0.0009, 0, 0], threshold_mm=1.0) == 1.0
    assert M.fscore_mm(a, a + [0.0011, 0, 0], threshold_mm=1.0) == 0.0


def test_normalization_definition():
    rng = np.random.default_rng(4)
    partial = rng.random((100, 3)) * [0.07, 0.03, 0.02]
    norm = M.Normalization.from_partial(partial)
    extent_mm = np.ptp(partial[:, 0]) * 1000
    assert norm.mm_per_unit == pytest.approx(extent_mm + 30)
    u = M.normalize(partial, partial)
    assert np.allclose(u.mean(0), 0)
    assert np.ptp(u[:, 0]) == pytest.approx(extent_mm / (extent_mm + 30))
    assert np.allclose(norm.invert(norm.apply(partial)), partial)
    # In units, paper CD ~ squared mm when one unit is ~100 mm: a 1 mm shift of a
    # cloud onto itself gives CD = 2 * (1 mm / mm_per_unit)^2 * 1e4.
    shifted = partial + [0, 0, 0.001]
    cd = M.chamfer(norm.apply(shifted), norm.apply(shifted + [0, 0, 0.001]))
    assert cd <= 2 * (1 / norm.mm_per_unit) ** 2 * 1e4 * (1 + 1e-9)


def test_split_metrics_regions():
    rng = np.random.default_rng(5)
    body = rng.normal(size=(200, 3)) * 0.01
    arch = rng.normal(size=(200, 3)) * 0.01 + [0, 0, 0.05]
    truth = np.concatenate([body, arch])
    is_arch = M.arch_mask(truth, np.zeros(3), np.array([0, 0, 0.05]))
    assert is_arch[200:].mean() > 0.95 and is_arch[:200].mean() < 0.05
    pred = np.concatenate([body, arch + [0.003, 0, 0]])  # arch off by 3 mm
    out = M.split_metrics(pred, truth, truth, is_arch)
    assert out["body"]["cd_mm"] < out["arch"]["cd_mm"]
    assert out["arch"]["cd_mm"] == pytest.approx(
        M.chamfer_mm(pred[200:][is_arch[200:]], truth[is_arch]), rel=0.2)


@pytest.mark.parametrize("bad", [np.zeros((0, 3)), np.zeros((4, 2)), np.full((3, 3), np.nan)])
def test_bad_clouds_raise(bad):
    with pytest.raises(ValueError):
        M.chamfer(bad, np.zeros((3, 3)))
    with pytest.raises(ValueError):
        M.emd(np.zeros((3, 3)), bad)


def test_matching_equals_the_hungarian_optimum_with_ties():
    """The network-simplex matching gives the Hungarian optimum, ties included."""
    rng = np.random.default_rng(1)
    for k in range(60):
        n = int(rng.integers(2, 50))
        a = rng.normal(size=(n, 3))
        b = a.copy() if k % 5 == 0 else rng.normal(size=(n, 3)) + rng.normal()
        if k % 7 == 0:
            a, b = np.round(a, 1), np.round(b, 1)
        cost = cdist(a, b)
        r, c = linear_sum_assignment(cost)
        d = matched_distances(a, b, max_points=1000)
        assert d.shape == (n,)
        assert d.mean() == pytest.approx(cost[r, c].mean(), abs=1e-12)
