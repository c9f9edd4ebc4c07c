"""agents.reserve.EndReserve: a policy shielded so that the path left always reaches
the end point. World x-y metres; actions in the env's units (max_step_m per unit)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from agents.reserve import EndReserve
from envs.sweep.config import DEFAULT_MAX_TILT_RAD, SweepConfig
from envs.sweep.menu import menu_actions


class Fixed:
    """A policy that always proposes ``action``."""

    def __init__(self, action):
        self.action = np.asarray(action, dtype=np.float32)

    def predict(self, observation, deterministic=True):
        return self.action.copy(), None


def _env(xy, end, budget, path=0.0):
    env = SimpleNamespace(config=SweepConfig(), xy=np.asarray(xy, float),
                          end_xy=np.asarray(end, float), budget_m=budget, path_m=path)
    env.unwrapped = env
    return env


CRANIAL_10 = [0.0, 0.25, -1.0, -1.0, 0.0]  # 10 mm cranial (max_step_m 0.04)


def test_a_move_that_leaves_too_little_path_turns_caudal():
    env = _env([0.01, 0.05], [0.0, -0.05], budget=0.105)  # 100 mm above the end, 105 left
    sh = EndReserve(Fixed(CRANIAL_10), env)  # no menu: a straight caudal step
    a, _ = sh.predict({})
    step = env.config.max_step_m
    assert sh.overrides == 1
    assert a[0] == 0.0 and a[1] * step == pytest.approx(-step)  # a full step down
    assert a[3] < env.config.stop_threshold and a[4] == 0.0
    assert a[2] == -1.0  # the proposed orientation kept
    # near the end's height the step shrinks to what is left
    env.xy, env.path_m = np.array([0.01, -0.04]), 0.095
    a, _ = sh.predict({})
    assert a[1] * step == pytest.approx(-0.01, abs=1e-6)


def test_a_menu_policy_is_overridden_by_its_own_longest_fitting_caudal_move():
    policy = Fixed(CRANIAL_10)
    policy.table = menu_actions(0.04, DEFAULT_MAX_TILT_RAD)
    env = _env([0.0, 0.05], [0.0, -0.05], budget=0.105)
    sh = EndReserve(policy, env)
    a, _ = sh.predict({})
    assert a[1] * 0.04 == pytest.approx(-0.04)  # the menu's 40 mm caudal move
    env.xy, env.path_m = np.array([0.0, -0.015]), 0.07  # 35 mm to the end's height
    a, _ = sh.predict({})
    assert a[1] * 0.04 == pytest.approx(-0.02)  # 40 does not fit, 20 does


def test_moves_with_path_to_spare_fans_and_stops_pass_unchanged():
    env = _env([0.0, 0.05], [0.0, -0.05], budget=0.2)
    sh = EndReserve(Fixed(CRANIAL_10), env)
    assert np.array_equal(sh.predict({})[0], np.float32(CRANIAL_10))
    stop = [0.0, 0.0, 1.0, 1.0, 0.0]
    tight = _env([0.0, 0.05], [0.0, -0.05], budget=0.05)  # short of the end already
    assert np.array_equal(EndReserve(Fixed(stop), tight).predict({})[0], np.float32(stop))
    # a fan before a caudal move costs only the millimetres its face slides
    fan_then_caudal = [0.0, -1.0, -1.0, -1.0, 1.0]
    exact = _env([0.0, 0.05], [0.0, -0.05], budget=0.1)
    assert np.array_equal(EndReserve(Fixed(fan_then_caudal), exact).predict({})[0],
                          np.float32(fan_then_caudal))
    assert sh.overrides == 0


def test_bad_input_is_named():
    with pytest.raises(ValueError, match="predict"):
        EndReserve(object(), _env([0, 0], [0, -0.1], 0.1))
    with pytest.raises(ValueError, match="tolerance_m"):
        EndReserve(Fixed(CRANIAL_10), _env([0, 0], [0, -0.1], 0.1), tolerance_m=-1.0)


def test_on_the_env_a_policy_that_only_goes_cranially_still_gets_down_to_the_end(
        make_tiny_env):
    env = make_tiny_env("oracle", protocol="linear", protocol_budget=1.0)
    for shielded in (False, True):
        obs, _ = env.reset(seed=0)
        policy = Fixed(CRANIAL_10)
        if shielded:
            policy = EndReserve(policy, env)
        for _ in range(env.config.max_steps):
            obs, _, term, trunc, _ = env.step(policy.predict(obs)[0])
            if term or trunc:
                break
        gap = float(env.xy[1] - env.end_xy[1])  # above the end point's height (m)
        if shielded:
            assert gap < 5e-3, gap
        else:
            assert gap > 0.05, gap


def test_as_an_env_wrapper_under_a_menu(make_tiny_env):
    """ReserveActions puts the rule into the env (for training under it), under the
    discrete menu: an agent that only asks for 10 mm cranial still gets down to the end
    point's height, and info says when its action was replaced."""
    import gymnasium as gym

    from agents.reserve import ReserveActions
    from envs.sweep.menu import MENU, SegmentActions

    base = make_tiny_env("oracle", protocol="linear", protocol_budget=1.0)
    table = menu_actions(base.max_step_m, base.max_tilt_rad)
    env = SegmentActions(ReserveActions(base, table))
    assert env.action_space == gym.spaces.Discrete(len(MENU) + 1)
    cranial = next(i for i, (_, dy, _, tilt) in enumerate(MENU) if dy > 0 and tilt == 0)
    env.reset(seed=0)
    replaced = []
    for _ in range(base.config.max_steps):
        _, _, term, trunc, info = env.step(cranial)
        replaced.append(info["reserve_replaced"])
        if term or trunc:
            break
    assert any(replaced)
    assert base.xy[1] - base.end_xy[1] < 5e-3
    with pytest.raises(ValueError, match="tolerance_m"):
        ReserveActions(base, table, tolerance_m=float("nan"))


def test_an_evaluation_row_counts_the_shields_replacements(monkeypatch):
    """agents.rollout.named_episode records how many of an episode's actions the shield
    replaced (agents.evaluate reports their share for PPO+reserve)."""
    import agents.rollout as rollout

    env = _env([0.01, 0.05], [0.0, -0.05], budget=0.105)
    sh = EndReserve(Fixed(CRANIAL_10), env)
    sh.overrides = 4  # from earlier episodes

    def episode(env_, policy, **kw):
        for _ in range(3):
            policy.predict({})
        return {"cd": 1.0, "steps": 3}

    monkeypatch.setattr(rollout, "run_episode", episode)
    row = rollout.named_episode(env, sh, "ppo_reserve", patient="p", seed=0,
                                start_protocol="linear")
    assert row["overrides"] == 3 and row["policy"] == "ppo_reserve"
    assert "overrides" not in rollout.named_episode(env, Fixed(CRANIAL_10), "ppo", patient="p",
                                                    seed=0, start_protocol="linear")


def test_training_under_the_reserve_builds_the_shielded_env_and_policy(make_tiny_env,
                                                                       monkeypatch):
    """``train.py --reserve``: each training env is the menu over ReserveActions over the
    env (with the menu's own table), and the validation policy is shielded the same way
    (EndReserve over the menu policy); without it neither is."""
    from agents import training
    from agents.reserve import ReserveActions
    from agents.segments import MenuPolicy, SegmentActions

    monkeypatch.setattr(training.gym, "make",
                        lambda *_, **kw: make_tiny_env("oracle", protocol="linear",
                                                       protocol_budget=1.0))
    env = training._make_env([2000], "oracle", {}, rank=0, reserve=True)()
    assert isinstance(env, SegmentActions) and isinstance(env.env, ReserveActions)
    base = env.unwrapped
    np.testing.assert_array_equal(env.env.table, menu_actions(base.max_step_m,
                                                              base.max_tilt_rad))
    assert not isinstance(training._make_env([2000], "oracle", {}, rank=0)().env,
                          ReserveActions)
    model = SimpleNamespace(action_space=env.action_space,
                            predict=lambda obs, deterministic=True: (0, None))
    shielded = training.eval_policy(model, env, "menu", reserve=True)
    assert isinstance(shielded, EndReserve)
    np.testing.assert_array_equal(shielded.table, env.env.table)
    assert isinstance(training.eval_policy(model, env, "menu"), MenuPolicy)


def test_a_resume_keeps_the_shield_of_the_run(tmp_path):
    """``--resume`` of a run trained under the shield trains on under it (and one trained
    without it, without), whatever ``--reserve`` says: the sidecar decides."""
    import json

    from agents.training import _resume_actions
    from train import parse_config

    ckpt = tmp_path / "last.zip"
    ckpt.write_bytes(b"")
    for trained in (True, False):
        ckpt.with_suffix(".json").write_text(json.dumps({"actions": "menu",
                                                         "reserve": trained}))
        for flag in ("--reserve", "--no-reserve"):
            cfg = parse_config(["--resume", str(ckpt), flag, "--out", str(tmp_path)])
            assert _resume_actions(cfg).reserve is trained
    ckpt.with_suffix(".json").write_text(json.dumps({"actions": "menu"}))  # before the shield
    assert _resume_actions(parse_config(["--resume", str(ckpt), "--reserve"])).reserve is False
