"""stable-baselines3 on the batched vector envs of :mod:`envs.sweep.vector`.

:class:`SB3VecEnv` is an SB3 ``VecEnv`` over a :class:`envs.sweep.vector.BatchedVectorEnv`
or :class:`~envs.sweep.vector.ProcessVectorEnv` in ``SAME_STEP`` autoreset mode (SB3's
own semantics): an env that ends is reset in the same step, and its info holds
``terminal_observation`` and ``TimeLimit.truncated`` as SB3's ``DummyVecEnv`` and
``SubprocVecEnv`` give them, so PPO, ``VecMonitor`` and ``evaluate_policy`` work unchanged::

    from envs.sweep.vector import make_vector_env
    venv = SB3VecEnv(make_vector_env(8, perception="oracle", workers=2))
    PPO("MultiInputPolicy", venv).learn(10_000)
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import partial
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices

from envs.sweep.vector import BatchedVectorEnv, ProcessVectorEnv


def _get(name: str, env):
    return env.get_wrapper_attr(name)


def _set(name: str, value, env) -> None:
    env.set_wrapper_attr(name, value)


def _method(name: str, args: tuple, kwargs: dict, env):
    return env.get_wrapper_attr(name)(*args, **kwargs)


def _is_wrapped(wrapper_class: type, env) -> bool:
    while isinstance(env, gym.Wrapper):
        if isinstance(env, wrapper_class):
            return True
        env = env.env
    return False


class SB3VecEnv(VecEnv):
    """An SB3 ``VecEnv`` over a batched vector env (see the module doc).

    Args:
        venv: a :class:`BatchedVectorEnv` or :class:`ProcessVectorEnv` whose
            ``autoreset_mode`` is ``SAME_STEP``; closed with this one.
    """

    def __init__(self, venv: BatchedVectorEnv | ProcessVectorEnv) -> None:
        if not isinstance(venv, (BatchedVectorEnv, ProcessVectorEnv)):
            raise ValueError(f"venv must be a BatchedVectorEnv or ProcessVectorEnv, got "
                             f"{type(venv).__name__}")
        if venv.autoreset_mode != AutoresetMode.SAME_STEP:
            raise ValueError(f"SB3 needs autoreset_mode SAME_STEP, got "
                             f"{venv.autoreset_mode.value!r}")
        self.venv = venv
        super().__init__(venv.num_envs, venv.single_observation_space,
                         venv.single_action_space)
        self._actions: np.ndarray | None = None

    def _obs(self, per_env: list) -> dict[str, np.ndarray]:
        return {k: np.stack([o[k] for o in per_env]) for k in self.observation_space.spaces}

    def reset(self):
        opts = [o if o else None for o in self._options]
        results = self.venv.reset_each(list(self._seeds), opts)
        self.reset_infos = [info for _, info in results]
        self._reset_seeds()
        self._reset_options()
        return self._obs([o for o, _ in results])

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions)

    def step_wait(self):
        if self._actions is None:
            raise RuntimeError("step_wait() without step_async()")
        results = self.venv.step_each(list(self._actions))
        self._actions = None
        obs, infos = [], []
        rewards = np.zeros(self.num_envs, dtype=np.float32)
        dones = np.zeros(self.num_envs, dtype=bool)
        for i, (o, r, term, trunc, info, final) in enumerate(results):
            info = dict(info)
            rewards[i], dones[i] = r, term or trunc
            if dones[i]:
                info, reset_info = dict(final["final_info"]), info
                info["terminal_observation"] = final["final_obs"]
                info["TimeLimit.truncated"] = bool(trunc and not term)
                self.reset_infos[i] = reset_info
            obs.append(o)
            infos.append(info)
        return self._obs(obs), rewards, dones, infos

    def close(self) -> None:
        self.venv.close()

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        return self.venv.apply(partial(_get, attr_name), self._indices(indices))

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        self.venv.apply(partial(_set, attr_name, value), self._indices(indices))

    def env_method(self, method_name: str, *method_args, indices: VecEnvIndices = None,
                   **method_kwargs) -> list[Any]:
        return self.venv.apply(partial(_method, method_name, method_args, method_kwargs),
                               self._indices(indices))

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper],
                       indices: VecEnvIndices = None) -> list[bool]:
        return self.venv.apply(partial(_is_wrapped, wrapper_class), self._indices(indices))

    def get_images(self) -> Sequence[np.ndarray | None]:
        return list(self.venv.render())

    def _indices(self, indices: VecEnvIndices) -> list[int]:
        return list(self._get_indices(indices))
