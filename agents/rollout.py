"""Run one episode of :class:`envs.sweep.env.LumbarSweepEnv` under a scripted protocol
or a trained policy, and summarise it as one row of the evaluation tables.

A row holds per level (L1..L5) the paper's CD, EMD and F1 of the final completed shape
against the true vertebra, their mean over the five levels, the path length (m), the
simulated scan time (s) and the frames acquired: the env's ``info["final"]``
(:func:`envs.sweep.observation.final_figures` says how a level the scan never saw
enters the means).
"""

from __future__ import annotations

import time
from typing import Any, Protocol

import numpy as np

from envs.core.labels import LUMBAR

METRICS = ("cd", "emd", "f1")


class Policy(Protocol):
    """Anything with stable-baselines3's ``predict(obs, deterministic=...)``."""

    def predict(self, observation, deterministic: bool = True) -> tuple[Any, Any]: ...


def finite_stats(values) -> tuple[float, float, int]:
    """``(mean, sample SD, n)`` of the finite values (None and NaN, e.g. the CD of a scan
    that saw no level, are left out); NaN mean and SD when there is none."""
    v = np.array([np.nan if x is None else x for x in values], dtype=float)
    v = v[np.isfinite(v)]
    if not len(v):
        return float("nan"), float("nan"), 0
    return float(v.mean()), float(v.std(ddof=1)) if len(v) > 1 else 0.0, len(v)


def summarise(info: dict) -> dict[str, Any]:
    """The row of one finished episode from its last ``info`` (its ``final`` figures,
    :func:`envs.sweep.observation.final_info`; a level's metric is None where the scan
    never saw it)."""
    final = info["final"]
    row: dict[str, Any] = {"patient": str(info["patient"]),
                           "start_offset": int(info["start_offset"])}
    for m in METRICS:
        for lv in LUMBAR:
            v = float(final[f"{m}_{lv}"])
            row[f"{m}_{lv}"] = None if np.isnan(v) else v
        row[m] = float(final[m])
    row.update(levels_unseen=int(final["levels_unseen"]), path_m=float(final["path_m"]),
               scan_time_s=float(final["scan_time_s"]), frames=int(final["frames"]),
               steps=int(final["steps"]), quality=float(final["quality"]),
               end_reason=str(final["end_reason"]), force_max_n=float(final["force_max_n"]))
    return row


def run_episode(env, policy: str | Policy, *, patient: str | None = None, seed: int = 0,
                start_protocol: str = "zigzag", trace: list | None = None) -> dict[str, Any]:
    """Run one episode and return its :func:`summarise` row (plus ``policy``, ``seed``).

    Args:
        env: a ``LumbarSweepEnv`` (wrapped or not).
        policy: a protocol name of :data:`agents.scripted.PROTOCOLS`, whose actions are
            planned from the episode's operator points of that protocol, or a policy
            with ``predict`` (stable-baselines3), run deterministically from the
            operator points of ``start_protocol``.
        patient: key of the patient in the env's source (default: drawn from ``seed``).
        seed: reset seed (operator error, tracking noise, sampled completions).
        trace: if a list, gets the probe's world x-y (m) after the reset and after each
            step, each with the step's fan tilt (the action's fifth entry; 0 at reset):
            ``(x, y, tilt)`` tuples.

    Raises:
        ValueError: from the env's reset, for a protocol it does not know.
    """
    options: dict[str, Any] = {}
    if patient is not None:
        options["patient"] = patient
    scripted = isinstance(policy, str)
    options["protocol"] = policy if scripted else start_protocol
    obs, info = env.reset(seed=seed, options=options)
    if trace is not None:
        trace.append((*np.asarray(info["probe_xy_m"], dtype=float), 0.0))
    actions = env.unwrapped.scripted_actions(policy) if scripted else None
    done, t = False, 0
    while not done:
        if scripted:
            action = actions[min(t, len(actions) - 1)]
        else:
            action, _ = policy.predict(obs, deterministic=True)
        obs, _, terminated, truncated, info = env.step(action)
        if trace is not None:
            trace.append((*np.asarray(info["probe_xy_m"], dtype=float),
                          float(np.asarray(action, dtype=float).reshape(-1)[4])))
        done = terminated or truncated
        t += 1
    row = summarise(info)
    row.update(policy=policy if scripted else "ppo", seed=int(seed))
    return row


def named_episode(env, policy: str | Policy, name: str, *, patient: str, seed: int,
                  start_protocol: str) -> dict[str, Any]:
    """:func:`run_episode` as a row of the evaluation tables: ``policy`` set to ``name``
    and ``wall_s`` the episode's wall time (s)."""
    t0 = time.perf_counter()
    before = getattr(policy, "overrides", None)  # a shield's count of replaced actions
    row = run_episode(env, policy, patient=patient, seed=seed, start_protocol=start_protocol)
    row["policy"] = name
    row["wall_s"] = time.perf_counter() - t0
    if before is not None:
        row["overrides"] = int(policy.overrides - before)
    return row
