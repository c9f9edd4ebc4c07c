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
#: Metric names of each level in ``info["levels"]`` (NaN while the level is unseen).
LEVEL_METRICS = ("cd", "emd", "f1", "cd_mm", "emd_mm", "f1_mm")
#: Episode metrics of ``info["final"]`` (their mean over L1..L5 and per level).
FINAL_METRICS = ("cd", "emd", "f1")
#: Width (characters) of each text field of ``info``: a 0-d fixed-width numpy string
#: array (never an object), so that infos stack in vector envs; a longer patient key
#: keeps its last characters.
TEXT_WIDTH = {"end_reason": 16, "protocol": 16, "orientation": 16, "patient": 256}
NAN = float("nan")


def text(name: str, value: str | None) -> np.ndarray:
    """``value`` ("" for None) as the 0-d ``<U{TEXT_WIDTH[name]}`` array of ``info``."""
    value = "" if value is None else str(value)
    width = TEXT_WIDTH[name]
    return np.array(value[-width:], dtype=f"<U{width}")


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


def world_xy(normalized: np.ndarray, region_m: np.ndarray) -> np.ndarray:
    """The inverse of :func:`normalized_xy`: [-1, 1] over the region -> world x-y (m)."""
    lo, hi = np.asarray(region_m, dtype=np.float64)
    return lo + 0.5 * (np.asarray(normalized) + 1.0) * (hi - lo)


def vector(env) -> np.ndarray:
    """(22,) float32 observation vector of ``env`` (a reset LumbarSweepEnv)."""
    cfg, est = env.config, env.estimate
    lim = cfg.force_limit_n
    counts = [est.levels[lv].n_points / cfg.n_surface_points if lv in est.levels else 0.0
              for lv in LUMBAR]
    spread = [est.levels[lv].uncertainty_mm / cfg.uncertainty_scale_mm if lv in est.levels
              else 1.0 for lv in LUMBAR]
    f_mean, f_max, _ = (0.0 if not np.isfinite(v) else v for v in env.last_force)
    region = env.patient.region_m
    vec = np.array([*normalized_xy(env.xy, region),
                    1.0 if env.orientation == "sagittal" else -1.0,
                    f_mean / lim, env.path_m / env.budget_m,
                    (env.budget_m - env.path_m) / env.budget_m, env.steps / env.step_limit,
                    *normalized_xy(env.start_xy, region), *normalized_xy(env.end_xy, region),
                    *counts, *spread, f_max / lim])
    vec = np.clip(np.nan_to_num(vec, nan=0.0, posinf=1.0, neginf=-1.0), -1.0, 1.0)
    return vec.astype(np.float32)


def level_info(env) -> dict[str, dict]:
    """Per level: ``seen`` (bool), ``quality`` (float), ``n_points`` (int),
    ``uncertainty_mm`` (the calibrated expected RMS error), ``spread_mm`` (the network's
    raw posterior spread) and the metrics of :data:`LEVEL_METRICS` (float, NaN while unseen;
    ``emd`` and ``emd_mm`` NaN until the episode has ended)."""
    cfg, out = env.config, {}
    for lv in LUMBAR:
        est, m = env.estimate.levels.get(lv), env.scores.get(lv)
        row = {"seen": False, "quality": 0.0, "n_points": 0, "uncertainty_mm": NAN,
               "spread_mm": NAN,
               **dict.fromkeys(LEVEL_METRICS, NAN)}
        if est is not None and m is not None:
            row.update(seen=True, n_points=int(est.n_points),
                       quality=level_quality(m, cfg.reward_metric, cfg.cd_scale_mm),
                       uncertainty_mm=float(est.uncertainty_mm),
                       spread_mm=float(est.spread_mm),
                       **{k: NAN if m.get(k) is None else float(m[k]) for k in LEVEL_METRICS})
        out[lv] = row
    return out


def final_figures(levels: dict[str, dict]) -> dict[str, float | int]:
    """The episode's metrics from its last ``info["levels"]``: per level ``{m}_{Lk}``
    (NaN if unseen), their mean ``m`` over L1..L5 and ``levels_unseen``.

    A level the scan never saw has no completion: it enters the mean CD and EMD at the
    worst value of that metric over the levels seen in the same episode (F1 at 0), so
    that skipping a vertebra never looks better than scanning it badly; with no level
    seen, the mean CD and EMD are NaN (F1 0)."""
    out: dict[str, float | int] = {}
    seen = [lv for lv in LUMBAR if levels[lv]["seen"]]
    for m in FINAL_METRICS:
        vals = np.array([levels[lv][m] for lv in LUMBAR], dtype=np.float64)
        out.update({f"{m}_{lv}": float(v) for lv, v in zip(LUMBAR, vals, strict=True)})
        if m == "f1":
            filled = np.where(np.isnan(vals), 0.0, vals)
        elif seen:
            filled = np.where(np.isnan(vals), np.nanmax(vals), vals)
        else:
            filled = np.full(len(LUMBAR), NAN)
        out[m] = float(filled.mean())
    out["levels_unseen"] = len(LUMBAR) - len(seen)
    return out


def final_info(env, levels: dict[str, dict]) -> dict:
    """``info["final"]``: the flat figures of an episode that has just ended (the row of
    the evaluation tables)."""
    return {**final_figures(levels), "quality": float(env.quality),
            "return": float(env.episode_return), "path_m": float(env.path_m),
            "scan_time_s": float(env.scan_time_s), "frames": int(env.frames),
            "steps": int(env.steps), "force_max_n": float(env.episode_force_max_n),
            "end_reason": text("end_reason", env.end_reason)}


def info(env, r_quality: float, r_path: float, step_path: float, frames: int) -> dict:
    """The ``info`` dict of a reset or step (see the Info section of the env's
    docstring): the same keys and dtypes at every step (floats NaN for "not yet", text
    as fixed-width string arrays), and ``final`` once the episode has ended."""
    def finite(v):
        return float(v) if np.isfinite(v) else NAN

    levels = level_info(env)
    out = {
        "levels": levels, "quality": float(env.quality),
        "reward_quality": float(r_quality), "reward_path": float(r_path),
        "path_m": float(env.path_m), "path_left_m": float(env.budget_m - env.path_m),
        "path_budget_m": float(env.budget_m), "scan_time_s": float(env.scan_time_s),
        "step_path_m": float(step_path), "steps": int(env.steps),
        "frames": int(env.frames), "frames_step": int(frames),
        "force_mean_n": finite(env.last_force[0]), "force_max_n": finite(env.last_force[1]),
        "force_min_n": finite(env.last_force[2]),
        "episode_force_max_n": float(env.episode_force_max_n),
        "end_reason": text("end_reason", env.end_reason),
        "patient": text("patient", env.patient.key),
        "start_offset": int(env.start_offset),
        "protocol": text("protocol", env.episode_protocol),
        "probe_xy_m": np.asarray(env.xy, dtype=np.float64).copy(),
        "orientation": text("orientation", env.orientation),
    }
    if env.end_reason is not None:
        out["final"] = final_info(env, levels)
    if env.config.timings_in_info:
        out["timings_s"] = {k: float(v) for k, v in env.timings.items()}
    return out
