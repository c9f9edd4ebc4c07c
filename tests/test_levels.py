"""PointNet levels, per-level crops, and the labelled-cloud data chain."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import trimesh

from envs.core import io as io_utils
from envs.core.io import WeightsError
from envs.world.level_truth import LevelOracle
from perception.levels import (
    N_CLASSES,
    REBUILD_COMMAND,
    SACRUM,
    WEIGHTS_FILE,
    LevelClassifier,
    level_crops,
    lumbar_labels,
    normalize_points,
)
from perception.pointnet import PointNetSeg
from perception.train import data
from perception.train import levels as train_levels
from perception.train.common import init_provenance, world_tag
from perception.train.levels import parse_args, split_sources

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_pointnet_is_per_point_and_order_equivariant():
    net = PointNetSeg(n_classes=6).eval()
    x = torch.randn(2, 300, 3)
    perm = torch.randperm(300)
    with torch.no_grad():
        a = net(x)
        b = net(x[:, perm])
    assert a.shape == (2, 300, 6)
    torch.testing.assert_close(a[:, perm], b, atol=1e-5, rtol=1e-5)
    assert sum(p.numel() for p in net.parameters()) * 4 < 4e6


def test_classifier_predict_and_bad_input():
    clf = LevelClassifier(device="cpu")
    pts = np.random.default_rng(0).normal(0, 0.03, (500, 3)) + [0, 0, 0.12]
    lab_ = clf.predict(pts)
    assert lab_.shape == (500,) and lab_.dtype == np.int64
    assert lab_.min() >= 0 and lab_.max() <= 5
    assert clf.predict(np.zeros((0, 3))).shape == (0,)
    with pytest.raises(ValueError, match="NaN"):
        clf.predict(np.full((4, 3), np.nan))
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        clf.predict(pts[:, :2])
    # Translation does not change the input the network sees.
    np.testing.assert_allclose(normalize_points(pts), normalize_points(pts + [0.3, -0.1, 0.02]),
                               atol=1e-5)


def test_weights_roundtrip_and_errors(tmp_path):
    clf = LevelClassifier(device="cpu")
    path = tmp_path / "lv.pt"
    clf.save(path)
    pts = np.random.default_rng(1).normal(0, 0.03, (256, 3))
    back = LevelClassifier.pretrained(path, device="cpu")
    np.testing.assert_allclose(back.predict_proba(pts), clf.predict_proba(pts), atol=1e-6)
    with pytest.raises(WeightsError, match="missing.pt") as err:
        LevelClassifier.pretrained(tmp_path / "missing.pt")
    assert REBUILD_COMMAND in str(err.value)
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"garbage")
    with pytest.raises(WeightsError, match=REBUILD_COMMAND):
        LevelClassifier.pretrained(bad)
    if WEIGHTS_FILE.exists():
        assert LevelClassifier.pretrained(device="cpu").predict(pts).shape == (256,)
    else:
        with pytest.raises(WeightsError, match=REBUILD_COMMAND):
            LevelClassifier.pretrained()


def test_level_crops_keep_neighbour_context(block_y_centres):
    rng = np.random.default_rng(0)
    pts, labels = [], []
    for k, yc in enumerate(block_y_centres.values(), start=1):
        p = rng.uniform([-0.02, yc - 0.0125, 0.12], [0.02, yc + 0.0125, 0.14], (400, 3))
        pts.append(p)
        labels.append(np.full(400, k))
    pts, labels = np.concatenate(pts), np.concatenate(labels)
    crops = level_crops(pts, labels, margin_m=0.005, quantile=0.0)
    assert sorted(crops) == [1, 2, 3, 4, 5]
    c3 = crops[3]
    assert c3.n_level == 400
    own = set(np.nonzero(labels == 3)[0].tolist())
    idx = set(c3.indices.tolist())
    assert own <= idx
    neighbours = labels[c3.indices]
    assert set(np.unique(neighbours).tolist()) == {2, 3, 4}  # parts of both neighbours
    inside = np.all((pts[c3.indices] >= c3.box_min_m) & (pts[c3.indices] <= c3.box_max_m), 1)
    assert inside.all()
    assert c3.box_max_m[1] - c3.box_min_m[1] == pytest.approx(0.025 + 0.01, abs=1e-3)
    # A level with too few points is left out; bad input is named.
    labels2 = labels.copy()
    labels2[labels2 == 5] = 0
    assert 5 not in level_crops(pts, labels2)
    with pytest.raises(ValueError, match="labels"):
        level_crops(pts, labels[:-1])
    with pytest.raises(ValueError, match="margin_m"):
        level_crops(pts, labels, margin_m=-1.0)


def test_point_classes_from_phantom_labels(level_blocks_phantom, block_y_centres):
    ph = level_blocks_phantom
    x0 = 0.0
    on_l2 = [x0, block_y_centres["L2"], 0.1365]  # just above the block's top surface
    on_s = [0.0, -0.08, 0.1305]
    far = [0.0, 0.0, 0.16]
    cls = data.point_classes(ph, np.array([on_l2, on_s, far]))
    assert cls.tolist() == [2, SACRUM, 0]  # the sacrum is a class of its own


def test_predict_folds_the_sacrum_into_other_and_keeps_the_levels():
    assert lumbar_labels(np.array([0, 1, 3, 5, SACRUM])).tolist() == [0, 1, 3, 5, 0]
    clf = LevelClassifier(device="cpu")
    assert clf.n_classes == N_CLASSES == 7
    pts = np.random.default_rng(2).normal(0, 0.04, (800, 3))
    classes = clf.predict_classes(pts)
    np.testing.assert_array_equal(clf.predict(pts), lumbar_labels(classes))
    np.testing.assert_array_equal(clf.predict_many([pts, pts[:300]])[1], clf.predict(pts[:300]))


def test_with_classes_adds_outputs_without_changing_the_argmax():
    """Weights from before the sacrum class (6 outputs) get a 7th, a copy of "other":
    the predictions stay what they were until training separates the two."""
    torch.manual_seed(0)
    net = PointNetSeg(n_classes=6).eval()
    x = torch.randn(2, 400, 3)
    with torch.no_grad():
        before = net(x)
        after = net.with_classes(7, copy_from=0)(x)
    assert after.shape == (2, 400, 7) and net.config["n_classes"] == 7
    torch.testing.assert_close(after[..., :6], before, rtol=0, atol=0)
    torch.testing.assert_close(after[..., 6], before[..., 0], rtol=0, atol=0)
    np.testing.assert_array_equal(after.argmax(-1).numpy(), before.argmax(-1).numpy())
    with pytest.raises(ValueError, match="n_classes"):
        net.with_classes(5)


def test_level_shift_counts_levels_called_by_the_wrong_name():
    """A cloud counted from the wrong end (L2..L5 called L1..L4, the sacrum L5) has
    every judged level misassigned; a few stray points or a thin level do not count."""
    cls = np.repeat([2, 3, 4, 5, SACRUM], 200)
    shifted = np.repeat([1, 2, 3, 4, 5], 200)
    assert train_levels.level_shift(cls, shifted) == (4, 4)
    right = cls.copy()
    right[::7] = 1  # stray votes
    assert train_levels.level_shift(cls, right) == (4, 0)
    assert train_levels.level_shift(cls[:90], shifted[:90]) == (0, 0)  # under 100 points


def test_cranial_cut_only_where_the_sacrum_anchors_the_count():
    """Training cuts the top off clouds that show the sacrum, never off the others."""
    rng = np.random.default_rng(0)
    y = np.linspace(-0.1, 0.1, 1000)
    pts = np.column_stack([np.zeros(1000), y, np.zeros(1000)])
    bare = np.repeat([1, 2, 3, 4, 5], 200)
    anchored = np.repeat([2, 3, 4, 5, SACRUM], 200)
    for cls, cut in ((bare, False), (anchored, True)):
        seen = set()
        for _ in range(20):
            xb, _ = train_levels.batch_tensors([(pts, cls)], [0], 1000, rng, True,
                                               cranial_cut=1.0)
            span = float(xb[0, :, 1].max() - xb[0, :, 1].min())  # 2.0 units uncut
            seen.add(span < 1.95)
        assert seen == ({True} if cut else {False})



def test_sweep_and_freehand_poses_sit_on_the_skin(level_blocks_phantom):
    ph = level_blocks_phantom
    rng = np.random.default_rng(0)
    for pattern in data.SWEEP_PATTERNS:
        T = data.sweep_poses(ph, pattern, rng)
        R = T[:, :3, :3]
        np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape),
                                   atol=1e-9)
        assert np.all(np.linalg.det(R) > 0)
        assert np.all(T[:, 2, 2] < -0.9)  # beam points down into the back
        assert np.all(np.abs(T[:, 2, 3] - 0.168) < 0.004)  # face on the skin, pressed in
        assert np.all(np.abs(T[:, 0, 0]) > 0.9)  # array transverse
    xs = data.sweep_poses(ph, "zigzag", rng)[:, 0, 3]
    assert xs.min() < -0.02 and xs.max() > 0.02
    F = data.freehand_poses(ph, rng, 200)
    assert F.shape == (200, 4, 4)
    tilt = np.arccos(-F[:, 2, 2])
    assert tilt.max() <= 0.35 + 1e-9 and tilt.std() > 0.05
    with pytest.raises(ValueError, match="pattern"):
        data.sweep_poses(ph, "spiral", rng)


def test_augment_cloud_is_a_rigid_pose_change_plus_jitter():
    rng = np.random.default_rng(0)
    pts = rng.normal(0, 0.03, (1000, 3))
    out, keep = data.augment_cloud(pts, rng, jitter_m=0.0, drop_frac=0.0)
    assert len(keep) == 1000
    d_in = np.linalg.norm(pts[keep][:10, None] - pts[keep][None, :10], axis=-1)
    d_out = np.linalg.norm(out[:10, None] - out[None, :10], axis=-1)
    np.testing.assert_allclose(d_in, d_out, atol=1e-12)


def test_augment_cloud_cuts_the_cranial_end():
    """With the cut: the kept points are the input's lowest (world y), at least 10 mm
    below its top, and ``keep`` indexes them (a rigid pose of exactly those)."""
    rng = np.random.default_rng(1)
    pts = np.column_stack([rng.normal(0, 0.02, 3000), rng.uniform(-0.1, 0.1, 3000),
                           rng.normal(0, 0.01, 3000)])
    for _ in range(5):
        out, keep = data.augment_cloud(pts, rng, jitter_m=0.0, drop_frac=0.0,
                                       cranial_cut_p=1.0)
        assert 1000 <= len(keep) < 3000
        assert pts[keep, 1].max() <= pts[:, 1].max() - 0.01 + 1e-12
        assert not np.any(pts[np.setdiff1d(np.arange(3000), keep), 1] < pts[keep, 1].max())
        d_in = np.linalg.norm(pts[keep][:10, None] - pts[keep][None, :10], axis=-1)
        d_out = np.linalg.norm(out[:10, None] - out[None, :10], axis=-1)
        np.testing.assert_allclose(d_in, d_out, atol=1e-12)


@pytest.mark.slow
def test_full_chain_on_a_block_phantom(level_blocks_phantom):
    """Simulated sweep -> true masks -> compounding -> points: labelled, on the bone."""
    ph = level_blocks_phantom
    pts, cls = data.chain_sample(ph, "linear", np.random.default_rng(0), n_points=1024)
    assert len(pts) == 1024
    assert set(np.unique(cls).tolist()) >= {1, 2, 3, 4, 5}
    assert np.mean(cls > 0) > 0.8  # most points lie on a lumbar block
    # Points sit on the blocks' top surfaces (within the voxel and mask thickness).
    top = 0.135 + 0.003 * np.cos(40 * pts[:, 0])
    on_top = cls > 0
    assert np.median(np.abs(pts[on_top, 2] - top[on_top])) < 2e-3


def test_env_samples_are_the_envs_clouds_step_by_step(make_tiny_env):
    """One labelled cloud per env step; a first fan reaches above the Linear start."""
    env = make_tiny_env(protocol="linear", protocol_budget=1.0, max_steps=8,
                        uncertainty_samples=0)
    clouds = data.env_samples(0, np.random.default_rng(1), ("linear", "linear_fan"),
                              n_points=512, env=env)
    steps = len(env.scripted_actions("linear"))
    assert 2 * (steps - 1) <= len(clouds) <= 2 * steps
    # the Linear episode gives one cloud per scripted step, then the fan's episode
    # (which can end a step sooner: its fan spends path)
    lin, fan = clouds[0][0], clouds[steps][0]
    assert fan[:, 1].max() > lin[:, 1].max() + 5e-3  # the fan images cranial of the probe
    for pts, cls in clouds:
        assert pts.shape == (len(cls), 3) and len(pts) <= 512
        assert np.mean(cls > 0) > 0.6  # on lumbar bone, as the voxel labels say
        # The voxel labels agree with the env's own oracle (nearest mesh) on the levels.
        ref = env.patient.nearest_levels(pts)
        both = (cls > 0) & (ref > 0)
        assert np.mean(cls[both] == ref[both]) > 0.9
    with pytest.raises(ValueError, match="spiral"):
        data.env_samples(0, np.random.default_rng(1), ("spiral",), env=env)


def test_linear_caudal_scan_goes_on_past_the_end_point(make_tiny_env):
    """The ``linear_caudal`` scan is Linear and then its extra caudal segments."""
    env = make_tiny_env(protocol="linear", protocol_budget=data.CAUDAL_BUDGET, max_steps=16,
                        uncertainty_samples=0)
    lin = data.env_samples(0, np.random.default_rng(1), ("linear",), n_points=512, env=env)
    ext = data.env_samples(0, np.random.default_rng(1), ("linear_caudal",), n_points=512,
                           env=env)
    assert len(ext) == len(lin) + data.CAUDAL_EXTRA_SEGMENTS
    assert env.xy[1] < env.end_xy[1] - 0.03  # the probe ended past Linear's end point
    assert ext[-1][0][:, 1].min() < lin[-1][0][:, 1].min() - 0.01


def test_training_sources_combine_and_bad_names_are_named():
    assert split_sources("mixed") == ("chain", "raycast")
    assert split_sources("chain+env") == ("chain", "env")
    assert split_sources("env_sacrum_learned+env") == ("env_sacrum_learned", "env")
    with pytest.raises(ValueError, match="'chain_learned'"):
        split_sources("chain_learned")
    with pytest.raises(ValueError, match="'spline'"):
        split_sources("chain+spline")
    with pytest.raises(ValueError, match="twice"):
        split_sources("env+env")
    assert parse_args(["--source", "chain+env"]).eval_source == "chain+env"
    with pytest.raises(ValueError, match="--init"):
        parse_args(["--init", "weights/nope.pt"])
    for bad in ("0", "-1", "nan"):
        with pytest.raises(ValueError, match="--sacrum-weight"):
            parse_args(["--sacrum-weight", bad])


def test_sacrum_weight_scales_only_the_sacrum_term_of_the_loss():
    w = train_levels.class_weights(3.0)
    assert w[train_levels.SACRUM] == 3.0 and float(w.sum()) == len(w) + 2.0
    logits = torch.randn(40, len(w))
    target = torch.arange(40) % len(w)
    per = torch.nn.functional.cross_entropy(logits, target, reduction="none")
    manual = (per * w[target]).sum() / w[target].sum()  # torch's weighted mean
    got = torch.nn.functional.cross_entropy(logits, target, weight=w)
    assert torch.isclose(got, manual)
    assert torch.equal(train_levels.class_weights(), torch.ones(len(w)))


def test_train_levels_end_to_end_then_eval_only_adds_to_the_manifest(tmp_path, monkeypatch):
    """A tiny run on toy ray casts writes weights and a manifest entry; --eval-only
    scores those weights again and adds the scores to the same entry, under the world
    version they were measured on."""
    monkeypatch.setenv("ROBOUS_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr(io_utils, "MANIFEST", tmp_path / "manifest.json")
    out = tmp_path / "level_pointnet.pt"
    common = ["--source", "toy_raycast", "--train-patients", "2", "--val-patients", "1",
              "--sweeps-per-pattern", "1", "--n-points", "256", "--out", str(out)]
    report = train_levels.main([*common, "--steps", "3", "--batch", "2"])
    assert out.is_file() and report["steps_done"] == 3
    entry = json.loads((tmp_path / "manifest.json").read_text())["level_pointnet"]
    assert entry["file"] == out.name and "held_out_by_source" not in entry
    scores = train_levels.main([*common, "--eval-only", "--eval-source", "toy_raycast"])
    after = json.loads((tmp_path / "manifest.json").read_text())["level_pointnet"]
    rescored = after["rescored"][world_tag()]
    assert rescored["scores"]["toy_raycast"]["accuracy"] == pytest.approx(
        scores["toy_raycast"]["accuracy"])
    assert after["created"] == entry["created"] and "--eval-only" in rescored["command"]
    assert not list(tmp_path.glob("*.tmp"))


def test_init_provenance_names_the_shipped_run_it_fine_tunes(tmp_path, monkeypatch):
    weights = tmp_path / "net.pt"
    weights.write_bytes(b"x")
    monkeypatch.setattr(io_utils, "MANIFEST", tmp_path / "manifest.json")
    (tmp_path / "manifest.json").write_text(json.dumps(
        {"net": {"command": "python -m x --steps 5", "steps_done": 5, "held_out": {"a": 1},
                 "created": "then"}}))
    assert init_provenance(str(weights), weights, "net") == {
        "command": "python -m x --steps 5", "steps_done": 5, "held_out": {"a": 1}}
    assert init_provenance("", weights, "net") is None
    assert init_provenance(str(tmp_path / "other.pt"), weights, "net") is None


def test_level_oracle_bones_name_the_nearest_vertebra():
    meshes = {"L1": trimesh.creation.box([0.03, 0.02, 0.02]),
              "S": trimesh.creation.icosphere(2, radius=0.012),
              "T12": trimesh.creation.box([0.03, 0.02, 0.02])}
    meshes["S"].apply_translation([0.0, -0.05, 0.0])
    meshes["T12"].apply_translation([0.0, 0.05, 0.0])
    oracle = LevelOracle(meshes, samples=600)
    pts = np.array([[0.0, 0.0, 0.0105], [0.0, -0.05, 0.0125], [0.0, 0.05, -0.0105],
                    [0.0, 0.0, 0.05]])
    assert oracle.bones(pts).tolist() == [20, 26, 19, 0]  # VerSe: L1, sacrum, T12, none
    assert oracle.predict(pts).tolist() == [1, 0, 0, 0]
    assert oracle.bones(pts, max_dist_m=1e-4).tolist() == [0, 0, 0, 0]


def test_level_oracle_lookup_matches_brute_force_nearest_sample():
    """The voxel lookup in front of the k-d tree gives the brute-force answer, cold and
    warm, next to level boundaries (2 mm gaps), beyond the limit and outside its box."""
    meshes = {"L1": trimesh.creation.box([0.03, 0.02, 0.02]),
              "L2": trimesh.creation.box([0.03, 0.02, 0.02]),
              "S": trimesh.creation.icosphere(2, radius=0.012)}
    meshes["L2"].apply_translation([0.0, 0.022, 0.0])
    meshes["S"].apply_translation([0.0, 0.049, 0.0])
    oracle = LevelOracle(meshes, samples=600)
    samples, levels = oracle.tree.data, oracle.sample_levels
    rng = np.random.default_rng(1)
    pts = np.concatenate([samples[rng.integers(0, len(samples), 3000)]
                          + rng.normal(0.0, 0.003, (3000, 3)),
                          rng.uniform([-0.03, -0.03, -0.03], [0.03, 0.08, 0.03], (1000, 3)),
                          [[0.0, 0.0, 1.0], [5.0, -5.0, 0.0]]])

    def brute(p, limit):
        d2 = ((p[:, None, :] - samples[None]) ** 2).sum(-1)
        nn = d2.argmin(1)
        return np.where(np.sqrt(d2[np.arange(len(p)), nn]) <= limit, levels[nn], 0)

    want = brute(pts, oracle.max_dist_m)
    assert set(np.unique(want)) == {0, 1, 2}
    for _ in range(2):  # the first call fills the table, the second reads it
        got = oracle.predict(pts)
        assert got.dtype == np.int64
        np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(oracle.predict(pts, 0.002), brute(pts, 0.002))
    np.testing.assert_array_equal(oracle.predict(pts[::-1][:7]), want[::-1][:7])
    table = oracle._lookup.state
    assert (table >= 0).sum() > 0 and (table == -1).sum() > 0  # both kinds of voxel
    assert oracle.predict(np.zeros((0, 3))).shape == (0,)


def test_learned_clouds_are_cached_per_unet_weights(tmp_path, monkeypatch):
    """Clouds made from the U-Net's masks are keyed by its weights: a retrained U-Net
    makes new clouds; the oracle-mask sources do not depend on it."""
    w = tmp_path / "unet.pt"
    monkeypatch.setattr(train_levels, "SEGMENTER_WEIGHTS", w)
    w.write_bytes(b"one")
    first = train_levels._unet_tag("env_varied_learned")
    assert first.startswith("_unet") and train_levels._unet_tag("chain_unet") == first
    assert train_levels._unet_tag("env_varied") == "" == train_levels._unet_tag("chain")
    w.write_bytes(b"two")
    assert train_levels._unet_tag("env_varied_learned") != first
