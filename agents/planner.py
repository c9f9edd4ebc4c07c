"""A non-learned adaptive baseline: greedy next-best segment on the policy's observation.

At every step :class:`GreedyPlanner` scores each entry of the segment menu
(:data:`envs.sweep.menu.MENU`) by the expected gain of the rows of the scan region it
would image, per metre of path, and takes the best; it stops when no entry gains
``stop_gain`` per metre or the path budget cannot pay for one. It reads only what a
learned policy sees: the observation's maps (coverage and the calibrated uncertainty
of the completed shape, :mod:`envs.sweep.maps`) and vector (probe position, path used
and left, the operator's points, which levels have points), plus the env's settings
(menu step, budget, region).

Gain of a map row (cranio-caudal position y): the mean calibrated uncertainty of the
completed shape in the band of columns the probe images (``band_m`` about the probe
line), plus ``unseen_gain`` where that band has never been imaged and lies in the
stretch where the lumbar spine may lie: between the operator's points, widened by
``explore_m`` beyond each. The widening is unconditional, a prior on palpation: a start
palpated an interspace caudal leaves L1 outside the operator's points, and the scan
cannot tell at first, because the level classifier names the first vertebra it meets L1
(with points and a narrow spread) and relabels only once the cloud reaches the sacrum,
when the path left can no longer buy a detour. Widening only while L1 (or L5) had no
points, or while its completed shape's spread was wide, scored far worse on the training
patients (see :class:`PlannerSettings`).

A move images the rows it passes; a fan of 30 deg images about ``fan_reach_m`` ahead
of (cranial fan) or behind (caudal fan) the probe and costs ``fan_cost_m`` of path
equivalent; a fan is not repeated in the same 10 mm cell and direction in an episode,
and a row's uncertainty gain halves with every segment of the planner that imaged it
(imaging it again adds less). While the operator's stretch down to the end point is
not all imaged, a segment must leave the path to reach it (less ``slack_m``). The
planner does not stop while L1 or L5 has no points and some entry can still run (with
L5 missing and nothing scoring, it moves on caudally, if need be by the last
millimetres of path that no menu move fits).
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from itertools import product

import numpy as np
import torch

from agents.rollout import finite_stats, run_episode
from envs.core.labels import LUMBAR
from envs.sweep.env import LumbarSweepEnv
from envs.sweep.menu import MENU, menu_actions
from envs.sweep.observation import VECTOR_FIELDS, world_xy
from envs.world.patients import SyntheticPatients
from envs.world.population import POPULATIONS

_IDX = {name: i for i, name in enumerate(VECTOR_FIELDS)}


def _point(vec: np.ndarray, name: str, region: np.ndarray) -> np.ndarray:
    """World x-y (m) of the observation vector's ``name`` point (``"probe"``,
    ``"start"``, ``"end"``)."""
    return world_xy(vec[[_IDX[f"{name}_x"], _IDX[f"{name}_y"]]], region)


@dataclass(frozen=True)
class PlannerSettings:
    """The planner's settings (metres; gains in units of the uncertainty map's scale).

    ``fan_cost_m`` and ``explore_m`` are the best of :data:`TUNE_GRID` on the first 30
    training patients of the ``varied`` population, through the learned chain
    (``python -m agents.planner --patients 30 --perception learned``, 2026-12-24): mean CD
    16.33 at a fan cost of 0.01 m (16.38 at 0.005, 48.54 at 0.03, whatever
    ``explore_m``). With the widening only while L1 or L5 had no points (the rule
    before), the same grid point scored 263.13. With the two end rules added after that
    grid (no stop while L1 or L5 has no points; the last millimetres of path spent
    caudally) the chosen point scores 14.61 on the same patients. The other defaults
    come from an earlier grid (four training patients, oracle perception, 2026-12-23)."""

    unseen_gain: float = 0.5
    explore_m: float = 0.02
    band_m: float = 0.025
    fan_reach_m: float = 0.025
    fan_cost_m: float = 0.01
    stop_gain: float = 2.0
    slack_m: float = 0.01

    def __post_init__(self) -> None:
        for name in ("unseen_gain", "explore_m", "band_m", "fan_reach_m", "fan_cost_m",
                     "stop_gain", "slack_m"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {v}")


class GreedyPlanner:
    """Greedy next-best-segment planner over the menu (stable-baselines3's ``predict``
    signature; returns the continuous env's (5,) action). ``env`` is the env it acts
    on (its settings and scan region are read, never its ground truth)."""

    def __init__(self, env, settings: PlannerSettings | None = None) -> None:
        self.env = env.unwrapped
        self.settings = settings or PlannerSettings()
        cfg = self.env.config
        self.table = menu_actions(cfg.max_step_m, cfg.max_tilt_rad, MENU)
        self._fans: set[tuple[int, int]] = set()  # (y cell of 10 mm, direction) fanned
        self._visits: np.ndarray | None = None  # times each map row was imaged

    def _rows(self, y0: float, y1: float, region: np.ndarray, h: int) -> np.ndarray:
        """Map rows (row 0 cranial) whose centres lie within [min, max] of y0, y1 (m)."""
        lo, hi = sorted((y0, y1))
        centres = region[1, 1] - (np.arange(h) + 0.5) * (region[1, 1] - region[0, 1]) / h
        return np.flatnonzero((centres >= lo) & (centres <= hi))

    def row_gain(self, observation) -> np.ndarray:
        """(H,) expected gain of imaging each map row (see the module docstring)."""
        s, env = self.settings, self.env
        maps, vec = observation["maps"], observation["vector"]
        region = np.asarray(env.patient.region_m, dtype=np.float64)
        _, h, w = maps.shape
        px = _point(vec, "probe", region)[0]
        xs = region[0, 0] + (np.arange(w) + 0.5) * (region[1, 0] - region[0, 0]) / w
        band = np.abs(xs - px) <= s.band_m
        unc = maps[3][:, band].astype(np.float64) / 255.0
        covered = (maps[0][:, band] > 0).mean(axis=1)
        gain = unc.mean(axis=1)
        if self._visits is not None and len(self._visits) == h:
            gain *= 0.5 ** self._visits  # what imaging a row again still adds

        y_start, y_end = _point(vec, "start", region)[1], _point(vec, "end", region)[1]
        top, bottom = max(y_start, y_end), min(y_start, y_end)
        top, bottom = top + s.explore_m, bottom - s.explore_m
        span = self._rows(bottom, top, region, h)
        gain[span] += s.unseen_gain * (1.0 - covered[span])
        return gain

    def _caudal_target(self, observation) -> float | None:
        """World y (m) of the lowest row of the operator's stretch (to the end point)
        not imaged yet, or None when all of it is."""
        maps, vec = observation["maps"], observation["vector"]
        region = np.asarray(self.env.patient.region_m, dtype=np.float64)
        h = maps.shape[1]
        y_end = _point(vec, "end", region)[1]
        rows = self._rows(y_end, region[1, 1], region, h)
        todo = rows[~(maps[0][rows] > 0).any(axis=1)]
        if not len(todo):
            return None
        return float(region[1, 1] - (todo.max() + 0.5) * (region[1, 1] - region[0, 1]) / h)

    def scores(self, observation) -> np.ndarray:
        """(len(MENU),) gain per metre of each menu entry (-inf where it cannot run)."""
        s, env = self.settings, self.env
        vec = observation["vector"]
        region = np.asarray(env.patient.region_m, dtype=np.float64)
        h = observation["maps"].shape[1]
        gain = self.row_gain(observation)
        y = _point(vec, "probe", region)[1]
        left = self._path_left()
        target = self._caudal_target(observation)
        out = np.full(len(MENU), -np.inf)
        for k, (_, dy, _, tilt_deg) in enumerate(MENU):
            if abs(dy) > left + 1e-9:
                continue
            y_end = float(np.clip(y + dy, region[0, 1], region[1, 1]))
            # keep the path to reach the end point's stretch while it is not imaged
            if target is not None and left - abs(dy) < (y_end - target) - s.slack_m:
                continue
            rows = set(self._rows(y, y_end, region, h).tolist()) if dy != 0 else set()
            if tilt_deg != 0:
                if self._fan_key(y, tilt_deg) in self._fans:
                    continue  # fanned here already: the same fan images the same rows
                ahead = s.fan_reach_m * np.sign(tilt_deg)
                rows |= set(self._rows(y, y + ahead, region, h).tolist())
            cost = abs(y_end - y) + (s.fan_cost_m if tilt_deg != 0 else 0.0)
            if cost > 0 and rows:
                out[k] = float(gain[sorted(rows)].sum()) / cost
        return out

    def _path_left(self) -> float:
        """Path (m) the episode's budget has left."""
        return float(self.env.budget_m - self.env.path_m)

    def _toward_end(self) -> int | None:
        """The longest plain caudal move of the menu the path left pays for, or None."""
        left = self._path_left()
        moves = [(dy, k) for k, (_, dy, _, tilt) in enumerate(MENU)
                 if tilt == 0 and dy < 0 and -dy <= left + 1e-9]
        return min(moves)[1] if moves else None

    def _rest_caudally(self) -> np.ndarray | None:
        """The env action moving the probe caudally by all the path left (more than
        1 mm, less than the menu's shortest move), or None."""
        left = self._path_left()
        if left <= 1e-3:
            return None
        action = self.table[0].copy()  # a plain caudal move of the menu, shortened
        action[1] = -min(left, self.env.config.max_step_m) / self.env.config.max_step_m
        return action

    @staticmethod
    def _fan_key(y_m: float, tilt_deg: float) -> tuple[int, int]:
        return int(np.floor(y_m / 0.01)), int(np.sign(tilt_deg))

    def predict(self, observation, deterministic: bool = True):
        h = observation["maps"].shape[1]
        if self.env.steps == 0 or self._visits is None:
            self._fans.clear()  # a new episode
            self._visits = np.zeros(h)
        sc = self.scores(observation)
        k = int(np.argmax(sc))
        vec = observation["vector"]
        no_l5 = vec[_IDX[f"points_{LUMBAR[-1]}"]] <= 0
        if np.isfinite(sc[k]):
            if sc[k] < self.settings.stop_gain and not (
                    no_l5 or vec[_IDX[f"points_{LUMBAR[0]}"]] <= 0):
                return self.table[-1].copy(), None  # nothing worth its path: stop
        else:
            # nothing scores: straight on toward the end point while its stretch is not
            # all imaged or L5 has no points (by the rest of the path when no menu move
            # fits), else nothing it can pay for: stop
            onward = no_l5 or self._caudal_target(observation) is not None
            fallback = self._toward_end() if onward else None
            if fallback is None:
                rest = self._rest_caudally() if onward else None
                return (self.table[-1].copy() if rest is None else rest), None
            k = fallback
        region = np.asarray(self.env.patient.region_m, dtype=np.float64)
        y = float(_point(vec, "probe", region)[1])
        dy, tilt_deg = MENU[k][1], MENU[k][3]
        self._visits[self._rows(y, y + dy, region, h)] += 1
        if tilt_deg != 0:
            self._fans.add(self._fan_key(y, tilt_deg))
            ahead = self.settings.fan_reach_m * np.sign(tilt_deg)
            self._visits[self._rows(y, y + ahead, region, h)] += 1
        return self.table[k].copy(), None


#: The settings grid of :func:`tune` (every combination is run).
TUNE_GRID = {"fan_cost_m": (0.005, 0.01, 0.03), "explore_m": (0.02, 0.03)}


def tune(env, patients: list[str], grid: dict | None = None, seed: int = 0,
         progress: bool = True) -> tuple[PlannerSettings, list[dict]]:
    """The :class:`PlannerSettings` of lowest mean CD over ``patients`` (keys of
    ``env``'s source; training patients, never the evaluation's) among the
    combinations of ``grid`` (:data:`TUNE_GRID`), and one row per combination."""
    grid = TUNE_GRID if grid is None else grid
    names = sorted(grid)
    rows = []
    for values in product(*(grid[n] for n in names)):
        settings = PlannerSettings(**dict(zip(names, values, strict=True)))
        cds = [run_episode(env, GreedyPlanner(env, settings), patient=k, seed=seed,
                           start_protocol="linear")["cd"] for k in patients]
        rows.append({**dict(zip(names, values, strict=True)),
                     "cd": finite_stats(cds)[0]})
        if progress:
            print(rows[-1], flush=True)
    best = min(rows, key=lambda r: r["cd"])
    return PlannerSettings(**{n: best[n] for n in names}), rows


def parse_grid(items: list[str]) -> dict[str, tuple[float, ...]]:
    """``["NAME=V1,V2", ...]`` -> ``{NAME: (V1, V2)}`` for :func:`tune`; ValueError naming
    an entry whose NAME is not a :class:`PlannerSettings` field or whose values are not
    numbers."""
    names = set(PlannerSettings.__dataclass_fields__)
    grid = {}
    for item in items:
        name, _, values = item.partition("=")
        if name not in names or not values:
            raise ValueError(f"--grid entries are NAME=V1,V2 with NAME one of "
                             f"{sorted(names)}, got {item!r}")
        try:
            grid[name] = tuple(float(v) for v in values.split(","))
        except ValueError:
            raise ValueError(f"--grid {name}: values must be numbers, got {values!r}") from None
    return grid


def main(argv: list[str] | None = None) -> dict:
    """``python -m agents.planner``: tune the settings on training patients."""
    p = argparse.ArgumentParser(description="Tune the greedy planner on training patients.")
    p.add_argument("--population", choices=sorted(POPULATIONS), default="varied")
    p.add_argument("--patients", type=int, default=6)
    p.add_argument("--first-seed", type=int, default=2000,
                   help="first training seed (PPO's training seeds start at 2000)")
    p.add_argument("--perception", choices=("learned", "oracle"), default="learned")
    p.add_argument("--grid", nargs="+", metavar="NAME=V1,V2", default=None,
                   help="settings to try (every combination; the others at their "
                        "defaults), e.g. fan_cost_m=0.005,0.01 explore_m=0.02,0.04; "
                        "default TUNE_GRID")
    a = p.parse_args(argv)
    try:
        grid = parse_grid(a.grid) if a.grid else None
    except ValueError as exc:
        p.error(str(exc))
    torch.set_num_threads(1)
    src = SyntheticPatients(range(a.first_seed, a.first_seed + a.patients),
                            population=a.population)
    env = LumbarSweepEnv(patients=src, perception=a.perception, protocol="linear",
                         path_cost_per_m=0.5, protocol_budget=1.0)
    best, rows = tune(env, src.keys(), grid)
    print(f"best: {best}")
    return {"best": best, "rows": rows}


if __name__ == "__main__":
    main()
