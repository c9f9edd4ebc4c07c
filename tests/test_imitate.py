"""Behaviour cloning of the rollout teacher (agents.imitate): targets, regret, the fit
on demos whose best entry is known, and the command end to end."""

import json

import numpy as np
import pytest
import torch
from stable_baselines3 import PPO

from agents import imitate
from agents.evaluate import POLICY_FILE


def _demos(n: int, best: int, seed: int = 0, k: int = 8) -> dict[str, np.ndarray]:
    """``n`` decisions of 6 patients on random observations of the env's shapes, entry
    ``best`` finishing at CD 5 and every other at 9 (the stop untried)."""
    rng = np.random.default_rng(seed)
    tried = np.full((n, k), 9.0)
    tried[:, best] = 5.0
    tried[:, -1] = np.inf
    return {"maps": rng.integers(0, 255, (n, 4, 96, 48), dtype=np.uint8),
            "vector": rng.uniform(-1, 1, (n, 22)).astype(np.float32),
            "action": np.full(n, best), "tried": tried,
            "patient": np.array([f"p{i % 6}" for i in range(n)])}


def test_soft_targets_favour_the_best_entry_and_never_an_untried_one():
    tried = np.array([[6.0, 5.0, 5.3, np.inf]])
    t = imitate.soft_targets(tried, tau=0.3)
    assert torch.isclose(t.sum(), torch.tensor(1.0))
    assert int(t.argmax()) == 1 and float(t[0, 3]) == 0.0
    assert float(t[0, 2]) == pytest.approx(float(t[0, 1]) * np.exp(-1.0), rel=1e-5)
    assert float(imitate.soft_targets(tried, tau=0.01)[0, 1]) == pytest.approx(1.0)


def test_regret_is_the_picked_entrys_cd_over_the_best_capped():
    tried = np.array([[6.0, 5.0, np.inf], [4.0, 7.0, 8.0]])
    logits = torch.tensor([[0.0, 0.0, 9.0], [0.0, 3.0, 0.0]])
    assert imitate.regret(logits, tried) == pytest.approx((100.0 + 3.0) / 2)


def test_fit_learns_the_teachers_entry_and_keeps_the_best_held_out_epoch():
    model = PPO.load(POLICY_FILE, device="cpu")
    demos = _demos(60, best=3)
    cfg = imitate.ImitateConfig(demos="x", epochs=30, eval_every=10)
    report = imitate.fit(model, demos, cfg)
    held = report["history"][0]["held_out"]
    kept = next(h for h in report["history"] if h["epoch"] == report["kept_epoch"])
    assert kept["held_out"]["regret"] == report["kept_held_out_regret"] < held["regret"]
    assert report["kept_epoch"] > 0 and len(report["held_out_patients"]) == 1
    obs, _ = model.policy.obs_to_tensor({"maps": demos["maps"][:10],
                                         "vector": demos["vector"][:10]})
    with torch.no_grad():
        picks = model.policy.get_distribution(obs).distribution.logits.argmax(1)
    assert (picks == 3).float().mean() > 0.8


def test_command_writes_the_policy_with_its_sidecar_and_names_bad_input(tmp_path):
    demo = tmp_path / "d.npz"
    np.savez(demo, **_demos(24, best=2))
    out = tmp_path / "run"
    report = imitate.main(["--demos", str(demo), "--out", str(out), "--epochs", "2",
                           "--eval-every", "1"])
    side = json.loads((out / "policy.json").read_text())
    assert side["actions"] == "menu" and side["imitation"]["decisions"] == 24
    assert side["command"].startswith("python -m agents.imitate --demos")
    assert report["decisions"] == 24 and (out / "imitate.json").is_file()
    assert PPO.load(out / "policy.zip", device="cpu").action_space.n == 8
    assert not list(out.glob("*.tmp"))
    with pytest.raises(SystemExit):
        imitate.main(["--demos", str(tmp_path / "none.npz"), "--out", str(out)])
    with pytest.raises(SystemExit):
        imitate.main(["--demos", str(demo), "--tau", "0", "--out", str(out)])
    bad = tmp_path / "bad.npz"
    np.savez(bad, maps=np.zeros((1, 4, 96, 48), np.uint8))
    with pytest.raises(ValueError, match="no \\['vector'"):
        imitate.load_demos([str(bad)])
