"""The env's observation vector and ``info`` dict, from its episode state.

Observation ``"vector"`` fields are :data:`VECTOR_FIELDS` (see the Observation Space
table of :class:`envs.sweep.env.LumbarSweepEnv`); ``"maps"`` come from
:class:`envs.sweep.maps.ScanMaps`.
"""

from __future__ import annotations

import math

import numpy as np

from envs.core.labels import LUMBAR

#: Index of each entry of the observation vector.
VECTOR_FIELDS = (
    "probe_x", "probe_y", "orientation", "force_mean", "path_used", "path_left", "steps_used",
    "start_x", "start_y", "end_x", "end_y",
    *(f"points_{lv}" for lv in LUMBAR), *(f"uncertainty_{lv}" for lv in LUMBAR), "force_max",
)
#: Metric names of each level in ``info["levels"]`` (None while the level is unseen).
LEVEL_METRICS = ("cd", "emd", "f1", "cd_mm", "emd_mm", "f1_mm")


def level_quality(metrics: dict | None, reward_metric: str, cd_scale_mm: float) -> float:
    """``q`` of one level in [0, 1]: 0 unseen; ``exp(-CD_mm / cd_scale_mm)`` for
    ``"cd"``; the paper's F1 for ``"f1"``."""
    if metrics is None:
        return 0.0
    if reward_metric == "f1":
        return float(metrics["f1"])
    return float(math.exp(-metrics["cd_mm"] / cd_scale_mm))


def normalized_xy(xy: np.ndarray, region_m: np.ndarray) -> np.ndarray:
    """World x-y (m) mapped to [-1, 1] over the scan region."""
    lo, hi = region_m
    return 2.0 * (np.asarray(xy) - lo) / (hi - lo) - 1.0


def vector(env) -> np.ndarray:
    """(22,) float32 observation vector of ``env`` (a reset LumbarSweepEnv)."""
    cfg, est = env.config, env.estimate
    lim = cfg.force_limit_n
    counts = [est.levels[lv].n_points / cfg.n_surface_points if lv in est.levels else 0.0
              for lv in LUMBAR]
    spread = [est.levels[lv].uncertainty_mm / cfg.spread_scale_mm if lv in est.levels else 1.0
              for lv in LUMBAR]
    f_mean, f_max, _ = (0.0 if not np.isfinite(v) else v for v in env.last_force)
    region = env.patient.region_m
    vec = np.array([*normalized_xy(env.xy, region),
                    1.0 if env.orientation == "sagittal" else -1.0,
                    f_mean / lim, env.path_m / env.budget_m,
                    (env.budget_m - env.path_m) / env.budget_m, env.steps / cfg.max_steps,
                    *normalized_xy(env.start_xy, region), *normalized_xy(env.end_xy, region),
                    *counts, *spread, f_max / lim])
    vec = np.clip(np.nan_to_num(vec, nan=0.0, posinf=1.0, neginf=-1.0), -1.0, 1.0)
    return vec.astype(np.float32)


def level_info(env) -> dict[str, dict]:
    """Per level: ``seen``, ``quality``, ``n_points``, ``uncertainty_mm`` and the metrics
    of :data:`LEVEL_METRICS` (None while unseen)."""
    cfg, out = env.config, {}
    for lv in LUMBAR:
        est, m = env.estimate.levels.get(lv), env.scores.get(lv)
        if est is None or m is None:
            out[lv] = {"seen": False, "quality": 0.0, "n_points": 0, "uncertainty_mm": None,
                       **dict.fromkeys(LEVEL_METRICS)}
        else:
            out[lv] = {"seen": True, "quality": level_quality(m, cfg.reward_metric,
                                                              cfg.cd_scale_mm),
                       "n_points": est.n_points, "uncertainty_mm": est.uncertainty_mm, **m}
    return out


def info(env, r_quality: float, r_path: float, step_path: float, frames: int) -> dict:
    """The ``info`` dict of a step (see the Info section of the env's docstring)."""
    def finite(v):
        return float(v) if np.isfinite(v) else None

    out = {
        "levels": level_info(env), "quality": float(env.quality),
        "reward_quality": float(r_quality), "reward_path": float(r_path),
        "path_m": float(env.path_m), "path_left_m": float(env.budget_m - env.path_m),
        "path_budget_m": float(env.budget_m), "scan_time_s": float(env.scan_time_s),
        "step_path_m": float(step_path), "steps": int(env.steps),
        "frames": int(env.frames), "frames_step": int(frames),
        "force_mean_n": finite(env.last_force[0]), "force_max_n": finite(env.last_force[1]),
        "force_min_n": finite(env.last_force[2]),
        "episode_force_max_n": float(env.episode_force_max_n),
        "end_reason": env.end_reason, "patient": env.patient.key,
        "protocol": env.episode_protocol,
        "probe_xy_m": [float(v) for v in env.xy], "orientation": env.orientation,
    }
    if env.config.timings_in_info:
        out["timings_s"] = dict(env.timings)
    return out
