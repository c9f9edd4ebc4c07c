"""Batched vector envs of :class:`envs.sweep.env.LumbarSweepEnv`: N patients stepped
together, one batched network call per stage across them.

``gymnasium.make_vec("RoboUS/LumbarSweep-v1", num_envs=N,
vectorization_mode="vector_entry_point", workers=K, **settings)`` builds a
:func:`make_vector_env` (the single env's keywords): its N envs are split over K
processes (default 1: this one), the envs of a process share one set of networks, and
each step of a process runs its envs through :class:`envs.sweep.batching.StageBatcher`:
robot, B-mode, compounding, surface and metrics per env, the U-Net, the PointNet and the
completion network once per step for all the process's envs. On a GPU, one process
batches everything on the device; on CPU cores, where a batch of clouds costs what the
clouds cost one by one, the processes are what buys speed (one per core).

:class:`BatchedVectorEnv` batches any list of (wrapped) ``LumbarSweepEnv`` in this
process, :class:`ProcessVectorEnv` spreads lists of them, made by picklable factories,
over worker processes.

Autoreset follows Gymnasium's :class:`gymnasium.vector.AutoresetMode` (>= 1.1), as
``SyncVectorEnv`` does: ``SAME_STEP`` (the default: an env that ends is reset in the same
step; its last observation and info are ``info["final_obs"]`` and ``info["final_info"]``)
or ``NEXT_STEP`` (the env is reset by the step after the one that ended it). Results
equal those of ``SyncVectorEnv`` over the same envs and seeds (``tests/test_vector_env.py``),
up to float32 rounding of the batched network calls.
"""

from __future__ import annotations

import multiprocessing as mp
import traceback
from copy import deepcopy
from functools import partial
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import (
    CloudpickleWrapper,
    batch_space,
    concatenate,
    create_empty_array,
    iterate,
)

from envs.core.memory import release_free_heap
from envs.sweep.batching import StageBatcher
from envs.sweep.env import LumbarSweepEnv
from envs.sweep.menu import LumbarSweepMenuEnv

AUTORESET_MODES = (AutoresetMode.SAME_STEP, AutoresetMode.NEXT_STEP)


def _get_attr(name: str, env):
    return env.get_wrapper_attr(name)


def _call_attr(name: str, args: tuple, kwargs: dict, env):
    attr = env.get_wrapper_attr(name)
    return attr(*args, **kwargs) if callable(attr) else attr


class _PerEnvVectorEnv(gym.vector.VectorEnv):
    """The batching of per-env results into Gymnasium's vector API, shared by the
    in-process and the multi-process envs: subclasses give ``reset_each`` and
    ``step_each`` (per-env results, in env order)."""

    def _setup(self, num_envs: int, single_obs, single_act, metadata: dict,
               autoreset_mode, copy: bool, render_mode) -> None:
        mode = AutoresetMode(autoreset_mode)
        if mode not in AUTORESET_MODES:
            raise ValueError(f"autoreset_mode must be one of "
                             f"{[m.value for m in AUTORESET_MODES]}, got {mode.value!r}")
        self.num_envs, self.copy, self.render_mode = num_envs, copy, render_mode
        self.autoreset_mode = mode
        self.metadata = {**metadata, "autoreset_mode": mode}
        self.single_observation_space, self.single_action_space = single_obs, single_act
        self.observation_space = batch_space(single_obs, num_envs)
        self.action_space = batch_space(single_act, num_envs)
        self._observations = create_empty_array(single_obs, num_envs)

    def reset(self, *, seed: int | list[int | None] | None = None,
              options: dict[str, Any] | None = None):
        if seed is None:
            seed = [None] * self.num_envs
        elif isinstance(seed, (int, np.integer)):
            seed = [int(seed) + i for i in range(self.num_envs)]
        if len(seed) != self.num_envs:
            raise ValueError(f"seed must be None, an int or {self.num_envs} seeds, got "
                             f"{len(seed)}")
        results = self.reset_each(list(seed), options)
        infos: dict = {}
        for i, (_, info) in enumerate(results):
            infos = self._add_info(infos, info, i)
        return self._batch([r[0] for r in results]), infos

    def step(self, actions):
        actions = list(iterate(self.action_space, actions))
        if len(actions) != self.num_envs:
            raise ValueError(f"need {self.num_envs} actions, got {len(actions)}")
        infos: dict = {}
        rewards = np.zeros(self.num_envs, dtype=np.float64)
        terms = np.zeros(self.num_envs, dtype=np.bool_)
        truncs = np.zeros(self.num_envs, dtype=np.bool_)
        obs = []
        for i, (o, r, term, trunc, info, final) in enumerate(self.step_each(actions)):
            obs.append(o)
            rewards[i], terms[i], truncs[i] = r, term, trunc
            if final is not None:
                infos = self._add_info(infos, final, i)
            infos = self._add_info(infos, info, i)
        return self._batch(obs), rewards, terms, truncs, infos

    def call(self, name: str, *args, **kwargs) -> tuple:
        """Each env's attribute ``name``, called with the arguments when callable (as
        ``SyncVectorEnv.call``; the attribute is looked up through the wrappers)."""
        return tuple(self.apply(partial(_call_attr, name, args, kwargs)))

    def get_attr(self, name: str) -> tuple:
        """Each env's attribute ``name`` (not called)."""
        return tuple(self.apply(partial(_get_attr, name)))

    def _batch(self, obs: list):
        self._observations = concatenate(self.single_observation_space, obs,
                                         self._observations)
        return deepcopy(self._observations) if self.copy else self._observations


class BatchedVectorEnv(_PerEnvVectorEnv):
    """A vector env over ``envs`` (each a :class:`LumbarSweepEnv`, possibly wrapped) in
    this process, its network calls batched across them.

    Args:
        envs: the sub-envs. Their own networks are replaced by proxies of the first
            env's networks (one shared set, see :class:`StageBatcher`).
        autoreset_mode: ``AutoresetMode.SAME_STEP`` (default) or ``NEXT_STEP``.
        copy: return copies of the batched observations (as ``SyncVectorEnv``).
        torch_threads: torch threads for the batched network calls (None: unchanged).
    """

    def __init__(self, envs: list[gym.Env], *,
                 autoreset_mode: AutoresetMode | str = AutoresetMode.SAME_STEP,
                 copy: bool = True, torch_threads: int | None = None) -> None:
        if not envs:
            raise ValueError("envs is empty: a vector env needs at least one env")
        for e in envs:
            if not isinstance(e.unwrapped, LumbarSweepEnv):
                raise ValueError(f"every env must be a LumbarSweepEnv (possibly wrapped), got "
                                 f"{type(e.unwrapped).__name__}")
        if torch_threads is not None and torch_threads < 1:
            raise ValueError(f"torch_threads must be >= 1, got {torch_threads}")
        self.envs, self.torch_threads = list(envs), torch_threads
        first = self.envs[0].unwrapped
        self.batcher = StageBatcher(first.completer, first.segmenter, first.level_classifier)
        for e in self.envs:
            self.batcher.attach(e)
        self._setup(len(self.envs), self.envs[0].observation_space,
                    self.envs[0].action_space, first.metadata, autoreset_mode, copy,
                    first.render_mode)
        self._autoreset = np.zeros(self.num_envs, dtype=np.bool_)

    def reset_each(self, seeds: list, options) -> list:
        """Reset every env: seeds and options (one dict for all, or one per env) in env
        order; their (obs, info)."""
        opts = options if isinstance(options, list) else [options] * self.num_envs
        results = self._run([lambda e=e, s=s, o=o: e.reset(seed=s, options=o)
                             for e, s, o in zip(self.envs, seeds, opts, strict=True)])
        self._autoreset[:] = False
        return results

    def step_each(self, actions: list) -> list:
        """Step every env (an action each, in env order); per env ``(obs, reward,
        terminated, truncated, info, final)``, ``final`` the ``final_obs`` and
        ``final_info`` of an env that ended (and was reset) in ``SAME_STEP`` mode."""
        results = self._run([lambda i=i, a=a: self._step_one(i, a)
                             for i, a in enumerate(actions)])
        self._autoreset = np.array([r[2] or r[3] for r in results], dtype=np.bool_)
        if self._autoreset.any():
            # the threads' heap arenas keep freed pages: without this a worker's memory
            # creeps up by ~100 MB per 1,000 steps (envs.core.memory)
            release_free_heap()
        return results

    def _step_one(self, i: int, action):
        """One env's part of a step: (obs, reward, terminated, truncated, info, final)."""
        env = self.envs[i]
        if self.autoreset_mode == AutoresetMode.NEXT_STEP and self._autoreset[i]:
            obs, info = env.reset()
            return obs, 0.0, False, False, info, None
        obs, r, term, trunc, info = env.step(action)
        final = None
        if self.autoreset_mode == AutoresetMode.SAME_STEP and (term or trunc):
            final = {"final_obs": obs, "final_info": info}
            obs, info = env.reset()
        return obs, float(r), bool(term), bool(trunc), info, final

    def _run(self, jobs):
        if self.torch_threads is None:
            return self.batcher.run(jobs)
        before = torch.get_num_threads()
        torch.set_num_threads(self.torch_threads)
        try:
            return self.batcher.run(jobs)
        finally:
            torch.set_num_threads(before)

    def render(self):
        return tuple(e.render() for e in self.envs)

    def apply(self, fn, indices=None) -> list:
        """``fn(env)`` of each env (or of those at ``indices``), in order."""
        idx = range(self.num_envs) if indices is None else indices
        return [fn(self.envs[i]) for i in idx]

    def close_extras(self, **kwargs) -> None:
        for e in self.envs:
            e.close()


# ---------------------------------------------------------------------- processes
def _command(venv: BatchedVectorEnv, cmd: str, args):
    """A worker's answer to one message of :class:`ProcessVectorEnv`."""
    if cmd == "reset":
        return venv.reset_each(*args)
    if cmd == "step":
        return venv.step_each(*args)
    if cmd == "apply":
        return venv.apply(args[0].fn, args[1])
    if cmd == "render":
        return venv.render()
    raise ValueError(f"unknown command {cmd!r}")


def _worker(pipe, factory, options: dict) -> None:
    """A worker process: a :class:`BatchedVectorEnv` of ``factory()``'s envs, serving
    ``(command, args)`` messages until ``close``."""
    torch.set_num_threads(1)
    venv = None
    try:
        venv = BatchedVectorEnv(factory.fn(), **options)
        pipe.send(("ok", (venv.single_observation_space, venv.single_action_space,
                          venv.metadata, venv.render_mode, venv.num_envs)))
        while True:
            cmd, args = pipe.recv()
            if cmd == "close":
                break
            try:
                pipe.send(("ok", _command(venv, cmd, args)))
            except Exception:  # noqa: BLE001 - raised again in the parent
                pipe.send(("error", traceback.format_exc(limit=-4)))
    except Exception:  # noqa: BLE001 - the build failed: tell the parent
        pipe.send(("error", traceback.format_exc(limit=-4)))
    finally:
        if venv is not None:
            venv.close()
        pipe.close()


class ProcessVectorEnv(_PerEnvVectorEnv):
    """Envs spread over worker processes, each batching its own envs
    (:class:`BatchedVectorEnv`).

    Args:
        factories: one picklable callable per worker (pickled with cloudpickle), each
            returning that worker's list of (wrapped) :class:`LumbarSweepEnv`; the envs
            are numbered worker by worker.
        autoreset_mode, copy, torch_threads: as :class:`BatchedVectorEnv` (torch threads
            per worker, default 1).
        start_method: of :mod:`multiprocessing` (default ``forkserver`` where there is
            one, else ``spawn``).

    Raises:
        RuntimeError: a worker failed to build its envs or to step them (with its error).
    """

    def __init__(self, factories: list, *,
                 autoreset_mode: AutoresetMode | str = AutoresetMode.SAME_STEP,
                 copy: bool = True, torch_threads: int | None = None,
                 start_method: str | None = None) -> None:
        if not factories:
            raise ValueError("factories is empty: need at least one worker")
        if start_method is None:
            start_method = ("forkserver" if "forkserver" in mp.get_all_start_methods()
                            else "spawn")
        ctx = mp.get_context(start_method)
        options = {"autoreset_mode": AutoresetMode(autoreset_mode), "copy": False,
                   "torch_threads": torch_threads}
        self._pipes, self._procs, self._closed_workers = [], [], False
        for f in factories:
            parent, child = ctx.Pipe()
            proc = ctx.Process(target=_worker, args=(child, CloudpickleWrapper(f), options),
                               daemon=True)
            proc.start()
            child.close()
            self._pipes.append(parent)
            self._procs.append(proc)
        heads = [self._receive(p) for p in self._pipes]
        self._sizes = [h[4] for h in heads]
        obs_space, act_space, metadata, render_mode, _ = heads[0]
        self._setup(sum(self._sizes), obs_space, act_space, metadata, autoreset_mode, copy,
                    render_mode)

    def _receive(self, pipe):
        status, out = pipe.recv()
        if status != "ok":
            self.close()
            raise RuntimeError(f"a worker of the vector env failed: {out}")
        return out

    def _scatter(self, cmd: str, per_worker: list) -> list:
        for pipe, args in zip(self._pipes, per_worker, strict=True):
            pipe.send((cmd, args))
        return [r for pipe in self._pipes for r in self._receive(pipe)]

    def _split(self, items: list) -> list[list]:
        out, start = [], 0
        for n in self._sizes:
            out.append(items[start:start + n])
            start += n
        return out

    def reset_each(self, seeds: list, options) -> list:
        """As :meth:`BatchedVectorEnv.reset_each`."""
        opts = (self._split(options) if isinstance(options, list)
                else [options] * len(self._pipes))
        return self._scatter("reset", list(zip(self._split(seeds), opts, strict=True)))

    def step_each(self, actions: list) -> list:
        """As :meth:`BatchedVectorEnv.step_each`."""
        return self._scatter("step", [(a,) for a in self._split(actions)])

    def apply(self, fn, indices=None) -> list:
        """``fn(env)`` of each env (or of those at ``indices``), in order; ``fn`` is
        pickled to the workers with cloudpickle."""
        wanted = set(range(self.num_envs) if indices is None else indices)
        per_worker, start = [], 0
        for n in self._sizes:
            local = [i - start for i in range(start, start + n) if i in wanted]
            per_worker.append((CloudpickleWrapper(fn), local))
            start += n
        out = self._scatter("apply", per_worker)
        order = sorted(wanted)
        if indices is None:
            return out
        return [out[order.index(i)] for i in indices]

    def render(self):
        return tuple(self._scatter("render", [()] * len(self._pipes)))

    def close_extras(self, **kwargs) -> None:
        if self._closed_workers:
            return
        self._closed_workers = True
        for pipe in self._pipes:
            try:
                pipe.send(("close", None))
            except (BrokenPipeError, OSError):
                pass
        for proc in self._procs:
            proc.join(timeout=30)
            if proc.is_alive():
                proc.terminate()


# ---------------------------------------------------------------------- entry point
def _shared_envs(sources: list, kwargs: dict, env_class: type = LumbarSweepEnv
                 ) -> list[LumbarSweepEnv]:
    """One ``env_class`` env per source, all sharing the first env's networks."""
    first = env_class(sources[0], **kwargs)
    shared = {k: getattr(first, k) for k in ("completer", "segmenter", "level_classifier")}
    return [first] + [env_class(s, **{**kwargs, **shared}) for s in sources[1:]]


def make_vector_env(num_envs: int = 1, patients="synthetic", *, workers: int = 1,
                    autoreset_mode: AutoresetMode | str = AutoresetMode.SAME_STEP,
                    copy: bool = True, torch_threads: int | None = None,
                    max_episode_steps: int | None = None, env_class: type = LumbarSweepEnv,
                    **kwargs: Any) -> _PerEnvVectorEnv:
    """``num_envs`` ``env_class`` envs (a :class:`LumbarSweepEnv` or a subclass) of the
    same settings (the env's keywords) over ``workers`` processes: the vector entry point
    of ``RoboUS/LumbarSweep-v1`` and its Oracle variant (:func:`make_menu_vector_env`
    that of the Menu ids).

    ``patients`` is one source for all envs (each draws its own patients from its own
    seed) or a list of ``num_envs`` sources; ``workers`` = 1 (default) batches all envs in
    this process (a :class:`BatchedVectorEnv`), more spread them evenly over that many
    processes (a :class:`ProcessVectorEnv`); ``autoreset_mode``, ``copy`` and
    ``torch_threads`` are those of :class:`BatchedVectorEnv`; ``max_episode_steps`` (from
    the registration) sets the env's ``max_steps``.
    """
    if not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
        raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
    if not isinstance(workers, (int, np.integer)) or not 1 <= workers <= num_envs:
        raise ValueError(f"workers must be an integer in [1, num_envs={num_envs}], got "
                         f"{workers!r}")
    if max_episode_steps is not None:
        kwargs.setdefault("max_steps", max_episode_steps)
    sources = list(patients) if isinstance(patients, (list, tuple)) else [patients] * num_envs
    if len(sources) != num_envs:
        raise ValueError(f"patients must be one source or {num_envs} sources, got "
                         f"{len(sources)}")
    opts = {"autoreset_mode": autoreset_mode, "copy": copy, "torch_threads": torch_threads}
    if workers == 1:
        return BatchedVectorEnv(_shared_envs(sources, kwargs, env_class), **opts)
    shares = np.array_split(np.arange(num_envs), workers)
    return ProcessVectorEnv([partial(_shared_envs, [sources[i] for i in idx], kwargs,
                                     env_class) for idx in shares], **opts)


def make_menu_vector_env(num_envs: int = 1, patients="synthetic", **kwargs: Any
                         ) -> _PerEnvVectorEnv:
    """:func:`make_vector_env` of :class:`envs.sweep.menu.LumbarSweepMenuEnv`: the vector
    entry point of ``RoboUS/LumbarSweepMenu-v1`` and its Oracle variant."""
    return make_vector_env(num_envs, patients, env_class=LumbarSweepMenuEnv, **kwargs)
