"""Env benchmark: LumbarSweepEnv steps per second (oracle and learned) with the time per
stage, gymnasium's Pusher-v5 in the same run for scale, and an optional robustness run.

``python -m benchmarks.bench_env [--out results/bench] [--repeats 3] [--robustness N]``

Each repeat resets the env on the same patient and drives the Zig-Zag protocol from
the episode's operator points (about twenty segments of up to 40 mm), one env step per
segment; steps per second is the median over repeats of steps / wall time. Everything
runs on one core. Until the trained weights ship, freshly initialised networks of the
default sizes stand in for the U-Net, the PointNet and the completion network (the
cost of a forward pass does not depend on the weights).

``--robustness N`` also runs N random actions per mode (episodes restart when they
end; the stop channel keeps its random value in 5 % of them, else it says "go on")
and records exceptions, non-finite observations or rewards, the largest contact
force against the limit, and the growth of resident memory after the first episode.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")  # one core, before NumPy loads its BLAS

import argparse  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

import envs  # noqa: E402, F401 - registers the env id
from benchmarks._common import DEFAULT_OUT, write_report  # noqa: E402
from completion.model import ShapeCompleter  # noqa: E402
from envs.core.io import WeightsError  # noqa: E402
from envs.sweep.env import STAGES, LumbarSweepEnv  # noqa: E402
from envs.world.patients import SyntheticPatients  # noqa: E402
from perception.levels import LevelClassifier  # noqa: E402
from perception.segmentation import BoneSegmenter  # noqa: E402

#: Share of the random actions whose stop channel is left as drawn.
STOP_SHARE = 0.05


def _components(perception: str) -> dict:
    """The shipped networks where their weights exist, else fresh ones (seeded)."""
    torch.manual_seed(0)
    out, fresh = {}, []
    for name, cls, kw in (("completer", ShapeCompleter, {}),
                          ("segmenter", BoneSegmenter, {"device": "cpu"}),
                          ("level_classifier", LevelClassifier, {"device": "cpu"})):
        if name != "completer" and perception == "oracle":
            continue
        try:
            out[name] = cls.pretrained(**kw)
        except WeightsError:
            out[name] = cls(**kw) if kw else cls().eval()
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
    p.add_argument("--repeats", type=int, default=3, help="timed episodes per mode")
    p.add_argument("--robustness", type=int, default=0, metavar="N",
                   help="also run N random actions per mode")
    p.add_argument("--seed", type=int, default=0, help="anatomy seed of the patient")
    p.add_argument("--spacing-mm", type=float, default=1.0, help="phantom and mesh spacing")
    args = p.parse_args(argv)
    import torch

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
    if args.robustness:
        for mode in ("oracle", "learned"):
            figures[f"robustness_{mode}"] = robustness(mode, source, args.robustness)
            print(mode, figures[f"robustness_{mode}"])
    path = write_report("env", figures, args.out)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
