"""Train the PPO scanning agent on LumbarSweepEnv, then evaluate it.

Read top to bottom: the configuration (one dataclass, every field a CLI flag and a key
of the run folder's ``config.toml``), then the run. The machinery lives in ``agents/``.

    python train.py                      # the default run (finishes on a 2-core CPU)
    python train.py --total-timesteps 20000 --n-envs 2 --seed 1
    python train.py --resume runs/ppo/checkpoints/last.zip
    python train.py --ray auto --n-envs 16 --workers 16   # env workers on a Ray cluster
    python train.py --config runs/ppo/config.toml          # repeat a run (flags override)
"""

from __future__ import annotations

import importlib.util
import sys
from dataclasses import dataclass, field
from pathlib import Path

from agents.run_config import INTERNAL, opt, parse
from agents.scripted import PROTOCOLS
from agents.training import run_training
from envs.world.population import POPULATIONS


@dataclass
class TrainConfig:
    """Every knob of a training run; each field is a ``--kebab-case`` flag."""

    seed: int = opt(0, "seeds the policy, the env patients and the evaluation split")
    population: str = opt("typical", "patient population of the training and validation "
                                     "patients (envs.world.population)",
                          choices=tuple(POPULATIONS))
    train_patients: int = opt(16, "training patients (seeds from 2000); over 8 per env, a "
                                  "worker rebuilds patients as its cache turns over")
    total_timesteps: int = opt(12288, "PPO environment steps (one step = one sweep segment)")
    n_envs: int = opt(2, "training environments")
    vec: str = opt("batched", "'batched': the envs over --workers processes, their network "
                              "calls batched (envs.sweep.vector); 'subproc': one process per env")
    workers: int = opt(2, "processes of the batched vector env, or Ray actors with --ray "
                          "(at most --n-envs)")
    ray: str = opt("", "Ray cluster address ('local', 'auto' or HOST:PORT): the envs run in "
                       "--workers Ray actors over the cluster (agents.ray_vec_env); "
                       "'' (default): on this machine")
    perception: str = opt("oracle", "training fidelity: 'oracle' (true masks, levels) or 'learned'")
    eval_perception: str = opt("learned", "the evaluation always uses the learned chain")
    eval_every: int = opt(2048, "timesteps between evaluations on held-out patients")
    eval_patients: int = opt(6, "validation patients per periodic evaluation (best.zip)")
    start_protocol: str = opt("linear", "whose operator points start each episode")
    actions: str = opt("menu", "'menu': pick one of agents.segments.MENU's segments or stop; "
                               "'box': the env's 5 continuous numbers")
    reserve: bool = opt(False, "train and validate under the end reserve's shield: an action "
                               "that would leave too little path to reach the end point's "
                               "height is replaced by the longest caudal menu move that fits "
                               "(agents.reserve; evaluate the result as PPO+reserve)")
    path_cost_per_m: float = opt(0.5, "reward cost per metre of probe path")
    protocol_budget: float = opt(1.0, "path budget per episode, as a multiple of the start "
                                      "protocol's planned path (0: the env's fixed budget)")
    learning_rate: float = opt(3e-4, "Adam learning rate")
    n_steps: int = opt(128, "rollout length per env")
    batch_size: int = opt(64, "PPO minibatch size")
    n_epochs: int = opt(20, "PPO epochs per rollout")
    gamma: float = opt(0.95, "discount factor")
    ent_coef: float = opt(0.05, "entropy bonus")
    record_every: int = opt(0, "timesteps between rerun recordings of one validation episode "
                               "(recordings/step_<n>.rrd, agents' deterministic policy); "
                               "0: none")
    checkpoint_every: int = opt(512, "timesteps between checkpoints (checkpoints/last.zip)")
    torch_threads: int = opt(1, "torch threads of the learner process")
    out: Path = opt(Path("runs/ppo"), "run folder: checkpoints, TensorBoard logs, curve, table")
    resume: Path | None = opt(None, "checkpoint (.zip) to resume from; the step count continues")
    init: Path | None = opt(None, "policy (.zip) whose weights start a new run, e.g. a clone "
                                  "of agents.imitate: this run's settings and a fresh "
                                  "optimiser, the step count from 0 (not with --resume)")
    final_eval: bool = opt(True, "after training, evaluate protocols and policy (eval_table.md)")
    ship: bool = opt(False, "copy the best policy to weights/ppo_sweep.zip (+ manifest)")
    progress_bar: bool = opt(True, "show stable-baselines3's progress bar")
    verbose: bool = opt(True, "print each held-out evaluation")
    argv: tuple = field(default=(), metadata={"help": "the command line (set by parse_config)",
                                              INTERNAL: True})


def parse_config(argv: list[str] | None = None) -> TrainConfig:
    """A :class:`TrainConfig` from the defaults, ``--config FILE`` (TOML, e.g. a run
    folder's ``config.toml``) and the flags on the command line, in that order."""
    cfg, parser = parse(TrainConfig, argv, __doc__.split("\n\n")[0],
                        {"argv": tuple(sys.argv[1:] if argv is None else argv)})
    for name in ("perception", "eval_perception"):
        if getattr(cfg, name) not in ("oracle", "learned"):
            parser.error(f"--{name.replace('_', '-')} must be 'oracle' or 'learned', "
                         f"got {getattr(cfg, name)!r}")
    if cfg.vec not in ("batched", "subproc"):
        parser.error(f"--vec must be 'batched' or 'subproc', got {cfg.vec!r}")
    if cfg.actions not in ("menu", "box"):
        parser.error(f"--actions must be 'menu' or 'box', got {cfg.actions!r}")
    if cfg.start_protocol not in PROTOCOLS:
        parser.error(f"--start-protocol must be one of {PROTOCOLS}, got {cfg.start_protocol!r}")
    if cfg.resume is not None and not cfg.resume.is_file():
        parser.error(f"--resume: no checkpoint at {cfg.resume}")
    if cfg.init is not None and not cfg.init.is_file():
        parser.error(f"--init: no policy at {cfg.init}")
    if cfg.init is not None and cfg.resume is not None:
        parser.error("--init starts a new run from a policy's weights, --resume continues a "
                     "run: give one of them")
    if cfg.record_every < 0:
        parser.error(f"--record-every must be >= 0, got {cfg.record_every}")
    if cfg.record_every > 0 and importlib.util.find_spec("rerun") is None:
        parser.error("--record-every needs rerun-sdk: pip install 'robous[viz]'")
    if not 0 <= cfg.protocol_budget <= 10:
        parser.error(f"--protocol-budget must be in [0, 10], got {cfg.protocol_budget}")
    for name in ("total_timesteps", "n_envs", "workers", "n_steps", "batch_size", "n_epochs",
                 "eval_every", "eval_patients", "checkpoint_every", "torch_threads"):
        if getattr(cfg, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(cfg, name)}")
    return cfg


def main(argv: list[str] | None = None) -> int:
    cfg = parse_config(argv)
    run_training(cfg)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
