"""stable-baselines3 env workers as Ray actors: :class:`RayVecEnv`.

``python train.py --ray ADDRESS`` spreads its ``--n-envs`` training envs over
``--workers`` actors of the cluster. Each actor (:class:`EnvWorker`, one CPU) holds its
share of the envs as one batched vector env (:class:`agents.vec_env.SB3VecEnv` over
:class:`envs.sweep.vector.BatchedVectorEnv`: one network call per stage for its envs),
and :class:`RayVecEnv` is the SB3 ``VecEnv`` that steps all actors at once and gathers
their results in env order. PPO, ``VecMonitor`` and the checkpoints work unchanged.

Why an SB3 VecEnv over actors rather than RLlib's PPO: the project's policy, features
extractor, checkpoints, ``--resume`` and evaluation are stable-baselines3's, and the
rollouts (the env steps) are the cost worth spreading; the learner's update is small.

Faults: an actor that dies (a lost node, ``ray.kill``) is restarted by Ray (up to
:data:`MAX_RESTARTS` times) with fresh envs; the episodes it was running end there as
truncated (``terminal_observation`` the last observation, ``info["worker_restarted"]``)
and training carries on, the step count unbroken. An actor that cannot be restarted
raises :class:`WorkerLost`, which says to resume from the last checkpoint.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices

from agents.ray_cluster import require_ray
from agents.vec_env import SB3VecEnv
from envs.sweep.vector import BatchedVectorEnv

#: Restarts of one env actor before training stops.
MAX_RESTARTS = 3
#: Seconds to wait for a restarted actor (it builds its envs again).
RESTART_TIMEOUT_S = 300.0


class WorkerLost(RuntimeError):
    """An env actor died and could not be restarted."""


class EnvWorker:
    """The envs of one actor: ``thunks`` (zero-argument env factories, called in the
    actor) as one SB3 VecEnv with batched network calls."""

    def __init__(self, thunks: Sequence[Callable[[], gym.Env]]) -> None:
        import torch

        torch.set_num_threads(1)
        self.venv = SB3VecEnv(BatchedVectorEnv([t() for t in thunks]))

    def spaces(self) -> tuple[gym.Space, gym.Space]:
        return self.venv.observation_space, self.venv.action_space

    def reset(self, first_seed: int | None, options: list) -> tuple[dict, list]:
        """Reset every env (seeds ``first_seed + j``, none if None); (obs, reset infos)."""
        if first_seed is not None:
            self.venv.seed(first_seed)
        self.venv.set_options(list(options))
        obs = self.venv.reset()
        return obs, list(self.venv.reset_infos)

    def step(self, actions: np.ndarray) -> tuple:
        self.venv.step_async(actions)
        return self.venv.step_wait()

    def call(self, what: str, name: str, indices: list[int], *args, **kwargs) -> list:
        """``get_attr``, ``set_attr``, ``env_method`` or ``env_is_wrapped`` of the inner
        VecEnv on its envs ``indices``."""
        return getattr(self.venv, what)(name, *args, indices=indices, **kwargs)

    def close(self) -> None:
        self.venv.close()


class RayVecEnv(VecEnv):
    """An SB3 ``VecEnv`` whose envs live in Ray actors (see the module doc).

    Args:
        thunk_groups: one list of env factories per actor (picklable; cloudpickle
            carries closures); envs are numbered in group order.
        num_cpus: CPUs each actor reserves on the cluster.
    """

    def __init__(self, thunk_groups: Sequence[Sequence[Callable[[], gym.Env]]],
                 num_cpus: float = 1.0) -> None:
        ray = require_ray()
        if not thunk_groups or not all(thunk_groups):
            raise ValueError("thunk_groups must be non-empty lists of env factories")
        self._ray = ray
        actor = ray.remote(EnvWorker).options(num_cpus=num_cpus, max_restarts=MAX_RESTARTS,
                                              max_task_retries=0)
        self._groups = [list(g) for g in thunk_groups]
        self.workers = [actor.remote(g) for g in self._groups]
        sizes = [len(g) for g in self._groups]
        self._slices = [slice(a, a + n) for a, n in zip(np.cumsum([0, *sizes[:-1]]), sizes,
                                                       strict=True)]
        self.restarts = 0
        obs_space, act_space = ray.get(self.workers[0].spaces.remote())
        super().__init__(sum(sizes), obs_space, act_space)
        self._last_obs: dict[str, np.ndarray] | None = None
        self._pending: list | None = None

    # ------------------------------------------------------------------ stepping
    def reset(self):
        refs = [w.reset.remote(None if self._seeds[s.start] is None else self._seeds[s.start],
                               self._options[s]) for w, s in zip(self.workers, self._slices,
                                                                 strict=True)]
        results = self._gather(refs, lambda i: None)
        self.reset_infos = [info for _, infos in results for info in infos]
        self._reset_seeds()
        self._reset_options()
        self._last_obs = self._concat([obs for obs, _ in results])
        return self._last_obs

    def step_async(self, actions: np.ndarray) -> None:
        actions = np.asarray(actions)
        self._pending = [w.step.remote(actions[s]) for w, s in zip(self.workers, self._slices,
                                                                   strict=True)]

    def step_wait(self):
        if self._pending is None:
            raise RuntimeError("step_wait() without step_async()")
        refs, self._pending = self._pending, None
        results = self._gather(refs, self._restarted_step)
        obs = self._concat([r[0] for r in results])
        rewards = np.concatenate([r[1] for r in results]).astype(np.float32)
        dones = np.concatenate([r[2] for r in results]).astype(bool)
        infos = [info for r in results for info in r[3]]
        self._last_obs = obs
        return obs, rewards, dones, infos

    def _gather(self, refs: list, on_lost: Callable[[int], Any]) -> list:
        """Each actor's result; ``on_lost(i)`` stands in for actor ``i`` if it died."""
        out = []
        for i, ref in enumerate(refs):
            try:
                out.append(self._ray.get(ref))
            except self._ray.exceptions.RayActorError as exc:
                self.restarts += 1
                if self.restarts > MAX_RESTARTS * len(self.workers):
                    raise WorkerLost(f"env actor {i} died {self.restarts} times ({exc}); "
                                     f"resume training from the last checkpoint with "
                                     f"--resume") from exc
                out.append(on_lost(i))
        return out

    def _restarted_step(self, i: int) -> tuple:
        """The step result of actor ``i`` after Ray restarted it: its episodes end as
        truncated at their last observation; the fresh envs' first observation follows."""
        s, errors = self._slices[i], self._ray.exceptions
        n = s.stop - s.start
        deadline = time.monotonic() + RESTART_TIMEOUT_S
        while True:
            try:
                obs, _ = self._ray.get(self.workers[i].reset.remote(None, [{}] * n))
                break
            except errors.ActorUnavailableError as exc:  # restarting: its envs are built
                if time.monotonic() > deadline:
                    raise WorkerLost(f"env actor {i} did not come back within "
                                     f"{RESTART_TIMEOUT_S:.0f} s ({exc}); resume training "
                                     f"from the last checkpoint with --resume") from exc
                time.sleep(0.5)
            except errors.RayActorError as exc:
                raise WorkerLost(f"env actor {i} died and could not be restarted ({exc}); "
                                 f"resume training from the last checkpoint with "
                                 f"--resume") from exc
        infos = [{"terminal_observation": {k: v[s][j] for k, v in self._last_obs.items()},
                  "TimeLimit.truncated": True, "worker_restarted": True} for j in range(n)]
        return obs, np.zeros(n, np.float32), np.ones(n, bool), infos

    def _concat(self, parts: list[dict]) -> dict[str, np.ndarray]:
        return {k: np.concatenate([p[k] for p in parts]) for k in self.observation_space.spaces}

    # ------------------------------------------------------------------ attributes
    def _per_worker(self, what: str, name: str, indices: VecEnvIndices, *args, **kwargs):
        idx = list(self._get_indices(indices))
        refs, order = [], []
        for w, s in zip(self.workers, self._slices, strict=True):
            mine = [i - s.start for i in idx if s.start <= i < s.stop]
            if mine:
                refs.append(w.call.remote(what, name, mine, *args, **kwargs))
                order += [s.start + j for j in mine]
        values = [v for part in self._ray.get(refs) for v in part]
        by_env = dict(zip(order, values, strict=True))
        return [by_env[i] for i in idx]

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        return self._per_worker("get_attr", attr_name, indices)

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        self._per_worker("set_attr", attr_name, indices, value)

    def env_method(self, method_name: str, *method_args, indices: VecEnvIndices = None,
                   **method_kwargs) -> list[Any]:
        return self._per_worker("env_method", method_name, indices, *method_args,
                                **method_kwargs)

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper],
                       indices: VecEnvIndices = None) -> list[bool]:
        return self._per_worker("env_is_wrapped", wrapper_class, indices)

    def close(self) -> None:
        for w in self.workers:
            try:
                self._ray.get(w.close.remote())
            except self._ray.exceptions.RayActorError:
                pass
            self._ray.kill(w)
        self.workers = []
