"""A shield for scan policies: never spend the path needed to reach the end point.

The env holds a policy to a path budget (with ``protocol_budget``, the path of the
protocol between the operator's start and end points: Linear's, in the tables). A
learned policy that revisits (cranial moves, fans) can spend it before the probe reaches
the caudal end, and then L5 is barely imaged: the shipped PPO's loss against
Linear+fan on held-out patients is in those episodes (docs/results.md, 2026-12-24).
:class:`EndReserve` wraps any policy with stable-baselines3's ``predict`` that returns
the env's (5,) actions and lets an action through only if the path left after it still
carries the probe down to the end point's height; otherwise it moves the probe caudally
instead. A stop is always let through.

World frame: x to the patient's right, y cranial (metres); actions in the env's units
(``max_step_m`` per unit displacement).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np


def reserved_action(env, action, table=None, tolerance_m: float = 1e-3
                    ) -> tuple[np.ndarray, bool]:
    """``(action to take, replaced)``: ``action`` (the env's (5,)) if the path left
    after it still carries the probe down to the end point's height, else the
    replacement (:class:`EndReserve` states the rule). ``env``: the ``LumbarSweepEnv``
    (unwrapped); ``table``: the menu's (K, 5) actions whose caudal moves may replace it
    (None: a straight caudal step)."""
    a = np.asarray(action, dtype=np.float32).reshape(-1)
    cfg = env.config
    if a[3] > cfg.stop_threshold:
        return a, False
    y, y_end = float(env.xy[1]), float(env.end_xy[1])  # the probe's and the end's y (m)
    left = float(env.budget_m - env.path_m)
    d = np.array([a[0], a[1]], dtype=np.float64) * cfg.max_step_m
    if left - float(np.linalg.norm(d)) >= max(0.0, y + d[1] - y_end) - tolerance_m:
        return a, False
    room = min(max(0.0, y - y_end), left)
    if room < 1e-3:  # at the end's height, or no path left: nothing to reserve for
        return a, False
    step = caudal_step_m(room, cfg, table)
    out = a.copy()
    out[0], out[1] = 0.0, -step / cfg.max_step_m
    out[3], out[4] = -1.0, 0.0
    return out, True


def caudal_step_m(room_m: float, cfg, table=None) -> float:
    """The caudal move (m) that fills at most ``room_m``: the longest plain caudal move
    (no fan, no stop, straight down world y) of ``table`` (a menu's (K, 5) env actions)
    no longer than ``room_m``, else ``min(room_m, cfg.max_step_m)``. ``cfg``: the env's
    ``SweepConfig``."""
    fits = [] if table is None else [
        -float(r[1]) * cfg.max_step_m for r in np.asarray(table, dtype=np.float32)
        if r[3] <= cfg.stop_threshold and r[4] == 0 and r[1] < 0 and r[0] == 0
        and -float(r[1]) * cfg.max_step_m <= room_m + 1e-9]
    return max(fits) if fits else min(room_m, cfg.max_step_m)


class EndReserve:
    """``policy`` on ``env`` (a ``LumbarSweepEnv`` or a wrapper of one), shielded so
    that the path left always carries the probe down to the end point's height.

    With ``p`` the probe and ``y_end`` the end point's y (world, m), an action moving the
    probe by ``d`` passes when ``left - |d| >= max(0, p_y + d_y - y_end)`` (``left``:
    the budget left; a fan costs the few millimetres its face slides, inside the
    tolerance). Otherwise the probe moves caudally instead, in the proposed orientation
    and without a fan: by the longest plain caudal move of the policy's own menu
    (``policy.table``, e.g. :class:`agents.segments.MenuPolicy`) that is no longer than
    the distance to the end point's height and the path left, or by that distance
    (up to ``max_step_m``) for a policy without a menu. ``overrides`` counts the
    replaced actions (:func:`reserved_action`).

    The rule was chosen on 60 patients that are neither training nor test patients
    (seeds 280000-280029, typical and varied): against a variant that reserves the
    straight path to the end point itself and an allowance for each fan (which blocked
    every fan, since the budget is that straight path) and one that moves straight
    rather than by the menu (docs/results.md, 2026-12-24).
    """

    def __init__(self, policy, env, tolerance_m: float = 1e-3) -> None:
        if not callable(getattr(policy, "predict", None)):
            raise ValueError(f"policy must have a predict() method, got {type(policy).__name__}")
        _check_tolerance(tolerance_m)
        self.policy, self.env, self.tolerance_m = policy, env.unwrapped, float(tolerance_m)
        table = getattr(policy, "table", None)
        self.table = None if table is None else np.asarray(table, dtype=np.float32)
        self.overrides = 0

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        action, state = self.policy.predict(observation, deterministic=deterministic)
        out, replaced = reserved_action(self.env, action, self.table, self.tolerance_m)
        self.overrides += int(replaced)
        return out, state


class ReserveActions(gym.ActionWrapper):
    """The rule of :class:`EndReserve` as part of the env, for training under it: every
    (5,) action of the wrapped ``LumbarSweepEnv`` goes through :func:`reserved_action`
    (the replacements by the longest fitting caudal move of ``table``, e.g.
    ``envs.sweep.menu.menu_actions(...)``, or a straight caudal step). Put a discrete
    menu on top with ``envs.sweep.menu.SegmentActions(ReserveActions(env, table))``.
    ``info["reserve_replaced"]`` says whether the step's action was replaced."""

    def __init__(self, env: gym.Env, table=None, tolerance_m: float = 1e-3) -> None:
        super().__init__(env)
        _check_tolerance(tolerance_m)
        self.table = None if table is None else np.asarray(table, dtype=np.float32)
        self.tolerance_m = float(tolerance_m)
        self._replaced = False

    def action(self, action) -> np.ndarray:
        out, self._replaced = reserved_action(self.env.unwrapped, action, self.table,
                                              self.tolerance_m)
        return out

    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        return obs, reward, terminated, truncated, {**info, "reserve_replaced": self._replaced}


def _check_tolerance(tolerance_m: float) -> None:
    if not (np.isfinite(tolerance_m) and tolerance_m >= 0):
        raise ValueError(f"tolerance_m must be >= 0, got {tolerance_m}")
