"""ShapeCompleter: shapes, world-metre API, bad input, sampling, learning, weights."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from completion import dataset as D
from completion import metrics as M
from completion.baselines import MeanShapeTemplate, NearestGrid, _icp, partial_as_prediction
from completion.dataset import PairDataset, make_pairs
from completion.model import (
    CompleterConfig,
    ShapeCompleter,
    _mlp1d,
    _mlp1d_const,
    chamfer_loss,
    loss_terms,
)
from completion.partial import raycast_partials, resample
from completion.refine import finetune_patient
from completion.synthetic import toy_spine
from completion.train import trainer as train
from completion.train.evaluate import evaluate_dataset, markdown_table, summarize
from envs.core.geometry import sample_complete
from envs.core.io import WeightsError, cache_dir, save_weights

SMALL = CompleterConfig(n_in=256, n_coarse=64, n_merge_input=64, up=2, feat=64, z_dim=16,
                        n_template=1024)


@pytest.fixture
def model():
    torch.manual_seed(0)
    return ShapeCompleter(SMALL).eval()


def _partial(n=400, seed=0):
    rng = np.random.default_rng(seed)
    p = rng.normal(size=(n, 3)) * [0.03, 0.015, 0.005]
    return p + [0.0, 0.04, 0.15]


def test_forward_shapes(model):
    x = torch.randn(3, SMALL.n_in, 3) * 0.2
    lv = torch.tensor([0, 2, 4])
    tpl = torch.randn(3, SMALL.n_coarse, 3) * 0.2
    out = model(x, lv, tpl, complete=torch.randn(3, 100, 3) * 0.2)
    assert out["coarse"].shape == (3, SMALL.n_coarse, 3)
    assert out["fine"].shape == (3, SMALL.n_out, 3)
    assert out["coarse_prior"].shape == (3, SMALL.n_coarse, 3)
    assert out["kl_qp"].shape == (3,) and torch.all(out["kl_qp"] >= 0)


def test_complete_world_metres(model):
    p = _partial()
    out = model.complete(p, "L3")
    assert out.shape == (SMALL.n_out, 3)
    norm = M.Normalization.from_partial(p)
    # Offsets and decoder outputs are bounded in units, so the output stays near the input.
    assert np.abs(out - norm.center_m).max() < 3 / norm.scale_per_m
    # Refined observed points keep their detail: half the merged set starts on the input.
    many = model.complete_many([p, p + [0.0, -0.04, 0.0]], ["L2", "L3"])
    assert np.allclose(many[1].mean(0) - many[0].mean(0), [0.0, -0.04, 0.0], atol=0.01)


def test_bad_input(model):
    with pytest.warns(UserWarning, match="fewer"):
        out = model.complete(_partial(n=50), "L1")
    assert out.shape == (SMALL.n_out, 3)
    with pytest.raises(ValueError, match="empty"):
        model.complete(np.zeros((0, 3)), "L1")
    with pytest.raises(ValueError, match="L7"):
        model.complete(_partial(), "L7")
    with pytest.raises(ValueError, match="NaN"):
        model.complete(np.full((300, 3), np.nan), "L1")
    with pytest.raises(ValueError, match="k must"):
        model.sample(_partial(), 0)


def test_sample_spread(model):
    s = model.sample(_partial(), 4, "L4")
    assert s.shape == (4, SMALL.n_out, 3)
    spread = s.std(axis=0)
    assert np.all(np.isfinite(spread)) and spread.max() > 0


def test_complete_and_sample_matches_the_separate_calls(model):
    """One batched pass gives the posterior means of complete_many and draws distributed
    like sample's (same per-point spread to within sampling error)."""
    clouds, levels = [_partial(seed=0), _partial(300, seed=1)], ["L2", "L5"]
    means, draws = model.complete_and_sample(clouds, levels, 3)
    for got, want in zip(means, model.complete_many(clouds, levels), strict=True):
        np.testing.assert_allclose(got, want, atol=1e-6)
    assert [d.shape for d in draws] == [(3, SMALL.n_out, 3)] * 2
    torch.manual_seed(1)
    _, many = model.complete_and_sample(clouds[:1], levels[:1], 64)
    torch.manual_seed(1)
    ref = model.sample(clouds[0], 64, "L2")
    a, b = many[0].std(axis=0).mean(), ref.std(axis=0).mean()
    assert a > 0 and abs(a / b - 1) < 0.2
    with pytest.raises(ValueError, match="k must be"):
        model.complete_and_sample(clouds, levels, 0)


def test_chamfer_loss_matches_metric():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(1, 300, 3)), rng.normal(size=(1, 200, 3))
    ta, tb = torch.from_numpy(a).float(), torch.from_numpy(b).float()
    got = float(chamfer_loss(ta, tb, squared=True)[0]) * 1e4
    assert got == pytest.approx(M.chamfer(a[0], b[0]), rel=1e-4)
    assert float(chamfer_loss(ta, ta)[0]) < 1e-5


@pytest.mark.slow
def test_training_lowers_loss(one_torch_thread):
    torch.manual_seed(0)
    model = ShapeCompleter(SMALL).train()
    rng = np.random.default_rng(0)
    sphere = rng.normal(size=(4, 300, 3))
    sphere *= 0.3 / np.linalg.norm(sphere, axis=2, keepdims=True)
    truth = torch.from_numpy(sphere).float()
    partial = truth[:, : SMALL.n_in].clone()
    partial[..., 2] = partial[..., 2].abs()  # only the upper half is seen
    level = torch.tensor([0, 1, 2, 3])
    template = truth[:, : SMALL.n_coarse].clone() * 1.3  # a template 30 % too large
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(30):
        terms = loss_terms(model, partial, truth, level, template, kl_weight=1e-3)
        opt.zero_grad()
        terms["loss"].backward()
        opt.step()
        losses.append(float(terms["cd_fine"].detach()))
    assert np.mean(losses[-5:]) < 0.8 * np.mean(losses[:5])


def test_weights_round_trip(tmp_path, model):
    path = tmp_path / "completion.pt"
    save_weights(model.checkpoint(meta={"note": "test"}), path)
    loaded = ShapeCompleter.pretrained(path)
    p = _partial()
    assert np.allclose(loaded.complete(p, "L2"), model.complete(p, "L2"), atol=1e-6)
    assert loaded.n_parameters() < loaded.n_parameters(inference_only=False)
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(WeightsError, match="rebuild"):
        ShapeCompleter.pretrained(bad)
    with pytest.raises(WeightsError, match="missing"):
        ShapeCompleter.pretrained(tmp_path / "none.pt")


def test_template_baseline_beats_misplaced_template():
    spines = [toy_spine(s) for s in (1000, 1001, 1002)]
    tpl = MeanShapeTemplate.fit({"L3": [sample_complete(s.meshes["L3"], 1024, seed=0)
                                        for s in spines]})
    assert tpl.templates["L3"].shape == (1024, 3)
    test = toy_spine(5)
    truth = sample_complete(test.meshes["L3"], 1024, seed=1)
    partial = raycast_partials(test.meshes, ["L3"], np.random.default_rng(0))["L3"]
    fitted = tpl.fit_to(partial, "L3")
    # The fitted template covers the whole vertebra: far better recall than the partial.
    assert M.chamfer_mm(fitted, truth) < M.chamfer_mm(partial_as_prediction(partial), truth)
    assert M.chamfer_mm(fitted, truth) < 5.0
    with pytest.raises(ValueError, match="L1"):
        tpl.fit_to(partial, "L1")


def test_template_fit_from_several_starts_finds_a_partial_covering_one_end():
    """Half a vertebra with its cranial neighbour's nearest part as context: the partial's
    centroid sits cranially of the vertebra's, and one ICP from there often stops off.
    Starting also 8 mm either way along the spine and keeping the lowest trimmed
    residual finds the vertebra on every toy back, never worse than the one start."""
    spines = [toy_spine(s) for s in (1000, 1001, 1002)]
    tpl = MeanShapeTemplate.fit({"L3": [sample_complete(s.meshes["L3"], 1024, seed=0)
                                        for s in spines]})
    one, several = [], []
    for seed in range(5, 12):
        test = toy_spine(seed)
        truth = sample_complete(test.meshes["L3"], 1024, seed=1)
        parts = raycast_partials(test.meshes, ["L2", "L3"], np.random.default_rng(0))
        own, ctx = parts["L3"], parts["L2"]
        partial = np.vstack([own[own[:, 1] > np.median(own[:, 1])],
                             ctx[ctx[:, 1] < np.quantile(ctx[:, 1], 0.3)]])
        one.append(M.chamfer_mm(tpl.fit_to(partial, "L3"), truth))
        several.append(M.chamfer_mm(tpl.fit_to(partial, "L3", starts_m=(0.0, -8e-3, 8e-3)),
                                    truth))
        # One start is the plain fit, to the bit.
        np.testing.assert_array_equal(tpl.fit_to(partial, "L3", starts_m=(0.0,)),
                                      tpl.fit_to(partial, "L3"))
    one, several = np.array(one), np.array(several)
    assert np.all(several < 2.0) and np.all(several <= one + 0.05)
    assert one.max() > 4.0 and one.mean() - several.mean() > 1.0
    with pytest.raises(ValueError, match="starts_m"):
        tpl.fit_to(partial, "L3", starts_m=())
    with pytest.raises(ValueError, match="starts_m"):
        tpl.fit_to(partial, "L3", starts_m=(0.0, float("nan")))
    assert CompleterConfig(icp_starts_mm=[0, 8]).icp_starts_mm == (0.0, 8.0)
    # The network's template fit uses the config's starts (0, -8, 8 mm by default).
    torch.manual_seed(0)
    model = ShapeCompleter(SMALL).eval()
    model.set_templates(_toy_templates().templates)
    assert SMALL.icp_starts_mm == (0.0, -8.0, 8.0)
    got = model.fit_template(partial, "L3")  # builds the fitter
    want = model._fitter.fit_to(partial, "L3", iterations=SMALL.icp_iterations,
                                max_points=SMALL.icp_points, grid=True,
                                starts_m=(0.0, -8e-3, 8e-3))[: SMALL.n_coarse]
    np.testing.assert_array_equal(got, want)
    one_start = model._fitter.fit_to(partial, "L3", iterations=SMALL.icp_iterations,
                                     max_points=SMALL.icp_points, grid=True)[: SMALL.n_coarse]
    assert np.abs(one_start - got).max() > 1e-3  # on this partial the starts matter
    with pytest.raises(ValueError, match="icp_starts_mm"):
        CompleterConfig(icp_starts_mm=[])


def test_finetune_and_evaluate_rows(tmp_path, monkeypatch, one_torch_thread):
    spine = toy_spine(7)
    pairs = make_pairs(spine.meshes, spine.landmarks, np.random.default_rng(0), views=1,
                       n_in=SMALL.n_in, n_truth=512, levels=("L2", "L3"))
    assert pairs["partial"].shape[1:] == (SMALL.n_in, 3) and set(pairs["level"]) == {1, 2}
    torch.manual_seed(0)
    model = ShapeCompleter(SMALL).eval()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    refined = finetune_patient(model, None, epochs=2, pairs=pairs, lr=1e-3, batch=2)
    assert all(torch.equal(before[k], v) for k, v in model.state_dict().items())
    assert any(not torch.equal(before[k], v) for k, v in refined.state_dict().items())
    rows = evaluate_dataset(refined, PairDataset.from_arrays(pairs), None, emd_points=128)
    assert {r["method"] for r in rows} == {"network", "partial"}
    assert all(np.isfinite(r["cd"]) and 0 <= r["f1"] <= 1 for r in rows)
    assert "arch_cd" in rows[0]
    table = markdown_table(summarize(rows), methods=("network", "partial"))
    assert "| L2 |" in table and "| mean |" in table
    with pytest.raises(ValueError):
        finetune_patient(model, "/nonexistent.nii.gz", epochs=1)


def test_pair_cache_outside_repo(tmp_path, monkeypatch):
    monkeypatch.setenv("ROBOUS_CACHE", str(tmp_path))
    assert cache_dir("completion").is_relative_to(tmp_path)
    a = D.load_or_make(1000, views=1, source="toy", n_in=256, n_truth=512)
    files = list(cache_dir("completion").rglob("1000.npz"))
    assert len(files) == 1
    b = D.load_or_make(1000, views=1, source="toy", n_in=256, n_truth=512)
    assert all(np.array_equal(a[k], b[k]) for k in a)
    ds = D.PairDataset([1000], views=1, source="toy", n_in=256, n_truth=512, truth_points=100)
    with pytest.raises(RuntimeError, match="attach_templates"):
        ds[0]
    ds.attach_templates(ShapeCompleter(SMALL))
    partial, complete, level, template = ds[0]
    assert template.shape == (SMALL.n_coarse, 3)
    assert partial.shape == (256, 3) and complete.shape == (100, 3) and 0 <= int(level) < 5
    # Back in world metres, the partial sits on the spine near the L3 origin.
    assert np.abs(ds.world(0, "partial")).max() < 0.3
    with pytest.raises(ValueError):
        D.spine_for_seed(1, source="ct")


def _toy_templates(n=2048):
    spines = [toy_spine(s) for s in (1000, 1001)]
    return MeanShapeTemplate.fit({lv: [sample_complete(s.meshes[lv], n, seed=0)
                                       for s in spines] for lv in ("L2", "L3")}, n_points=n)


def test_untrained_network_starts_from_the_fitted_template():
    """The coarse decoder's last layer starts at zero: coarse == the ICP-fitted mean shape,
    which is the template baseline (to within the fast fit's voxel lookup)."""
    tpl = _toy_templates()
    torch.manual_seed(0)
    model = ShapeCompleter(SMALL).eval()
    model.set_templates(tpl.templates)
    stored = model.templates[2].numpy()
    assert stored.shape == (SMALL.n_template, 3)
    assert np.allclose(stored.mean(0), 0, atol=2e-3)  # centred
    # The first n_coarse points are spread over the whole shape, not one end of it.
    assert np.ptp(stored[: SMALL.n_coarse], 0) == pytest.approx(np.ptp(stored, 0), rel=0.1)
    test = toy_spine(5)
    partial = raycast_partials(test.meshes, ["L3"], np.random.default_rng(0))["L3"]
    fast = model.fit_template(partial, "L3")
    slow = tpl.fit_to(partial, "L3")
    assert fast.shape == (SMALL.n_coarse, 3)
    # Each fast-fit point lies where the full fit puts the template (one-sided, mm).
    assert cKDTree(slow).query(fast)[0].mean() * 1e3 < 1.0
    norm, x, idx, t = model._batch([partial], ["L3"])
    with torch.no_grad():
        coarse = model(x, idx, t)["coarse"][0].numpy()
    want = model.fit_template(resample(partial, SMALL.n_in), "L3")  # fitted to the input
    np.testing.assert_allclose(norm[0].invert(coarse), want, atol=1e-6)
    with pytest.raises(ValueError, match="L7"):
        model.set_templates({"L7": stored})
    with pytest.raises(ValueError, match="n >= "):
        model.set_templates({"L3": stored[:10]})


def test_nearest_grid_matches_a_kd_tree():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(500, 3)) * [0.03, 0.02, 0.01]
    grid = NearestGrid(pts, voxel_m=1e-3, margin_m=0.01)
    q = rng.normal(size=(300, 3)) * [0.035, 0.025, 0.015]
    d_grid, nn = grid.query(q)
    d_true, _ = cKDTree(pts).query(q)
    # The compiled lookup is the NumPy expression of its docstring, bit for bit.
    ijk = np.clip(np.floor((q - grid.lo) / grid.voxel).astype(np.int64), 0, grid.hi)
    want = grid.table[ijk[:, 0], ijk[:, 1], ijk[:, 2]]
    np.testing.assert_array_equal(nn, want)
    np.testing.assert_array_equal(d_grid, np.linalg.norm(q - pts[want], axis=1))
    assert np.all(d_grid >= d_true - 1e-12)
    inside = np.all((q > pts.min(0) - 0.01) & (q < pts.max(0) + 0.01), axis=1)
    # Within the box the voxel answer is off by at most about one voxel diagonal.
    assert np.all(d_grid[inside] - d_true[inside] < 2e-3)


class _GridQueries:
    """A NearestGrid's queries behind another type: :func:`_icp` then runs its NumPy loop."""

    def __init__(self, grid):
        self.query = grid.query


@pytest.mark.parametrize("keep", [1.0, 0.7])
def test_compiled_icp_equals_the_numpy_loop_on_the_same_grid(keep):
    rng = np.random.default_rng(3)
    target = rng.normal(size=(800, 3)) * [0.025, 0.015, 0.008]
    angle = np.deg2rad(8.0)
    rot = np.array([[np.cos(angle), -np.sin(angle), 0.0], [np.sin(angle), np.cos(angle), 0.0],
                    [0.0, 0.0, 1.0]])
    source = (target[rng.permutation(800)[:300]] - [0.002, -0.003, 0.001]) @ rot.T
    source[:40] += rng.normal(size=(40, 3)) * 0.01  # outliers for the trimmed fit to drop
    grid = NearestGrid(target, voxel_m=5e-4, margin_m=0.02)
    compiled = _icp(source, target, keep=keep, tree=grid)
    loop = _icp(source, target, keep=keep, tree=_GridQueries(grid))
    np.testing.assert_allclose(compiled, loop, atol=1e-12)
    # And it is a fit: the moved source lies on the target (the clean points' residual).
    moved = source @ compiled[:3, :3].T + compiled[:3, 3]
    assert np.median(cKDTree(target).query(moved[40:])[0]) < 1e-3
    np.testing.assert_allclose(compiled[:3, :3] @ rot, np.eye(3), atol=2e-2)


@pytest.mark.slow
def test_train_cli_writes_best_and_resumes(tmp_path, monkeypatch, one_torch_thread):
    monkeypatch.setenv("ROBOUS_CACHE", str(tmp_path / "cache"))
    common = ["--source", "toy", "--train-spines", "1", "--val-spines", "1", "--views", "1",
              "--batch", "4", "--threads", "1", "--run-dir", str(tmp_path / "run"),
              "--out", str(tmp_path / "completion.pt"), "--no-manifest"]
    meta = train.main(["--epochs", "1", *common])
    assert meta["epochs_run"] == 1 and meta["params_inference"] > 0
    assert (tmp_path / "run" / "last.pt").exists() and (tmp_path / "run" / "tb").is_dir()
    meta2 = train.main(["--epochs", "2", *common])  # resumes from last.pt
    assert meta2["epochs_run"] == 2
    model = ShapeCompleter.pretrained(tmp_path / "completion.pt")
    assert model.complete(_partial(n=3000), "L3").shape == (model.config.n_out, 3)
    with pytest.raises(ValueError, match="epochs"):
        train.parse(["--epochs", "0"])


def test_constant_columns_folded_into_a_bias_give_the_same_layer():
    torch.manual_seed(0)
    mlp = _mlp1d([10, 8, 3])
    x, const = torch.randn(2, 6, 50), torch.randn(2, 4, 1)
    want = mlp(torch.cat([x, const.expand(-1, -1, 50)], dim=1))
    torch.testing.assert_close(_mlp1d_const(mlp, x, const), want, atol=1e-6, rtol=1e-5)


def test_shipped_network_improves_on_its_own_fitted_template_on_an_unseen_spine():
    """The shipped weights (weights/completion.pt) on the ray-cast partials of one held-out
    spine: the network's completion must beat the template it deforms
    (:meth:`ShapeCompleter.fit_template` of its resampled input; held out over 10 spines
    the network scores CD 4.68 against 7.68 for the full mean shape). A corrupt, stale or
    mis-templated checkpoint fails this."""
    net = ShapeCompleter.pretrained()
    ds = PairDataset(D.TEST_SEEDS[:1], views=1, progress=False)
    cd_net, cd_tpl = [], []
    for i in range(len(ds)):
        partial, truth = ds.world(i, "partial"), ds.world(i, "complete")
        level = D.LEVELS[int(ds.data["level"][i])]
        norm = M.Normalization(ds.data["center_m"][i], float(ds.data["scale_per_m"][i]))
        completed = net.complete(partial, level)
        placed = net.fit_template(resample(partial, net.n_in), level)
        cd_net.append(M.level_metrics(completed, truth, norm, emd=False)["cd"])
        cd_tpl.append(M.level_metrics(placed, truth, norm, emd=False)["cd"])
    assert len(cd_net) == 5
    assert np.mean(cd_net) < 0.85 * np.mean(cd_tpl), (cd_net, cd_tpl)
    assert np.median(cd_net) < 8.0, cd_net
