"""The calibrated completion uncertainty: features, fit, files, and its use in the
pipeline and the env."""

from __future__ import annotations

import json

import numpy as np
import pytest

from agents.calibrate import auroc
from completion.uncertainty import (
    LEVEL_FEATURES,
    POINT_FEATURES,
    ErrorModel,
    describe,
    level_features,
    n_weights,
    observed_distance_mm,
    point_features,
    quadratic,
)
from envs.core.io import WeightsError


def _clouds(seed=0):
    rng = np.random.default_rng(seed)
    partial = rng.normal(0, 0.01, (200, 3))
    completion = np.concatenate([partial[:100] + 1e-4, rng.normal(0, 0.02, (100, 3))])
    return partial, completion


def test_observed_distance_is_the_brute_force_nearest_distance():
    partial, completion = _clouds()
    d = observed_distance_mm(partial, completion)
    brute = np.sqrt(((completion[:, None] - partial[None]) ** 2).sum(-1)).min(1) * 1e3
    np.testing.assert_allclose(d, brute, rtol=1e-12)


def test_features_have_their_documented_lengths_and_read_the_geometry():
    partial, completion = _clouds()
    g = describe(partial, completion, np.zeros(len(completion)))
    lv = level_features(g, 150, "L3")
    pt = point_features(g, 150)
    assert lv.shape == (len(LEVEL_FEATURES),) and pt.shape == (200, len(POINT_FEATURES))
    assert lv[LEVEL_FEATURES.index("is_L3")] == 1 and lv[LEVEL_FEATURES.index("is_L2")] == 0
    # the points copied from the partial are observed; the others mostly are not
    i = POINT_FEATURES.index("log_d_obs")
    assert pt[:100, i].max() < 0.2 < np.median(pt[100:, i])
    with pytest.raises(ValueError, match="level"):
        level_features(g, 150, "T12")


def test_fit_recovers_a_law_in_the_quadratic_features_and_scales_to_a_ratio_of_one():
    rng = np.random.default_rng(1)
    lx = np.column_stack([np.ones(4000), rng.normal(size=(4000, len(LEVEL_FEATURES) - 1))])
    px = np.column_stack([np.ones(6000), rng.uniform(0, 1, (6000, len(POINT_FEATURES) - 1))])
    wl = rng.normal(0, 0.05, n_weights(len(LEVEL_FEATURES)))
    wp = rng.uniform(0, 0.1, n_weights(len(POINT_FEATURES)))
    lerr = np.exp(quadratic(lx) @ wl)
    perr = np.expm1(quadratic(px) @ wp)
    model = ErrorModel.fit(lx, lerr, px, perr)
    np.testing.assert_allclose(model.level_weights, wl, atol=1e-2)
    np.testing.assert_allclose(model.point_weights, wp, atol=2e-2)
    assert np.mean(model.level_error_mm(lx) / lerr) == pytest.approx(1.0)
    assert model.point_error_mm(px).mean() == pytest.approx(perr.mean())


def test_quadratic_expansion_is_the_pairwise_products():
    x = np.array([[1.0, 2.0, 3.0]])
    np.testing.assert_array_equal(quadratic(x), [[1.0, 2.0, 3.0, 4.0, 6.0, 9.0]])
    assert n_weights(3) == 6
    # The compiled expansion is the NumPy one bit for bit, any leading shape.
    rng = np.random.default_rng(0)
    for shape in [(300, len(POINT_FEATURES)), (len(LEVEL_FEATURES),), (2, 3, 4), (0, 5)]:
        x = rng.normal(size=shape) * 10.0 ** rng.uniform(-3, 3, size=shape)
        n = shape[-1]
        want = np.concatenate([x, np.stack([x[..., i] * x[..., j] for i in range(1, n)
                                            for j in range(i, n)], axis=-1)], axis=-1)
        got = quadratic(x)
        assert got.shape == want.shape and got.flags.c_contiguous
        np.testing.assert_array_equal(got, want)


def test_save_load_round_trip_and_clear_errors(tmp_path):
    model = ErrorModel(tuple(np.linspace(0, 1, n_weights(len(LEVEL_FEATURES)))),
                       tuple(np.linspace(0, 0.1, n_weights(len(POINT_FEATURES)))), 1.2, 0.9)
    model.save(tmp_path / "u.json", command="test")
    assert ErrorModel.load(tmp_path / "u.json") == model
    assert not list(tmp_path.glob("*.tmp*"))
    data = json.loads((tmp_path / "u.json").read_text())
    data["point_features"] = ["bias"]
    (tmp_path / "bad.json").write_text(json.dumps(data))
    with pytest.raises(WeightsError, match="other features"):
        ErrorModel.load(tmp_path / "bad.json")
    with pytest.raises(WeightsError, match="agents.calibrate"):
        ErrorModel.load(tmp_path / "missing.json")
    with pytest.raises(ValueError, match="level_weights"):
        ErrorModel((1.0,), model.point_weights)
    with pytest.raises(ValueError, match="level_scale"):
        ErrorModel(model.level_weights, model.point_weights, 0.0)


def test_auroc_matches_pair_counting():
    rng = np.random.default_rng(2)
    score = rng.integers(0, 5, 60).astype(float)  # ties on purpose
    label = rng.random(60) < 0.4
    pos, neg = score[label], score[~label]
    pairs = (pos[:, None] > neg[None]).sum() + 0.5 * (pos[:, None] == neg[None]).sum()
    assert auroc(score, label) == pytest.approx(pairs / (len(pos) * len(neg)))


def test_env_reports_the_calibrated_error_and_the_raw_spread(make_tiny_env):
    env = make_tiny_env("oracle", max_steps=3)
    raw = make_tiny_env("oracle", max_steps=3, error_model=False)
    assert isinstance(env.error_model, ErrorModel) and raw.error_model is None
    a = np.array([0.0, -1.0, -1.0, -1.0, 0.0], np.float32)
    for e in (env, raw):
        e.reset(seed=0)
        _, _, _, _, info = e.step(a)
    seen = [lv for lv, m in info["levels"].items() if m["seen"]]
    assert seen
    for lv in seen:
        est = env.estimate.levels[lv]
        assert np.isfinite(est.error_mm) and est.error_mm > 0
        assert est.point_error_m.shape == (len(est.completion_m),)
        assert env.estimate.levels[lv].uncertainty_mm == est.error_mm
        assert raw.estimate.levels[lv].uncertainty_mm == raw.estimate.levels[lv].spread_mm
    assert env.timings["uncertainty"] > 0 and raw.timings["uncertainty"] == 0
