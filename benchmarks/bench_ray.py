"""Ray benchmark: training-env steps per second from Ray env actors, against the same
envs in this machine's worker processes, in one run.

``python -m benchmarks.bench_ray [--address local] [--n-envs 4] [--workers 1,2]
[--steps 40] [--out results/ray]``

The envs are ``train.py``'s (oracle perception, segment menu, the training patients);
each configuration steps them with the same random menu actions through an SB3 VecEnv:
:class:`agents.ray_vec_env.RayVecEnv` over 1, 2, ... actors, and the local batched env
(:class:`envs.sweep.vector.ProcessVectorEnv` in ``train.py``'s default) over the same
number of processes. Steps per second: env steps (``--steps`` x ``--n-envs``) over the
wall time after the first step (actor and env start-up are reported apart).
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from agents.ray_cluster import connect
from agents.training import _make_env, _vec_env, worker_seeds
from envs.core.io import write_json_atomic


def _fns(n_envs: int) -> list:
    return [_make_env(s, "oracle", {"protocol": "linear"}, rank=i)
            for i, s in enumerate(worker_seeds(n_envs))]


def measure(venv, steps: int, seed: int = 0) -> dict:
    """Random menu actions for ``steps`` vector steps; start-up and stepping times."""
    rng = np.random.default_rng(seed)
    t0 = time.perf_counter()
    venv.seed(seed)
    venv.reset()
    venv.step(rng.integers(0, venv.action_space.n, venv.num_envs))
    startup = time.perf_counter() - t0
    t1 = time.perf_counter()
    for _ in range(steps):
        venv.step(rng.integers(0, venv.action_space.n, venv.num_envs))
    wall = time.perf_counter() - t1
    venv.close()
    return {"startup_s": round(startup, 2), "wall_s": round(wall, 2),
            "env_steps_per_s": round(steps * venv.num_envs / wall, 3)}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--address", default="local")
    ap.add_argument("--n-envs", type=int, default=4)
    ap.add_argument("--workers", default="1,2")
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--out", type=Path, default=Path("results/ray"))
    args = ap.parse_args(argv)
    ray = connect(args.address)
    workers = [int(w) for w in args.workers.split(",") if w]
    out = {"n_envs": args.n_envs, "steps": args.steps, "cpus": os.cpu_count(),
           "cluster_cpus": ray.cluster_resources().get("CPU"), "ray": {}, "local": {}}
    for w in workers:
        for kind in ("ray", "local"):
            cfg = SimpleNamespace(workers=w, ray=args.address if kind == "ray" else "",
                                  vec="batched")
            out[kind][w] = measure(_vec_env(cfg, _fns(args.n_envs)), args.steps)
            print(kind, w, out[kind][w], flush=True)
    if len(workers) > 1:
        out["ray_ratio"] = round(out["ray"][workers[-1]]["env_steps_per_s"]
                                 / out["ray"][workers[0]]["env_steps_per_s"], 3)
    args.out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(args.out / "ray.json", out)
    print(out)
    return out


if __name__ == "__main__":
    main()
