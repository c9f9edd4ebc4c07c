"""Out-of-the-box RL benchmark: stable-baselines3 on the registered ids with no project
code but ``import envs``, and uniform random actions on the continuous id.

``python -m benchmarks.bench_rl_api [--out results/rl_api] [--steps 2000]
[--random-steps 300] [--algos ppo,sac,random] [--seed 0]``

- PPO (``MultiInputPolicy``) on ``RoboUS/LumbarSweepMenu-v1``, ``n_steps=256`` so that
  the budget holds several updates (SB3's default of 2,048 would update once);
- SAC (``MultiInputPolicy``) on ``RoboUS/LumbarSweep-v1``, a replay buffer of
  ``--steps`` (SB3's default of a million transitions of these image observations
  would not fit in memory);
- ``--random-steps`` uniform random actions (``env.action_space.sample()``) on
  ``RoboUS/LumbarSweep-v1``.

Every episode's return and length come from SB3's ``Monitor`` (the same wrapper SB3
adds itself). The JSON holds them per algorithm, the mean length and the mean return
of the first and the last quarter of the episodes; the PNG plots both curves.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
from stable_baselines3 import PPO, SAC
from stable_baselines3.common.monitor import Monitor

import envs  # noqa: F401  (registers the ids)
from envs.core.io import atomic_path, write_json_atomic

ALGOS = ("ppo", "sac", "random")
ENV_OF = {"ppo": envs.MENU_ENV_ID, "sac": envs.ENV_ID, "random": envs.ENV_ID}


def _make(algo: str) -> Monitor:
    return Monitor(gym.make(ENV_OF[algo]))


def run_sb3(algo: str, steps: int, seed: int) -> Monitor:
    """Train ``algo`` for ``steps`` env steps; returns its Monitor (episode records)."""
    env = _make(algo)
    if algo == "ppo":
        model = PPO("MultiInputPolicy", env, n_steps=256, batch_size=64, seed=seed)
    else:
        model = SAC("MultiInputPolicy", env, buffer_size=steps, learning_starts=100,
                    seed=seed)
    model.learn(total_timesteps=steps)
    env.close()
    return env


def run_random(steps: int, seed: int) -> Monitor:
    """``steps`` uniform random actions; returns the Monitor."""
    env = _make("random")
    env.action_space.seed(seed)
    env.reset(seed=seed)
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            env.reset()
    env.close()
    return env


def summary(monitor: Monitor, wall_s: float) -> dict:
    """Per-episode returns and lengths, their means and the first / last quarter."""
    ret = [float(r) for r in monitor.get_episode_rewards()]
    length = [int(n) for n in monitor.get_episode_lengths()]
    q = max(1, len(ret) // 4)
    return {"env_id": monitor.unwrapped.spec.id, "episodes": len(ret),
            "steps": int(sum(length)), "wall_s": wall_s,
            "mean_length": float(np.mean(length)) if length else float("nan"),
            "return_first_quarter": float(np.mean(ret[:q])) if ret else float("nan"),
            "return_last_quarter": float(np.mean(ret[-q:])) if ret else float("nan"),
            "length_first_quarter": float(np.mean(length[:q])) if ret else float("nan"),
            "length_last_quarter": float(np.mean(length[-q:])) if ret else float("nan"),
            "returns": ret, "lengths": length}


def plot(results: dict, path: Path) -> None:
    """Episode return and length against training steps, one line per algorithm."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(10, 3.6))
    for algo, res in results.items():
        x = np.cumsum(res["lengths"])
        for a, key in ((ax[0], "returns"), (ax[1], "lengths")):
            y = np.asarray(res[key], dtype=float)
            k = max(1, len(y) // 10)  # a running mean over a tenth of the episodes
            smooth = np.convolve(y, np.ones(k) / k, mode="valid")
            a.plot(x, y, ".", alpha=0.25)
            a.plot(x[k - 1:], smooth, "-", label=f"{algo} ({res['env_id']})",
                   color=a.lines[-1].get_color())
    ax[0].set(xlabel="env steps", ylabel="episode return")
    ax[1].set(xlabel="env steps", ylabel="episode length (steps)")
    ax[0].legend(fontsize=7)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("results/rl_api"))
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--random-steps", type=int, default=300)
    ap.add_argument("--algos", default=",".join(ALGOS))
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    algos = [a for a in args.algos.split(",") if a]
    bad = sorted(set(algos) - set(ALGOS))
    if bad:
        ap.error(f"unknown --algos {bad}; choose from {list(ALGOS)}")
    args.out.mkdir(parents=True, exist_ok=True)
    results = {}
    for algo in algos:
        t0 = time.perf_counter()
        mon = (run_random(args.random_steps, args.seed) if algo == "random"
               else run_sb3(algo, args.steps, args.seed))
        results[algo] = summary(mon, time.perf_counter() - t0)
        res = results[algo]
        print(f"{algo}: {res['episodes']} episodes, mean length {res['mean_length']:.2f}, "
              f"return first/last quarter {res['return_first_quarter']:.4f} / "
              f"{res['return_last_quarter']:.4f} ({res['wall_s']:.0f} s)", flush=True)
        write_json_atomic(args.out / "rl_api.json", results)
    plot(results, args.out / "rl_api.png")
    return results


if __name__ == "__main__":
    main()
