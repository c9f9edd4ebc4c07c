"""U-Net, BoneSegmenter (predict, weights), segmentation metrics and training data."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from envs.core.io import WeightsError
from perception.segmentation import (
    REBUILD_COMMAND,
    WEIGHTS_FILE,
    BoneSegmenter,
    dice_bce_loss,
    dice_score,
    mean_surface_distance,
)
from perception.train import data
from perception.train.common import cached_arrays, load_state, save_state
from perception.unet import UNet

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_unet_shapes_and_size():
    net = UNet(base=8, levels=4).eval()
    with torch.no_grad():
        out = net(torch.rand(2, 1, 64, 96))
    assert out.shape == (2, 1, 64, 96)
    assert len(net.down) == 4 and len(net.dec) == 4  # four encoder/decoder levels
    n_params = sum(p.numel() for p in net.parameters())
    assert n_params * 4 < 4e6  # a checkpoint of a few MB at most
    with pytest.raises(ValueError, match="base"):
        UNet(base=0)


def test_fused_inference_matches_the_trained_network():
    torch.manual_seed(0)
    net = UNet(base=4)
    for m in net.modules():
        if isinstance(m, torch.nn.BatchNorm2d):  # non-trivial statistics to fold
            m.running_mean.uniform_(-0.5, 0.5)
            m.running_var.uniform_(0.5, 2.0)
            m.weight.data.uniform_(0.5, 1.5)
            m.bias.data.uniform_(-0.2, 0.2)
    net.eval()
    x = torch.rand(2, 1, 32, 48)
    with torch.no_grad():
        torch.testing.assert_close(net.fused()(x), net(x), atol=1e-4, rtol=1e-4)
    assert net.training is False and isinstance(net.down[0][1], torch.nn.BatchNorm2d)


def test_predict_any_frame_size_and_bad_input():
    seg = BoneSegmenter(UNet(base=4), device="cpu")
    frames = np.random.default_rng(0).integers(0, 256, (3, 100, 70), dtype=np.uint8)
    masks = seg.predict(frames)
    assert masks.shape == (3, 100, 70) and masks.dtype == bool
    assert seg.predict(frames[0]).shape == (1, 100, 70)
    with pytest.raises(ValueError, match="uint8"):
        seg.predict(frames.astype(np.float32))
    with pytest.raises(ValueError, match="shape"):
        seg.predict(frames[None])
    with pytest.raises(ValueError, match="threshold"):
        BoneSegmenter(threshold=1.5)


def test_batches_agree_with_single_frames():
    seg = BoneSegmenter(UNet(base=4), batch_size=2, device="cpu")
    frames = np.random.default_rng(1).integers(0, 256, (5, 32, 32), dtype=np.uint8)
    p = seg.predict_proba(frames)
    np.testing.assert_allclose(p[3], seg.predict_proba(frames[3])[0], atol=1e-5)


def test_save_and_pretrained_roundtrip(tmp_path):
    seg = BoneSegmenter(UNet(base=4), threshold=0.4, device="cpu")
    path = tmp_path / "unet.pt"
    seg.save(path)
    back = BoneSegmenter.pretrained(path, device="cpu")
    assert back.threshold == pytest.approx(0.4)
    frames = np.random.default_rng(2).integers(0, 256, (2, 48, 48), dtype=np.uint8)
    np.testing.assert_allclose(back.predict_proba(frames), seg.predict_proba(frames), atol=1e-6)


def test_missing_and_corrupt_weights_name_file_and_command(tmp_path):
    missing = tmp_path / "none.pt"
    with pytest.raises(WeightsError, match="none.pt") as err:
        BoneSegmenter.pretrained(missing)
    assert REBUILD_COMMAND in str(err.value)
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(b"\x00not a checkpoint")
    with pytest.raises(WeightsError, match="corrupt.pt.*corrupt") as err:
        BoneSegmenter.pretrained(corrupt)
    assert REBUILD_COMMAND in str(err.value)
    wrong = tmp_path / "wrong.pt"
    torch.save({"config": {"base": 4}, "state_dict": {"x": torch.zeros(1)}}, wrong)
    with pytest.raises(WeightsError, match="wrong.pt"):
        BoneSegmenter.pretrained(wrong)


def test_shipped_weights_load_or_say_how_to_rebuild():
    if WEIGHTS_FILE.exists():
        seg = BoneSegmenter.pretrained(device="cpu")
        assert seg.predict(np.zeros((1, 64, 64), np.uint8)).shape == (1, 64, 64)
    else:
        with pytest.raises(WeightsError, match=REBUILD_COMMAND):
            BoneSegmenter.pretrained()


def test_metrics_on_known_masks():
    a = np.zeros((40, 40), bool)
    a[10:13, 5:35] = True
    assert dice_score(a, a) == 1.0
    assert mean_surface_distance(a, a) == 0.0
    b = np.roll(a, 2, axis=0)  # 2 rows deeper
    assert dice_score(a, b) == pytest.approx(2 * 30 / 180)
    msd = mean_surface_distance(a, b, spacing=(5e-4, 5e-4))
    assert 0.4e-3 < msd < 0.7e-3  # edges move 2 rows (1 mm); a's bottom meets b's top
    assert mean_surface_distance(a, np.zeros_like(a)) == float("inf")
    assert dice_score(np.zeros_like(a), np.zeros_like(a)) == 1.0
    with pytest.raises(ValueError, match="shapes"):
        dice_score(a, a[:5])


def test_loss_prefers_the_truth():
    target = torch.zeros(1, 1, 16, 16)
    target[..., 5:7, :] = 1
    good = (target * 2 - 1) * 8
    assert dice_bce_loss(good, target) < 0.05 < dice_bce_loss(-good, target)


def test_synthetic_frames_and_augmentation():
    rng = np.random.default_rng(0)
    im, m = data.synthetic_frames(rng, 4, 64, 80)
    assert im.shape == m.shape == (4, 64, 80) and im.dtype == np.uint8 and m.any()
    # Bone pixels are the brightest structures on average.
    assert im[m].mean() > im[~m].mean() + 40
    ai, am = data.augment_frames(im, m, rng)
    assert ai.shape == im.shape and am.sum() == m.sum()
    ci, cm = data.random_crops(im, m, 32, rng)
    assert ci.shape == cm.shape == (4, 32, 32)


@pytest.mark.slow
def test_a_few_training_steps_lower_the_loss():
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    im, m = data.synthetic_frames(rng, 4, 32, 32)
    x = torch.from_numpy(im).float()[:, None] / 255
    y = torch.from_numpy(m).float()[:, None]
    net = UNet(base=4)
    opt = torch.optim.Adam(net.parameters(), lr=1e-2)
    losses = []
    for _ in range(25):
        loss = dice_bce_loss(net(x), y)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert np.mean(losses[-5:]) < 0.85 * np.mean(losses[:5])


def test_training_state_resumes_and_cache_heals(tmp_path):
    net = UNet(base=2, levels=2)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    rng = np.random.default_rng(5)
    rng.random(3)
    key = {"lr": "0.001"}
    path = tmp_path / "state.pt"
    save_state(path, net, opt, 17, rng, key, {"train_time_s": 1.5})
    expected_next = np.random.default_rng(5)
    expected_next.random(3)
    net2 = UNet(base=2, levels=2)
    opt2 = torch.optim.Adam(net2.parameters(), lr=1e-3)
    rng2 = np.random.default_rng(0)
    step, extra = load_state(path, net2, opt2, rng2, key)
    assert step == 17 and extra["train_time_s"] == 1.5
    assert rng2.random() == expected_next.random()
    for a, b in zip(net.state_dict().values(), net2.state_dict().values(), strict=True):
        torch.testing.assert_close(a, b)
    assert load_state(path, net2, opt2, rng2, {"lr": "0.01"}) == (0, {})  # other settings

    npz = tmp_path / "c.npz"
    made = []
    make = lambda: made.append(1) or {"a": np.arange(3)}
    assert cached_arrays(npz, make)["a"].tolist() == [0, 1, 2]
    assert cached_arrays(npz, make)["a"].tolist() == [0, 1, 2] and len(made) == 1
    npz.write_bytes(b"broken")
    assert cached_arrays(npz, make)["a"].tolist() == [0, 1, 2] and len(made) == 2


def test_train_segmentation_end_to_end_then_eval_only_adds_to_the_manifest(tmp_path,
                                                                           monkeypatch):
    """A tiny run on procedural frames writes weights and a manifest entry; --eval-only
    scores those weights on the same held-out frames (the same Dice) and records it
    under the world version, keeping the training entry."""
    import json

    from envs.core import io as io_utils
    from perception.train import segmentation as train_seg
    from perception.train.common import world_tag

    monkeypatch.setenv("ROBOUS_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr(io_utils, "MANIFEST", tmp_path / "manifest.json")
    out = tmp_path / "bone_unet.pt"
    common = ["--source", "synthetic", "--train-patients", "1", "--val-patients", "1",
              "--frames-per-patient", "4", "--crop", "32", "--out", str(out),
              "--figure", str(tmp_path / "heldout.png")]
    report = train_seg.main([*common, "--steps", "2", "--batch", "2"])
    entry = json.loads((tmp_path / "manifest.json").read_text())["bone_unet"]
    assert out.is_file() and entry["steps_done"] == 2 and "rescored" not in entry
    scores = train_seg.main([*common, "--eval-only"])
    assert scores["dice_pooled"] == pytest.approx(report["held_out"]["dice_pooled"], abs=1e-6)
    after = json.loads((tmp_path / "manifest.json").read_text())["bone_unet"]
    assert after["held_out"] == entry["held_out"] and after["created"] == entry["created"]
    assert "--eval-only" in after["rescored"][world_tag()]["command"]
    assert not list(tmp_path.glob("*.tmp"))
