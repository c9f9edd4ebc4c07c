"""Env benchmark: LumbarSweepEnv steps per second (oracle and learned) with the time per
stage, gymnasium's Pusher-v5 in the same run for scale, and an optional robustness run.

``python -m benchmarks.bench_env [--out results/bench] [--repeats 5] [--robustness N]
[--vector-sizes 1,2,4,8,16] [--vector-steps 12] [--workers 2] [--vector-robustness N]
[--churn-patients K]``

Each repeat resets the env on the same patient and drives the Zig-Zag protocol from
the episode's operator points (about twenty segments of up to 40 mm), one env step per
segment; steps per second is the median over repeats of steps / wall time. Everything
runs on one core. Until the trained weights ship, freshly initialised networks of the
default sizes stand in for the U-Net, the PointNet and the completion network (the
cost of a forward pass does not depend on the weights).

The vector env (:func:`envs.sweep.vector.make_vector_env`, ``--workers`` processes, each
batching its envs' network calls) runs ``--vector-steps`` vector steps of random actions,
after three untimed ones (patients built, networks compiled),
per size N of ``--vector-sizes`` and mode (learned up to N = 8), reporting env steps per
second in total and the resident memory per env (in one process, N = 4).
``--vector-robustness N`` drives N random vector steps of 8 envs and counts exceptions,
non-finite values, the largest force and the growth of the workers' memory; with
``--churn-patients K`` its episodes draw from K patients of the varied population
(seeds 2000 on, the training patients) instead of the one benchmark patient, so that
each worker keeps dropping and loading patients as a training run does.

``--robustness N`` also runs N random actions per mode (episodes restart when they
end; the stop channel keeps its random value in 5 % of them, else it says "go on")
and records exceptions, non-finite observations or rewards, the largest contact
force against the limit, and the growth of resident memory after the first episode.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")  # one core, before NumPy loads its BLAS

import argparse  # noqa: E402
import gc  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

import envs  # noqa: E402, F401 - registers the env id
from benchmarks._common import DEFAULT_OUT, pretrained_or_fresh, write_report  # noqa: E402
from completion.model import ShapeCompleter  # noqa: E402
from envs.sweep.env import STAGES, LumbarSweepEnv  # noqa: E402
from envs.sweep.vector import make_vector_env  # noqa: E402
from envs.world.patients import SyntheticPatients  # noqa: E402
from perception.levels import LevelClassifier  # noqa: E402
from perception.segmentation import BoneSegmenter  # noqa: E402

#: Share of the random actions whose stop channel is left as drawn.
STOP_SHARE = 0.05


def _components(perception: str) -> dict:
    """The shipped networks where their weights exist, else fresh ones (seeded)."""
    out, fresh = {}, []
    for name, cls, kw in (("completer", ShapeCompleter, {}),
                          ("segmenter", BoneSegmenter, {"device": "cpu"}),
                          ("level_classifier", LevelClassifier, {"device": "cpu"})):
        if name != "completer" and perception == "oracle":
            continue
        out[name], is_fresh = pretrained_or_fresh(cls, **kw)
        if is_fresh:
            fresh.append(name)
    return {"components": out, "fresh": fresh}


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def bench_mode(perception: str, source, repeats: int) -> dict:
    comp = _components(perception)
    env = LumbarSweepEnv(patients=source, perception=perception, **comp["components"])
    rates, per_stage = [], {s: [] for s in STAGES}
    steps_ep = 0
    for rep in range(repeats + 1):  # the first episode warms caches up
        env.reset(seed=rep)
        actions = env.scripted_actions("zigzag")
        t0, n = time.perf_counter(), 0
        for a in actions:
            _, _, term, trunc, info = env.step(a)
            n += 1
            if rep:
                for s in STAGES:
                    per_stage[s].append(env.timings[s])
            if term or trunc:
                break
        if rep:
            rates.append(n / (time.perf_counter() - t0))
            steps_ep = n
    env.close()
    return {
        "steps_per_s": statistics.median(rates), "steps_per_episode": steps_ep,
        "final_quality": info["quality"], "frames": info["frames"],
        "stage_ms_mean": {s: 1e3 * float(np.mean(v)) for s, v in per_stage.items()},
        "fresh_networks": comp["fresh"],
    }


def robustness(perception: str, source, n_actions: int, seed: int = 0) -> dict:
    comp = _components(perception)
    env = LumbarSweepEnv(patients=source, perception=perception, **comp["components"])
    env.action_space.seed(seed)
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    errors, nonfinite, episodes, force_max = [], 0, 1, 0.0
    rss0 = None
    ends: dict[str, int] = {}
    for _ in range(n_actions):
        try:
            action = env.action_space.sample()
            if rng.random() >= STOP_SHARE:
                action[3] = -1.0  # else half the random actions would stop at once
            obs, r, term, trunc, info = env.step(action)
        except Exception as exc:  # noqa: BLE001 - counting every failure is the point
            errors.append(f"{type(exc).__name__}: {exc}"[:200])
            env.reset()
            episodes += 1
            continue
        if not (np.isfinite(r) and np.isfinite(obs["vector"]).all()):
            nonfinite += 1
        force_max = max(force_max, info["episode_force_max_n"])
        if term or trunc:
            ends[info["end_reason"]] = ends.get(info["end_reason"], 0) + 1
            if rss0 is None:
                rss0 = _rss_mb()
            env.reset()
            episodes += 1
    env.close()
    return {"actions": n_actions, "episodes": episodes, "exceptions": len(errors),
            "first_errors": errors[:3], "nonfinite": nonfinite, "force_max_n": force_max,
            "force_limit_n": env.force_limit_n, "end_reasons": ends,
            "rss_growth_mb": _rss_mb() - (rss0 if rss0 is not None else _rss_mb())}


def _random_actions(rng: np.random.Generator, n: int) -> np.ndarray:
    a = rng.uniform(-1, 1, size=(n, 5)).astype(np.float32)
    a[:, 3] = np.where(rng.random(n) < STOP_SHARE, a[:, 3], -1.0)
    return a


def _tree_rss_mb(pids: list[int]) -> float:
    total = 0.0
    for pid in pids:
        with open(f"/proc/{pid}/statm") as f:
            total += int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    return total


def _make_vector(perception: str, source, n: int, workers: int | None):
    """The batched vector env over ``workers`` processes; None: Gymnasium's
    ``SyncVectorEnv`` of ``n`` single envs (the reference, one core)."""
    comp = _components(perception)["components"]
    if workers is None:
        return gym.vector.SyncVectorEnv(
            [lambda: LumbarSweepEnv(patients=source, perception=perception, **comp)] * n,
            autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
    return make_vector_env(n, patients=source, perception=perception,
                           workers=min(workers, n), **comp)


def _vector_rate(venv, n: int, steps: int, warmup: int = 3) -> float:
    rng = np.random.default_rng(0)
    venv.reset(seed=0)
    # Warm-up: the workers build their patients and compile their networks (on first
    # call, and the completion network is first called once a level has points).
    for _ in range(warmup):
        venv.step(_random_actions(rng, n))
    t0 = time.perf_counter()
    for _ in range(steps):
        venv.step(_random_actions(rng, n))
    rate = n * steps / (time.perf_counter() - t0)
    venv.close()
    return rate


def bench_vector(perception: str, source, n: int, workers: int, steps: int) -> dict:
    """Env steps per second in total of ``n`` envs under random actions: the batched
    vector env on ``workers`` processes, and (for n <= 2) SyncVectorEnv on one core."""
    out = {"n_envs": n, "workers": min(workers, n),
           "env_steps_per_s": _vector_rate(_make_vector(perception, source, n, workers),
                                           n, steps)}
    if n <= 2:
        out["sync_env_steps_per_s"] = _vector_rate(
            _make_vector(perception, source, n, None), n, steps)
    return out


def rss_per_env(spacing_m: float, n: int = 4, seed0: int = 100) -> float:
    """Resident memory (MB) each oracle env adds in one process, after a few steps; each
    env has a patient of its own (built, and cached, in this process)."""
    gc.collect()
    base = _rss_mb()
    sources = [SyntheticPatients([seed0 + i], spacing_m=spacing_m, mesh_spacing_m=spacing_m)
               for i in range(n)]
    venv = _make_vector("oracle", sources, n, 1)
    rng = np.random.default_rng(0)
    venv.reset(seed=0)
    for _ in range(3):
        venv.step(_random_actions(rng, n))
    per_env = (_rss_mb() - base) / n
    venv.close()
    return per_env


def vector_robustness(perception: str, source, steps: int, n: int, workers: int) -> dict:
    """``steps`` random vector steps of ``n`` envs: exceptions, non-finite observations
    or rewards, the largest contact force, and the workers' resident memory.

    The memory of a worker swings by 100-200 MB within a few steps (each step's
    temporary volumes), so one reading against another measures the swing, not a
    trend. The workers' RSS is read every 5 steps after a warm-up of
    ``min(50, steps // 4)`` steps; the growth is the median of the last fifth of those
    readings less the median of the first fifth.
    """
    venv = _make_vector(perception, source, n, workers)
    pids = [p.pid for p in getattr(venv, "_procs", [])] or [os.getpid()]
    rng = np.random.default_rng(1)
    venv.reset(seed=1)
    warm = min(50, steps // 4)
    errors, nonfinite, force_max, episodes, trace = [], 0, 0.0, 0, []
    for t in range(steps):
        try:
            obs, r, term, trunc, info = venv.step(_random_actions(rng, n))
        except Exception as exc:  # noqa: BLE001 - counting every failure is the point
            errors.append(f"{type(exc).__name__}: {exc}"[:200])
            venv.reset()
            continue
        nonfinite += int((~np.isfinite(r)).sum() + (~np.isfinite(obs["vector"])).any(1).sum())
        ended = term | trunc
        episodes += int(ended.sum())
        finals = info.get("final_info", {}).get("episode_force_max_n")
        live = info["episode_force_max_n"]
        force_max = max(force_max, float(np.max(live)),
                        float(np.max(finals[ended])) if finals is not None and ended.any()
                        else 0.0)
        if t >= warm and (t - warm) % 5 == 0:
            trace.append(_tree_rss_mb(pids))
    venv.close()
    k = max(1, len(trace) // 5)
    growth = float(np.median(trace[-k:]) - np.median(trace[:k])) if trace else float("nan")
    return {"vector_steps": steps, "n_envs": n, "workers": min(workers, n),
            "env_steps": steps * n, "episodes_ended": episodes, "exceptions": len(errors),
            "first_errors": errors[:3], "nonfinite": nonfinite, "force_max_n": force_max,
            "force_limit_n": 15.0, "rss_growth_mb": growth,
            "rss_min_max_mb": [float(np.min(trace)), float(np.max(trace))] if trace else None,
            "rss_trace_mb": [round(v, 1) for v in trace], "rss_every_steps": 5,
            "rss_warmup_steps": warm}


def pusher_steps_per_s(n: int = 2000) -> float:
    import gymnasium

    env = gymnasium.make("Pusher-v5")
    env.reset(seed=0)
    env.action_space.seed(0)
    t0 = time.perf_counter()
    for _ in range(n):
        _, _, term, trunc, _ = env.step(env.action_space.sample())
        if term or trunc:
            env.reset()
    rate = n / (time.perf_counter() - t0)
    env.close()
    return rate


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default=DEFAULT_OUT, help="folder for the JSON report")
    p.add_argument("--repeats", type=int, default=5, help="timed episodes per mode")
    p.add_argument("--vector-sizes", default="1,2,4,8,16",
                   help="comma-separated numbers of envs of the vector env ('' skips it)")
    p.add_argument("--vector-steps", type=int, default=12, help="timed vector steps per size")
    p.add_argument("--workers", type=int, default=2, help="processes of the vector env")
    p.add_argument("--vector-robustness", type=int, default=0, metavar="N",
                   help="also run N random vector steps of 8 oracle envs")
    p.add_argument("--churn-patients", type=int, default=0, metavar="K",
                   help="the robustness run's episodes draw from K varied patients "
                        "(0: the benchmark patient only)")
    p.add_argument("--robustness", type=int, default=0, metavar="N",
                   help="also run N random actions per mode")
    p.add_argument("--seed", type=int, default=0, help="anatomy seed of the patient")
    p.add_argument("--spacing-mm", type=float, default=1.0, help="phantom and mesh spacing")
    args = p.parse_args(argv)
    if args.churn_patients < 0:
        p.error(f"--churn-patients must be >= 0, got {args.churn_patients}")
    torch.set_num_threads(1)
    sp = args.spacing_mm * 1e-3
    source = SyntheticPatients([args.seed], spacing_m=sp, mesh_spacing_m=sp)
    t0 = time.perf_counter()
    source.get(source.keys()[0])
    figures: dict = {"patient_build_s": time.perf_counter() - t0, "spacing_mm": args.spacing_mm}
    for mode in ("oracle", "learned"):
        figures[mode] = bench_mode(mode, source, args.repeats)
        print(mode, f"{figures[mode]['steps_per_s']:.2f} steps/s",
              {k: round(v, 1) for k, v in figures[mode]["stage_ms_mean"].items()})
    figures["pusher_v5_steps_per_s"] = pusher_steps_per_s()
    print(f"Pusher-v5 {figures['pusher_v5_steps_per_s']:.0f} steps/s")
    sizes = [int(v) for v in args.vector_sizes.split(",") if v.strip()]
    for mode in ("oracle", "learned") if sizes else ():
        figures[f"vector_{mode}"] = [
            bench_vector(mode, source, n, args.workers, args.vector_steps)
            for n in sizes if mode == "oracle" or n <= 8]
        print(mode, "vector", [(r["n_envs"], round(r["env_steps_per_s"], 2))
                               for r in figures[f"vector_{mode}"]])
    if sizes:
        figures["rss_per_env_mb"] = rss_per_env(sp)
        print(f"RSS per env {figures['rss_per_env_mb']:.0f} MB")
        figures["pusher_v5_steps_per_s_after"] = pusher_steps_per_s()
    if args.vector_robustness:
        key, rsource = "vector_robustness_oracle", source
        if args.churn_patients:
            key += "_churn"
            rsource = SyntheticPatients(range(2000, 2000 + args.churn_patients),
                                        population="varied", spacing_m=sp, mesh_spacing_m=sp)
        figures[key] = vector_robustness("oracle", rsource, args.vector_robustness, 8,
                                         args.workers)
        figures[key]["patients"] = len(rsource.keys())
        print(figures[key])
    if args.robustness:
        for mode in ("oracle", "learned"):
            figures[f"robustness_{mode}"] = robustness(mode, source, args.robustness)
            print(mode, figures[f"robustness_{mode}"])
    path = write_report("env", figures, args.out)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
