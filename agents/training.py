"""PPO training of the scanning policy (stable-baselines3), driven by ``train.py``.

``run_training(cfg)`` trains ``MultiInputPolicy`` with the :class:`agents.features.SweepFeatures`
extractor on ``cfg.n_envs`` :class:`envs.sweep.env.LumbarSweepEnv`, each with its own
slice of the training patients (:data:`agents.evaluate.TRAIN_SEEDS`, kept built in its
process): by default (``cfg.vec="batched"``) spread over ``cfg.workers`` processes that
batch their envs' network calls (:mod:`envs.sweep.vector`), else one subprocess per env
(``SubprocVecEnv``). With
``cfg.actions="menu"`` (the default) the policy picks one of the segments of
:data:`agents.segments.MENU` or stops. Every ``cfg.eval_every`` steps the deterministic
policy runs on ``cfg.eval_patients`` validation patients (seeds from
:data:`agents.evaluate.VAL_SEED0`, neither trained on nor among the evaluation patients)
through ``cfg.eval_perception`` (the learned chain by default); the best of those
evaluations is kept. Written under ``cfg.out``:

- ``checkpoints/last.zip`` (every ``cfg.checkpoint_every`` steps and at the end, written
  atomically) and ``best.zip``, each with a ``.json`` sidecar (env settings, start
  protocol, step, scores), which ``--resume`` and ``agents.evaluate`` read;
- ``tb/`` (TensorBoard), ``monitor.csv`` (training episodes), ``eval.csv``;
- ``curve.png`` (training return and held-out CD against steps) and ``eval_table.md``
  (the protocols and the final policy on the held-out patients);
- ``config.toml``: the run's settings (``python train.py --config RUN/config.toml``
  repeats the run; a resume writes ``config_resume.toml`` and leaves it as it is);
- ``recordings/step_<n>.rrd`` with ``cfg.record_every``: one validation episode of the
  policy every that many steps, recorded by :class:`envs.sweep.rerun_recorder.RerunRecorder`.

Resuming (``--resume checkpoints/last.zip``) reloads the policy, optimiser and step
count, and trains on to ``cfg.total_timesteps``.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import json
import random
import shutil
import time
from functools import partial
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecMonitor

import envs  # noqa: F401  (registers RoboUS/LumbarSweep-v1)
from agents import evaluate as ev
from agents.evaluate import POLICY_FILE, TRAIN_SEEDS, VAL_SEED0, make_env
from agents.features import SweepFeatures
from agents.ray_cluster import connect
from agents.ray_vec_env import RayVecEnv
from agents.reserve import EndReserve, ReserveActions
from agents.rollout import finite_stats, run_episode
from agents.run_config import write_config
from agents.segments import MenuPolicy, SegmentActions, menu_actions
from agents.vec_env import SB3VecEnv
from envs.core.io import (
    atomic_path,
    save_figure,
    update_manifest,
    write_json_atomic,
    write_text_atomic,
)
from envs.sweep.rerun_recorder import RerunRecorder
from envs.sweep.vector import ProcessVectorEnv
from envs.world.patients import CACHE_SIZE, SyntheticPatients

#: Columns of ``eval.csv`` after ``timesteps``: means over the held-out patients.
EVAL_COLUMNS = ("cd", "emd", "f1", "path_m", "quality", "levels_unseen")


def _make_env(seeds: list[int], perception: str, env_kwargs: dict, rank: int,
              actions: str = "menu", population: str = "typical", reserve: bool = False):
    """Factory of one training env (runs in the worker process); ``actions="menu"``
    wraps it in :class:`agents.segments.SegmentActions`; ``reserve`` puts the end
    reserve's shield (:class:`agents.reserve.ReserveActions`, replacements by the menu's
    caudal moves) between the menu and the env."""
    def thunk():
        torch.set_num_threads(1)
        env = gym.make("RoboUS/LumbarSweep-v1",
                       patients=SyntheticPatients(seeds, population=population),
                       perception=perception, **env_kwargs)
        if reserve:
            base = env.unwrapped
            env = ReserveActions(env, menu_actions(base.max_step_m, base.max_tilt_rad)
                                 if actions == "menu" else None)
        if actions == "menu":
            env = SegmentActions(env)
        env.reset(seed=rank)
        return env

    return thunk


def _worker_envs(thunks: list) -> list:
    """The envs of one worker of the batched vector env (runs in the worker)."""
    return [t() for t in thunks]


def _vec_env(cfg, fns: list):
    """The training envs: with ``cfg.ray``, :class:`agents.ray_vec_env.RayVecEnv` over
    ``cfg.workers`` Ray actors; ``cfg.vec="batched"``, a :class:`envs.sweep.vector.ProcessVectorEnv`
    of ``cfg.workers`` processes, each batching the network calls of its envs (through
    :class:`agents.vec_env.SB3VecEnv`); ``"subproc"``, SB3's ``SubprocVecEnv`` (one process
    per env; ``DummyVecEnv`` for one env)."""
    workers = min(cfg.workers, len(fns))
    shares = np.array_split(np.arange(len(fns)), workers)
    if cfg.ray:
        connect(cfg.ray)
        return RayVecEnv([[fns[i] for i in idx] for idx in shares])
    if cfg.vec == "batched":
        return SB3VecEnv(ProcessVectorEnv([partial(_worker_envs, [fns[i] for i in idx])
                                           for idx in shares]))
    return (SubprocVecEnv(fns, start_method="forkserver") if len(fns) > 1
            else DummyVecEnv(fns))


def worker_seeds(n_envs: int, seeds=TRAIN_SEEDS, limit: int | None = CACHE_SIZE
                 ) -> list[list[int]]:
    """Disjoint slices of the training seeds, one per worker, each cut to ``limit``
    (the patient cache: no worker rebuilds a patient; None keeps them all)."""
    if n_envs > len(seeds):
        raise ValueError(f"n_envs ({n_envs}) exceeds the {len(seeds)} training patients")
    return [list(seeds[i::n_envs])[:limit] for i in range(n_envs)]


def train_seeds(cfg) -> tuple[int, ...]:
    """The training seeds of ``cfg``: ``cfg.train_patients`` from the first of
    :data:`agents.evaluate.TRAIN_SEEDS` (the 16 of the shipped policy by default)."""
    n = int(cfg.train_patients)
    if n < 1:
        raise ValueError(f"--train-patients must be >= 1, got {n}")
    return tuple(range(TRAIN_SEEDS[0], TRAIN_SEEDS[0] + n))


def save_policy(model, path: Path, meta: dict) -> None:
    """``model.save`` and its JSON sidecar, each through a temporary file and a rename."""
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        model.save(f)
    write_json_atomic(path.with_suffix(".json"), meta)


def _read_eval_csv(path: Path) -> list[dict[str, float]]:
    """Rows of ``eval.csv`` (``timesteps`` and :data:`EVAL_COLUMNS`), [] without one."""
    if not path.is_file():
        return []
    with path.open() as f:
        return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(f)]


class Checkpoint(BaseCallback):
    """``checkpoints/last.zip`` every ``cfg.checkpoint_every`` steps."""

    def __init__(self, cfg, meta: dict) -> None:
        super().__init__()
        self.cfg, self.meta = cfg, meta
        self.last = 0

    def _on_step(self) -> bool:
        if self.num_timesteps - self.last >= self.cfg.checkpoint_every:
            self.last = self.num_timesteps
            save_policy(self.model, self.cfg.out / "checkpoints" / "last.zip",
                        {**self.meta, "num_timesteps": int(self.num_timesteps)})
        return True


class HeldOutEval(BaseCallback):
    """The deterministic policy on the validation patients every ``cfg.eval_every`` steps;
    logs ``eval/*`` to TensorBoard, appends ``eval.csv``, keeps ``best.zip`` (highest
    mean quality ``Q``, the reward's measure, defined even when a scan sees no level)."""

    def __init__(self, cfg, env_kwargs: dict, meta: dict) -> None:
        super().__init__()
        self.cfg, self.env_kwargs, self.meta = cfg, env_kwargs, meta
        self.source = SyntheticPatients([VAL_SEED0 + i for i in range(cfg.eval_patients)],
                                        population=cfg.population)
        self.env = None
        self.last = -1
        past = _read_eval_csv(cfg.out / "eval.csv") if cfg.resume else []
        self.best = max((r["quality"] for r in past), default=-float("inf"))

    def _on_training_start(self) -> None:
        self.last = self.num_timesteps if self.cfg.resume else -1

    def _on_step(self) -> bool:
        if self.last >= 0 and self.num_timesteps - self.last < self.cfg.eval_every:
            return True
        self.last = self.num_timesteps
        self.run()
        return True

    def run(self) -> dict:
        with isolated_rng():
            return self._run()

    def _run(self) -> dict:
        cfg = self.cfg
        if self.env is None:
            self.env = make_env(self.source, cfg.eval_perception, self.env_kwargs)
        t0 = time.perf_counter()
        policy = eval_policy(self.model, self.env, cfg.actions, cfg.reserve)
        rows = [run_episode(self.env, policy, patient=k, seed=cfg.seed,
                            start_protocol=cfg.start_protocol) for k in self.source.keys()]
        # NaN only when no scan saw any level
        score = {k: finite_stats([r[k] for r in rows])[0] for k in EVAL_COLUMNS}
        for k, v in score.items():
            self.logger.record(f"eval/{k}", v)
        self.logger.record("eval/wall_s", time.perf_counter() - t0)
        self._append_csv(score)
        if score["quality"] > self.best:
            self.best = score["quality"]
            save_policy(self.model, cfg.out / "best.zip",
                        {**self.meta, "num_timesteps": int(self.num_timesteps),
                         "eval": score, "eval_patients": self.source.keys(),
                         "eval_perception": cfg.eval_perception})
        if cfg.verbose:
            print(f"eval @ {self.num_timesteps}: Q {score['quality']:.3f} CD {score['cd']:.2f} "
                  f"F1 {score['f1']:.3f} "
                  f"path {score['path_m']:.3f} m ({time.perf_counter() - t0:.0f} s)",
                  flush=True)
        return score

    def _append_csv(self, score: dict) -> None:
        """One row of ``eval.csv`` (the header first when the file is new)."""
        path = self.cfg.out / "eval.csv"
        new = not path.is_file()
        with path.open("a") as f:
            if new:
                f.write(",".join(("timesteps", *EVAL_COLUMNS)) + "\n")
            f.write(f"{self.num_timesteps}," + ",".join(f"{score[k]:.6g}" for k in EVAL_COLUMNS)
                    + "\n")


class RecordEpisodes(BaseCallback):
    """Every ``cfg.record_every`` steps, one episode of the deterministic policy on the
    first validation patient recorded with :class:`envs.sweep.rerun_recorder.RerunRecorder`
    to ``recordings/step_<n>.rrd`` (the evaluation perception)."""

    def __init__(self, cfg, env_kwargs: dict) -> None:
        super().__init__()
        self.cfg, self.env_kwargs = cfg, env_kwargs
        self.source = SyntheticPatients([VAL_SEED0],
                                        population=cfg.population)
        self.last = 0

    def _on_training_start(self) -> None:
        self.last = self.num_timesteps
        self.record()

    def _on_step(self) -> bool:
        if self.num_timesteps - self.last >= self.cfg.record_every:
            self.last = self.num_timesteps
            self.record()
        return True

    def record(self) -> Path:
        cfg = self.cfg
        path = cfg.out / "recordings" / f"step_{self.num_timesteps:09d}.rrd"
        with isolated_rng():
            env = RerunRecorder(make_env(self.source, cfg.eval_perception, self.env_kwargs),
                                path)
            try:
                run_episode(env, eval_policy(self.model, env, cfg.actions, cfg.reserve),
                            patient=self.source.keys()[0], seed=cfg.seed,
                            start_protocol=cfg.start_protocol)
            finally:
                env.close()
        return path


@contextlib.contextmanager
def isolated_rng():
    """Run evaluations and recordings without touching the global random states that
    training draws from (torch's, numpy's, Python's): their episodes may sample (e.g.
    completion draws), and a run must not depend on how often it is evaluated."""
    np_state, py_state = np.random.get_state(), random.getstate()  # noqa: NPY002 (SB3 seeds it)
    with torch.random.fork_rng(devices=[]):
        try:
            yield
        finally:
            np.random.set_state(np_state)  # noqa: NPY002
            random.setstate(py_state)


def eval_policy(model, env, actions: str, reserve: bool = False):
    """The trained ``model`` as a policy of the sweep env ``env`` (menu indices mapped to
    env actions when ``actions == "menu"``), under :class:`agents.reserve.EndReserve`
    (the shield it was trained under) with ``reserve``."""
    policy = model if actions != "menu" else MenuPolicy(model, env.unwrapped.max_step_m,
                                                        env.unwrapped.max_tilt_rad)
    return EndReserve(policy, env) if reserve else policy


def _callbacks(cfg, env_kwargs: dict, meta: dict) -> list[BaseCallback]:
    out = [Checkpoint(cfg, meta), HeldOutEval(cfg, env_kwargs, meta)]
    if cfg.record_every > 0:
        out.append(RecordEpisodes(cfg, env_kwargs))
    return out


def plot_curve(out: Path, perception: str = "oracle") -> Path | None:
    """``curve.png``: training episode return (``monitor_*.csv``, one per start; the
    training env's ``perception``) and the validation patients' CD (``eval.csv``) against
    environment steps."""
    import matplotlib  # optional: matplotlib, only for this figure

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ret_l, steps_l = [], []
    for mon in sorted(out.glob("monitor_*.monitor.csv")):
        first = int(mon.name.split("_")[1].split(".")[0])
        rows = [ln.split(",") for ln in mon.read_text().splitlines()[2:] if ln]
        ret_l += [float(r[0]) for r in rows]
        steps_l += list(first + np.cumsum([float(r[1]) for r in rows]))
    if not ret_l:
        return None
    ret, steps = np.array(ret_l), np.array(steps_l)
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.5))
    k = max(1, len(ret) // 20)
    smooth = np.convolve(ret, np.ones(k) / k, mode="valid")
    ax[0].plot(steps, ret, ".", ms=2, alpha=0.3, label="episode")
    ax[0].plot(steps[k - 1:], smooth, label=f"mean of {k}")
    ax[0].set(xlabel="environment steps", ylabel="return",
              title=f"training ({perception} perception)")
    ax[0].legend(fontsize=8)
    evals = _read_eval_csv(out / "eval.csv")
    if evals:
        ax[1].plot([r["timesteps"] for r in evals], [r["cd"] for r in evals], "o-")
    ax[1].set(xlabel="environment steps", ylabel="mean CD (paper units)", yscale="log",
              title="validation patients (deterministic policy)")
    fig.tight_layout()
    path = out / "curve.png"
    save_figure(fig, path, dpi=90)
    return path


def final_table(cfg, env_kwargs: dict, policy_path: Path) -> Path:
    """``eval_table.md``: the protocols and the policy on the held-out patients."""
    out = cfg.out / "final_eval"
    ev.main(["--policy", str(policy_path), "--patients", str(cfg.eval_patients),
             "--perception", cfg.eval_perception, "--no-phantom", "--refine-patients", "0",
             "--population", cfg.population, "--seed", str(cfg.seed), "--out", str(out)])
    dst = cfg.out / "eval_table.md"
    shutil.copyfile(out / "agents.md", dst)
    return dst


def ship(cfg, src: Path, meta: dict) -> None:
    """Copy ``src`` (and its sidecar) to weights/ and record it in the manifest."""
    with atomic_path(POLICY_FILE) as tmp:
        shutil.copyfile(src, tmp)
    side = json.loads(src.with_suffix(".json").read_text())
    write_json_atomic(POLICY_FILE.with_suffix(".json"), side)
    update_manifest("ppo_sweep", {"file": POLICY_FILE.name, **meta, **{
        k: side.get(k) for k in ("num_timesteps", "eval", "eval_patients", "eval_perception")}})


def _resume_actions(cfg):
    """``cfg`` with the action set and the shield of the run it resumes (sidecars before
    the menu have no "actions": they are the env's box actions; before the shield, no
    "reserve": trained without it)."""
    if cfg.resume is None:
        return cfg
    if not Path(cfg.resume).is_file():
        raise FileNotFoundError(f"--resume: no checkpoint at {cfg.resume}")
    side = Path(cfg.resume).with_suffix(".json")
    if not side.is_file():
        return cfg
    meta = json.loads(side.read_text())
    trained, reserve = meta.get("actions", "box"), bool(meta.get("reserve", False))
    if trained != cfg.actions:
        print(f"resuming a run trained with --actions {trained}; using it")
        cfg = dataclasses.replace(cfg, actions=trained)
    if reserve != cfg.reserve:
        print(f"resuming a run trained {'with' if reserve else 'without'} --reserve; "
              "keeping that")
        cfg = dataclasses.replace(cfg, reserve=reserve)
    return cfg


def _run_meta(cfg) -> tuple[dict, dict]:
    """``(env_kwargs, meta)``: the training env's settings and the sidecar's record."""
    env_kwargs = {"protocol": cfg.start_protocol, "path_cost_per_m": cfg.path_cost_per_m}
    if cfg.protocol_budget > 0:
        env_kwargs["protocol_budget"] = cfg.protocol_budget
    config = {k: (str(v) if isinstance(v, Path) else v)
              for k, v in dataclasses.asdict(cfg).items()}
    meta = {"command": "python train.py " + " ".join(cfg.argv), "seed": cfg.seed,
            "config": config, "env_kwargs": env_kwargs, "start_protocol": cfg.start_protocol,
            "train_seeds": list(train_seeds(cfg)), "perception": cfg.perception,
            "population": cfg.population,
            "actions": cfg.actions, "reserve": cfg.reserve}
    return env_kwargs, meta


def _new_model(cfg, venv) -> PPO:
    """A fresh PPO whose initial policy seldom stops, so that early episodes explore
    more than one segment: menu, stop logit -2 (P(stop) 1.9 % among 8 choices); box,
    mean of the stop action -1 (P(stop) 16 %)."""
    model = PPO("MultiInputPolicy", venv, learning_rate=cfg.learning_rate,
                n_steps=cfg.n_steps, batch_size=cfg.batch_size, n_epochs=cfg.n_epochs,
                gamma=cfg.gamma, gae_lambda=0.95, ent_coef=cfg.ent_coef, seed=cfg.seed,
                policy_kwargs={"features_extractor_class": SweepFeatures,
                               "net_arch": {"pi": [64, 64], "vf": [64, 64]}},
                tensorboard_log=str(cfg.out / "tb"), device="cpu", verbose=0)
    with torch.no_grad():
        if cfg.actions == "menu":
            model.policy.action_net.bias[-1] = -2.0
        else:
            model.policy.action_net.bias[3] = -1.0
    return model


def init_policy(model: PPO, path: Path) -> None:
    """Copy the policy weights (features, actor, critic) of the PPO saved at ``path``
    into ``model``, which keeps its own settings and optimiser. ValueError naming both
    spaces where the saved policy's observation or action space is not ``model``'s."""
    src = PPO.load(path, device="cpu")
    for name in ("observation_space", "action_space"):
        if getattr(src, name) != getattr(model, name):
            raise ValueError(f"--init {path}: its {name.replace('_', ' ')} "
                             f"{getattr(src, name)} is not this run's {getattr(model, name)}")
    model.policy.load_state_dict(src.policy.state_dict())


def _model_and_env(cfg, env_kwargs: dict) -> tuple[PPO, VecMonitor]:
    """The PPO (resumed from ``cfg.resume`` or new) on its monitored worker envs."""
    seeds = train_seeds(cfg)
    fns = [_make_env(s, cfg.perception, env_kwargs, cfg.seed * 100 + i, cfg.actions,
                     cfg.population, cfg.reserve)
           for i, s in enumerate(worker_seeds(cfg.n_envs, seeds,
                                              CACHE_SIZE if len(seeds) <= 16 else None))]
    venv = _vec_env(cfg, fns)
    model = None
    if cfg.resume is not None:
        model = PPO.load(cfg.resume, env=venv, device="cpu",
                         tensorboard_log=str(cfg.out / "tb"))
        print(f"resumed from {cfg.resume} at step {model.num_timesteps}")
    # One monitor file per (re)start, named by its first step, so a resume keeps the past.
    start_step = 0 if model is None else model.num_timesteps
    venv = VecMonitor(venv, str(cfg.out / f"monitor_{start_step:09d}.monitor.csv"))
    venv.seed(cfg.seed)
    if model is not None:
        model.set_env(venv)
    else:
        model = _new_model(cfg, venv)
        if cfg.init is not None:
            init_policy(model, cfg.init)
            print(f"policy weights from {cfg.init}")
    return model, venv


def _learn(cfg, model: PPO, venv, env_kwargs: dict, meta: dict) -> tuple[HeldOutEval, dict]:
    """Train to ``cfg.total_timesteps``, save ``last.zip`` and evaluate the final policy
    (unless just evaluated); closes ``venv``. Returns the evaluation callback and the
    throughput of this (re)start: its first step, env steps, seconds of ``learn``
    (rollouts, updates and the periodic held-out evaluations) and env steps per second
    of it."""
    remaining = cfg.total_timesteps - model.num_timesteps
    callbacks = _callbacks(cfg, env_kwargs, meta)
    held_out = callbacks[1]
    start_step, t0 = int(model.num_timesteps), time.perf_counter()
    try:
        if remaining > 0:
            model.learn(remaining, callback=callbacks, progress_bar=cfg.progress_bar,
                        reset_num_timesteps=cfg.resume is None, tb_log_name="ppo")
        learn_s = time.perf_counter() - t0
        steps = int(model.num_timesteps) - start_step
        speed = {"start_step": start_step, "env_steps": steps, "learn_s": round(learn_s, 1),
                 "env_steps_per_s": round(steps / learn_s, 2) if steps else None}
        save_policy(model, cfg.out / "checkpoints" / "last.zip",
                    {**meta, "num_timesteps": int(model.num_timesteps)})
        if held_out.last != model.num_timesteps:
            held_out.model = model
            held_out.num_timesteps = model.num_timesteps
            held_out.run()
    finally:
        venv.close()
    return held_out, speed


def _log_throughput(out: Path, speed: dict) -> None:
    """Add this (re)start's row (:func:`_learn`'s throughput) to ``<out>/throughput.csv``
    (the file is rewritten atomically)."""
    path = out / "throughput.csv"
    old = path.read_text() if path.exists() else ",".join(speed) + "\n"
    write_text_atomic(path, old + ",".join(str(v) for v in speed.values()) + "\n")


def run_training(cfg) -> dict:
    """Train (or resume) PPO as configured by ``cfg`` (:class:`train.TrainConfig`)."""
    t_start = time.perf_counter()
    cfg.out.mkdir(parents=True, exist_ok=True)
    cfg = _resume_actions(cfg)
    # A resume keeps the run's own config.toml (its repeat trains from scratch) and
    # writes what the resume was run with beside it.
    name = "config.toml" if cfg.resume is None else "config_resume.toml"
    write_config(cfg, cfg.out / name, "python train.py")
    torch.set_num_threads(max(1, cfg.torch_threads))
    env_kwargs, meta = _run_meta(cfg)
    model, venv = _model_and_env(cfg, env_kwargs)
    held_out, speed = _learn(cfg, model, venv, env_kwargs, meta)
    _log_throughput(cfg.out, speed)
    plot_curve(cfg.out, cfg.perception)
    best = cfg.out / "best.zip"
    table = final_table(cfg, env_kwargs, best) if cfg.final_eval else None
    result = {"num_timesteps": int(model.num_timesteps), "best": str(best),
              "best_eval_quality": held_out.best, "table": str(table) if table else None,
              **speed, "wall_s": round(time.perf_counter() - t_start, 1)}
    if cfg.ship:
        ship(cfg, best, {**meta, "train_wall_s": result["wall_s"]})
        result["shipped"] = str(POLICY_FILE)
    print(json.dumps(result, indent=1))
    return result
