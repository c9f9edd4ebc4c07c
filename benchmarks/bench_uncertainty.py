"""Env step cost of the calibrated uncertainty: the same Zig-Zag episodes with and
without the error model (``error_model=False``), alternating, in one run (oracle and
learned perception); median of 3 episodes per setting.

``python -m benchmarks.bench_uncertainty [OUT.json]`` (default
``results/uncertainty_cost.json``).
"""

from __future__ import annotations

import statistics
import sys
import time

import torch

from envs.core.io import write_json_atomic
from envs.sweep.env import LumbarSweepEnv
from envs.world.patients import SyntheticPatients

REPEATS = 3


def episode_ms(env: LumbarSweepEnv) -> tuple[float, float]:
    """(wall ms per step, uncertainty-stage ms per step) of one Zig-Zag episode."""
    env.reset(seed=0, options={"protocol": "zigzag"})
    t0, steps, stage = time.perf_counter(), 0, 0.0
    for action in env.scripted_actions():
        _, _, terminated, truncated, _ = env.step(action)
        steps, stage = steps + 1, stage + env.timings["uncertainty"]
        if terminated or truncated:
            break
    return 1e3 * (time.perf_counter() - t0) / steps, 1e3 * stage / steps


def main(out_path: str = "results/uncertainty_cost.json") -> dict:
    torch.set_num_threads(1)
    out = {}
    for perception in ("oracle", "learned"):
        envs = {name: LumbarSweepEnv(patients=SyntheticPatients([300000]),
                                     perception=perception, error_model=model)
                for name, model in (("without", False), ("with", None))}
        runs = {name: [] for name in envs}
        for _ in range(REPEATS):
            for name, env in envs.items():
                runs[name].append(episode_ms(env))
        out[perception] = {name: {"step_ms": round(statistics.median(r[0] for r in rs), 2),
                                  "uncertainty_ms": round(statistics.median(r[1] for r in rs), 2)}
                           for name, rs in runs.items()}
        print(perception, out[perception], flush=True)
    write_json_atomic(out_path, out)
    return out


if __name__ == "__main__":
    main(*sys.argv[1:2])
