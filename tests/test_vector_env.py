"""The batched vector env (envs.sweep.vector), its stage batcher and the SB3 adapter."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.vector import AutoresetMode
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import VecMonitor

import envs  # noqa: F401 - registers the env id
from agents.vec_env import SB3VecEnv
from envs.sweep.batching import StageBatcher
from envs.sweep.env import LumbarSweepEnv
from envs.sweep.vector import BatchedVectorEnv, ProcessVectorEnv, make_vector_env

ENV_ID = "RoboUS/LumbarSweep-v1"
#: Batched and single calls of the float32 networks differ by rounding: a map pixel
#: whose value sits on a quantisation step may move by one step or a point by one cell.
MAP_PIXELS_DIFFERING = 2e-3


def _actions(n_steps: int, n_envs: int, seed: int = 0) -> np.ndarray:
    """Random actions; the stop channel says "go on" except in a few, so that episodes
    end (and autoreset) at different steps."""
    rng = np.random.default_rng(seed)
    a = rng.uniform(-1, 1, size=(n_steps, n_envs, 5)).astype(np.float32)
    a[..., 3] = np.where(rng.random((n_steps, n_envs)) < 0.15, 1.0, -1.0)
    return a


def _rollout(venv, actions, seed=10):
    out = [venv.reset(seed=seed)]
    out += [venv.step(a) for a in actions]
    venv.close()
    return out


def _assert_obs_close(a: dict, b: dict) -> None:
    np.testing.assert_allclose(a["vector"], b["vector"], rtol=0, atol=1e-5)
    assert a["maps"].shape == b["maps"].shape and a["maps"].dtype == b["maps"].dtype
    assert np.mean(a["maps"] != b["maps"]) <= MAP_PIXELS_DIFFERING


def _assert_infos_close(a: dict, b: dict) -> None:
    assert sorted(a) == sorted(b)
    for key, va in a.items():
        vb = b[key]
        if isinstance(va, dict):
            _assert_infos_close(va, vb)
        elif key == "final_obs":
            for x, y, m in zip(va, vb, a["_final_obs"], strict=True):
                if m:
                    _assert_obs_close(x, y)
        elif np.asarray(va).dtype.kind in "fc":
            np.testing.assert_allclose(va.astype(float), vb.astype(float), rtol=1e-5,
                                       atol=1e-6, equal_nan=True, err_msg=key)
        elif np.asarray(va).dtype.kind in "biuU":
            np.testing.assert_array_equal(va, vb, err_msg=key)


def _assert_same_rollouts(got, want) -> None:
    _assert_obs_close(got[0][0], want[0][0])
    for g, w in zip(got[1:], want[1:], strict=True):
        _assert_obs_close(g[0], w[0])
        np.testing.assert_allclose(g[1], w[1], rtol=0, atol=1e-6)
        np.testing.assert_array_equal(g[2], w[2])
        np.testing.assert_array_equal(g[3], w[3])
        _assert_infos_close(g[4], w[4])


@pytest.fixture
def shared_kwargs(tiny_env_kwargs):
    """Tiny env keywords whose networks every env of a test shares."""
    return tiny_env_kwargs("oracle", max_steps=4)


@pytest.mark.parametrize("mode", [AutoresetMode.SAME_STEP, AutoresetMode.NEXT_STEP])
def test_batched_vector_env_equals_single_envs(shared_kwargs, mode):
    """make_vec's batched env against Gymnasium's SyncVectorEnv over N single envs with
    the same seeds: same observations, rewards, terminations and (final) infos."""
    n, actions = 3, _actions(9, 3)
    venv = gym.make_vec(ENV_ID, num_envs=n, vectorization_mode="vector_entry_point",
                        autoreset_mode=mode, **shared_kwargs)
    assert isinstance(venv, BatchedVectorEnv) and venv.num_envs == n
    assert venv.metadata["autoreset_mode"] == mode
    got = _rollout(venv, actions)
    assert max(venv.batcher.batches["complete_with_uncertainty"]) > 1  # levels of >1 env
    sync = gym.vector.SyncVectorEnv(
        [lambda: LumbarSweepEnv(**shared_kwargs) for _ in range(n)], autoreset_mode=mode)
    want = _rollout(sync, actions)
    assert any(w[2].any() or w[3].any() for w in want[1:])  # episodes ended on the way
    _assert_same_rollouts(got, want)


def test_worker_processes_give_what_one_process_gives(shared_kwargs):
    actions = _actions(5, 2, seed=1)
    one = _rollout(make_vector_env(2, **shared_kwargs), actions)
    venv = make_vector_env(2, workers=2, **shared_kwargs)
    assert isinstance(venv, ProcessVectorEnv)
    assert venv.call("max_steps") == (4, 4)
    two = _rollout(venv, actions)
    _assert_same_rollouts(two, one)


def test_learned_perception_batches_unet_and_pointnet(tiny_env_kwargs):
    kw = tiny_env_kwargs("learned", max_steps=2)
    actions = _actions(2, 2, seed=2)
    venv = make_vector_env(2, **kw)
    got = _rollout(venv, actions)
    assert max(venv.batcher.batches["predict"]) == 2
    want = _rollout(gym.vector.SyncVectorEnv([lambda: LumbarSweepEnv(**kw)] * 2,
                                             autoreset_mode=AutoresetMode.SAME_STEP), actions)
    _assert_same_rollouts(got, want)


def test_sb3_adapter_trains_ppo_and_reports_terminal_observations(shared_kwargs):
    venv = VecMonitor(SB3VecEnv(make_vector_env(2, **shared_kwargs)))
    venv.seed(3)
    obs = venv.reset()
    assert obs["vector"].shape == (2, *venv.observation_space["vector"].shape)
    done_seen = False
    for a in _actions(8, 2, seed=4):
        obs, rewards, dones, infos = venv.step(a)
        assert rewards.shape == (2,) and np.isfinite(rewards).all()
        for d, info in zip(dones, infos, strict=True):
            if d:
                done_seen = True
                assert set(info["terminal_observation"]) == {"maps", "vector"}
                assert "episode" in info and "TimeLimit.truncated" in info
    assert done_seen
    assert venv.get_attr("max_steps") == [4, 4]
    assert venv.env_is_wrapped(gym.Wrapper) == [False, False]
    torch.manual_seed(0)
    PPO("MultiInputPolicy", venv, n_steps=4, batch_size=8, n_epochs=1,
        device="cpu").learn(8)
    venv.close()


def test_stage_batcher_merges_calls_and_routes_rows_and_errors():
    class Net:
        n_in = 8

        def __init__(self):
            self.calls = []

        def complete_many(self, clouds, levels):
            self.calls.append(list(levels))
            return [c * 2 for c in clouds]

        def predict(self, x):
            return x + 1

    net = Net()
    batcher = StageBatcher(completer=net)
    proxy = batcher.completer_proxy()

    def job(i):
        return lambda: proxy.complete_many([np.full(3, float(i))] * (i + 1), [f"L{i}"] * (i + 1))

    out = batcher.run([job(i) for i in range(3)])
    assert net.calls == [["L0", "L1", "L1", "L2", "L2", "L2"]]  # one call for all
    assert [len(o) for o in out] == [1, 2, 3] and out[2][0].tolist() == [4.0, 4.0, 4.0]

    def bad():
        proxy.complete_many([np.zeros(3)], ["L9"])
        raise RuntimeError("after the batch")

    with pytest.raises(RuntimeError, match="after the batch"):
        batcher.run([bad, job(1)])


def test_bad_arguments_are_named(shared_kwargs):
    with pytest.raises(ValueError, match="num_envs"):
        make_vector_env(0, **shared_kwargs)
    with pytest.raises(ValueError, match="workers"):
        make_vector_env(2, workers=3, **shared_kwargs)
    with pytest.raises(ValueError, match="autoreset_mode"):
        make_vector_env(1, autoreset_mode=AutoresetMode.DISABLED, **shared_kwargs)
    with pytest.raises(ValueError, match="patients"):
        make_vector_env(2, patients=[shared_kwargs["patients"]] * 3,
                        **{k: v for k, v in shared_kwargs.items() if k != "patients"})
    venv = make_vector_env(2, **shared_kwargs)
    with pytest.raises(ValueError, match="seed"):
        venv.reset(seed=[1, 2, 3])
    with pytest.raises(ValueError, match="SAME_STEP"):
        SB3VecEnv(make_vector_env(1, autoreset_mode="NextStep", **shared_kwargs))
    venv.close()
