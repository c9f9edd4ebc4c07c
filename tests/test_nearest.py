import numpy as np
import pytest
from scipy.spatial import cKDTree

from envs.core.nearest import NearestTree


@pytest.mark.parametrize("n, leaf", [(1, 32), (2, 1), (33, 32), (500, 4), (3000, 32)])
def test_distances_are_cKDTrees_bit_for_bit(n, leaf):
    rng = np.random.default_rng(n)
    pts = rng.normal(0.0, [0.03, 0.02, 0.01], (n, 3)) + [0.01, -0.2, 0.1]
    # near queries, far ones (the unseen side of a vertebra) and the points themselves
    q = np.concatenate([pts[rng.integers(0, n, 200)] + rng.normal(0.0, 1e-3, (200, 3)),
                        rng.normal(0.0, 0.2, (300, 3)), pts[:50]])
    dist, idx = NearestTree(pts, leaf_size=leaf).query(q)
    np.testing.assert_array_equal(dist, cKDTree(pts).query(q)[0])
    np.testing.assert_array_equal(dist, np.linalg.norm(q - pts[idx], axis=1))
    assert idx.dtype == np.int64 and idx.min() >= 0 and idx.max() < n


def test_duplicates_empty_queries_and_bad_input():
    rng = np.random.default_rng(0)
    pts = np.repeat(rng.normal(size=(7, 3)), 40, axis=0)  # many equal points
    q = rng.normal(size=(100, 3))
    tree = NearestTree(pts)
    np.testing.assert_array_equal(tree.query(q)[0], cKDTree(pts).query(q)[0])
    d, i = tree.query(np.zeros((0, 3)))
    assert d.shape == i.shape == (0,)
    with pytest.raises(ValueError, match="non-empty"):
        NearestTree(np.zeros((0, 3)))
    with pytest.raises(ValueError, match="NaN"):
        NearestTree(np.array([[0.0, np.nan, 0.0]]))
    with pytest.raises(ValueError, match="NaN"):
        tree.query(np.array([[np.inf, 0.0, 0.0]]))
    with pytest.raises(ValueError, match=r"\(Q, 3\)"):
        tree.query(np.zeros((4, 2)))
