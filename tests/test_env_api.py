"""The env as RL users meet it: registered ids, the menu env, outer time limits, a fixed
info schema that stacks in vector envs, autoreset with Gymnasium's and SB3's vector
envs, usable random actions and a small pickle."""

from __future__ import annotations

import pickle

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from gymnasium.vector import AutoresetMode
from gymnasium.wrappers import TimeLimit
from stable_baselines3.common.vec_env import SubprocVecEnv

import envs
from envs.sweep.env import LumbarSweepEnv
from envs.sweep.menu import MENU, LumbarSweepMenuEnv, SegmentActions, menu_actions
from envs.sweep.observation import VECTOR_FIELDS

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture
def kw(tiny_env_kwargs):
    """Keywords of a tiny oracle env (networks shared by the envs of a test)."""
    return tiny_env_kwargs("oracle", max_steps=6, speed_m_s=0.04)


def _object_arrays(info: dict, prefix: str = "") -> list[str]:
    """Keys (dotted) of ``info`` whose stacked value is an object array, Gymnasium's own
    ``final_obs`` (the unbatched observations of the envs that ended) left out."""
    bad = []
    for key, value in info.items():
        if key == "final_obs":
            continue
        if isinstance(value, dict):
            bad += _object_arrays(value, f"{prefix}{key}.")
        elif np.asarray(value).dtype == object:
            bad.append(prefix + key)
    return bad


# ---------------------------------------------------------------------- ids and spaces
def test_registered_ids_have_their_spaces_and_step_limits():
    want = {envs.ENV_ID: ("learned", gym.spaces.Box), envs.MENU_ENV_ID: ("learned",
            gym.spaces.Discrete), envs.ORACLE_ENV_ID: ("oracle", gym.spaces.Box),
            envs.MENU_ORACLE_ENV_ID: ("oracle", gym.spaces.Discrete)}
    assert set(envs.ENV_IDS) == set(want)
    for env_id, (perception, space) in want.items():
        spec = gym.spec(env_id)
        assert spec.max_episode_steps == envs.MAX_EPISODE_STEPS == 50
        assert spec.kwargs.get("perception", "learned") == perception
        assert spec.vector_entry_point is not None
        assert ("menu" in spec.entry_point) == (space is gym.spaces.Discrete)
    env = gym.make(envs.MENU_ORACLE_ENV_ID)
    assert isinstance(env.unwrapped, LumbarSweepMenuEnv)
    assert env.action_space == gym.spaces.Discrete(len(MENU) + 1)
    env.close()


def test_menu_env_passes_gymnasiums_checker_and_moves_as_its_menu_says(kw, nan_equal_checker):
    env = LumbarSweepMenuEnv(**kw)
    check_env(env, skip_render_check=True)
    _, info = env.reset(seed=0)
    y0 = info["probe_xy_m"][1]
    _, _, _, _, info = env.step(4)  # 20 mm cranial
    assert info["probe_xy_m"][1] == pytest.approx(y0 + 0.02, abs=1e-6)
    assert info["orientation"] == "transverse"
    for bad in (8, -1, 2.5, [1, 2]):
        with pytest.raises(ValueError, match="menu action"):
            env.step(bad)
    _, _, term, _, info = env.step(len(MENU))  # the last index stops
    assert term and info["end_reason"] == "stop"
    with pytest.raises(NotImplementedError, match="continuous"):
        env.scripted_actions()
    env.close()


def test_menu_env_equals_the_segment_actions_wrapper(kw):
    """The registered menu env and the wrapper over the continuous env are one menu."""
    a, b = LumbarSweepMenuEnv(**kw), SegmentActions(LumbarSweepEnv(**kw))
    oa, _ = a.reset(seed=2)
    ob, _ = b.reset(seed=2)
    for i in (0, 5, 3):
        oa, ra, *_ = a.step(i)
        ob, rb, *_ = b.step(i)
        assert ra == rb and np.array_equal(oa["vector"], ob["vector"])
    np.testing.assert_array_equal(a.menu_table, menu_actions(a.config.max_step_m))
    a.close()
    b.close()


# ---------------------------------------------------------------------- actions
def test_uniform_random_actions_make_episodes_of_several_steps(kw):
    """Stop only above ``stop_threshold`` (0.8) and segments cut at the region's edge
    (``region_edge="clip"``): a zero-mean policy no longer ends most episodes at once."""
    env = LumbarSweepEnv(**{**kw, "max_steps": 8})
    env.action_space.seed(0)
    env.reset(seed=0)
    lengths, reasons, steps = [], [], 0
    for _ in range(24):
        _, _, term, trunc, info = env.step(env.action_space.sample())
        steps += 1
        if term or trunc:
            lengths.append(steps)
            reasons.append(str(info["end_reason"]))
            steps = 0
            env.reset()
    assert lengths and np.mean(lengths) >= 3, (lengths, reasons)
    assert "left_region" not in reasons
    env.close()
    with pytest.raises(ValueError, match="stop_threshold"):
        LumbarSweepEnv(**{**kw, "stop_threshold": 1.5})
    with pytest.raises(ValueError, match="region_edge"):
        LumbarSweepEnv(**{**kw, "region_edge": "wrap"})


# ---------------------------------------------------------------------- time limits
def _final_of(env, actions) -> dict:
    env.reset(seed=5, options={"protocol": "linear"})
    for a in actions:
        _, _, term, trunc, info = env.step(a)
        if term or trunc:
            return {"term": term, "trunc": trunc, **info}
    raise AssertionError("the episode did not end")


@pytest.mark.parametrize("outer", ["make", "wrapper"])
def test_outer_time_limit_ends_like_the_envs_own_step_budget(kw, outer):
    actions = [np.array([0.0, -0.8, -1.0, -1.0, 0.0], np.float32)] * 6
    own = _final_of(LumbarSweepEnv(**{**kw, "max_steps": 3}), actions)
    if outer == "make":
        env = gym.make(envs.ORACLE_ENV_ID, max_episode_steps=3, **kw)
    else:
        env = TimeLimit(LumbarSweepEnv(**kw), max_episode_steps=3)
    limited = _final_of(env, actions)
    assert env.unwrapped.step_limit == 3 and kw["max_steps"] == 6
    for got in (own, limited):
        assert got["trunc"] and not got["term"] and got["end_reason"] == "step_budget"
        assert got["steps"] == 3 and "final" in got
        seen = [lv for lv, m in got["levels"].items() if m["seen"]]
        assert seen and all(np.isfinite(got["levels"][lv]["emd"]) for lv in seen)
    assert own["final"].keys() == limited["final"].keys()
    for key, value in own["final"].items():
        np.testing.assert_array_equal(limited["final"][key], value, err_msg=key)
    env.close()


def test_steps_used_observation_follows_the_limit_that_applies(kw):
    env = gym.make(envs.ORACLE_ENV_ID, max_episode_steps=4, **kw)
    env.reset(seed=0)
    obs, *_ = env.step(np.array([0.0, -0.5, -1.0, -1.0, 0.0], np.float32))
    i = VECTOR_FIELDS.index("steps_used")
    assert obs["vector"][i] == pytest.approx(1 / 4)
    env.close()


# ---------------------------------------------------------------------- info schema
def test_info_has_fixed_keys_and_dtypes_and_no_none(kw):
    env = LumbarSweepEnv(**kw)
    _, first = env.reset(seed=0)
    schema = _schema(first)
    for a in [np.array([0.0, -1.0, -1.0, -1.0, 0.0], np.float32)] * 2 + \
            [np.array([0.0, 0.0, 0.0, 1.0, 0.0], np.float32)]:
        _, _, term, trunc, info = env.step(a)
        got = _schema(info)
        final = got.pop("final", None)
        assert got == schema
        assert (final is not None) == (term or trunc)
    assert final and not any(isinstance(v, dict) for v in final.values())  # flat
    assert final["end_reason"] == ("str", ())
    assert info["final"]["end_reason"] == "stop" and np.isfinite(info["final"]["cd"])
    env.close()


def _schema(info: dict) -> dict:
    """{key: (dtype kind name, shape)} of ``info``, nested; fails on None."""
    out = {}
    for key, value in info.items():
        assert value is not None, key
        if isinstance(value, dict):
            out[key] = _schema(value)
        else:
            arr = np.asarray(value)
            kind = "str" if arr.dtype.kind == "U" else arr.dtype.name
            out[key] = (kind, arr.shape)
    return out


@pytest.mark.parametrize("maker", ["make_vec", "sync"])
def test_infos_stack_in_a_4_env_vector_env_without_object_arrays(kw, maker):
    kw = {**kw, "max_steps": 3}
    if maker == "make_vec":
        venv = gym.make_vec(envs.ORACLE_ENV_ID, num_envs=4,
                            vectorization_mode="vector_entry_point", **kw)
    else:
        venv = gym.vector.SyncVectorEnv([lambda: LumbarSweepEnv(**kw)] * 4,
                                        autoreset_mode=AutoresetMode.SAME_STEP)
    _, info = venv.reset(seed=0)
    assert _object_arrays(info) == []
    rng = np.random.default_rng(0)
    finals = []
    for _ in range(3):
        actions = rng.uniform(-1, 1, (4, 5)).astype(np.float32)
        _, _, term, trunc, info = venv.step(actions)
        assert _object_arrays(info) == [], _object_arrays(info)
        assert info["levels"]["L1"]["cd"].dtype == np.float64
        assert info["end_reason"].dtype.kind == "U"
        if (term | trunc).any():
            finals.append(info["final_info"]["final"])
    assert finals and all(f["cd"].dtype == np.float64 for f in finals)
    venv.close()


# ---------------------------------------------------------------------- autoreset
@pytest.mark.parametrize("mode", [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP])
def test_gymnasium_async_vector_env_autoresets(kw, mode):
    kw = {**kw, "max_steps": 2}
    venv = gym.vector.AsyncVectorEnv([lambda: LumbarSweepEnv(**kw)] * 2,
                                     autoreset_mode=mode, context="fork")
    assert venv.metadata["autoreset_mode"] == mode
    venv.reset(seed=0)
    a = np.tile(np.array([0.0, -0.5, -1.0, -1.0, 0.0], np.float32), (2, 1))
    for _ in range(2):
        _, _, _, trunc, info = venv.step(a)
    assert trunc.all()
    assert ("final_info" in info) == (mode == AutoresetMode.SAME_STEP)
    _, rewards, term, trunc, info = venv.step(a)  # the reset (NEXT_STEP) or a new step
    assert not (term | trunc).any()
    if mode == AutoresetMode.NEXT_STEP:
        assert (rewards == 0).all() and (info["steps"] == 0).all()
    else:
        assert (info["steps"] == 1).all()
    venv.close()


def test_sb3_subproc_vec_env_resets_with_terminal_observations(kw):
    kw = {**kw, "max_steps": 2}
    venv = SubprocVecEnv([lambda: LumbarSweepEnv(**kw)] * 2, start_method="fork")
    venv.reset()
    a = np.tile(np.array([0.0, -0.5, -1.0, -1.0, 0.0], np.float32), (2, 1))
    for _ in range(2):
        _, _, dones, infos = venv.step(a)
    assert dones.all()
    for info in infos:
        assert set(info["terminal_observation"]) == {"maps", "vector"}
        assert info["TimeLimit.truncated"] and info["final"]["steps"] == 2
    venv.close()


# ---------------------------------------------------------------------- pickling
def test_pickled_env_is_small_and_goes_on_where_it_was(kw):
    env = LumbarSweepEnv(**kw)
    env.reset(seed=0)
    env.step(np.array([0.1, -0.8, -1.0, -1.0, 0.3], np.float32))
    blob = pickle.dumps(env)
    networks = len(pickle.dumps(env.completer))  # injected, so pickled with the env
    assert len(blob) - networks < 4e6, (len(blob), networks)
    twin = pickle.loads(blob)
    assert twin.patient is env.patient and twin.completer is not None
    for a in ([0.0, -1.0, -1.0, -1.0, 0.0], [0.3, 0.5, 1.0, -1.0, -0.5]):
        a = np.asarray(a, np.float32)
        o1, r1, t1, u1, i1 = env.step(a)
        o2, r2, t2, u2, i2 = twin.step(a)
        assert (r1, t1, u1) == (r2, t2, u2)
        for k in o1:
            np.testing.assert_array_equal(o1[k], o2[k])
    fresh = pickle.loads(pickle.dumps(LumbarSweepEnv(**kw)))  # before any reset
    assert fresh.patient is None
    fresh.reset(seed=0)
    env.close()
    twin.close()
