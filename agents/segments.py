"""Trained menu policies on the continuous env: :class:`MenuPolicy`.

The menu itself (:data:`envs.sweep.menu.MENU`), the wrapper that puts it on an env
(:class:`envs.sweep.menu.SegmentActions`) and the registered menu env
(``RoboUS/LumbarSweepMenu-v1``) live in :mod:`envs.sweep.menu`. :class:`MenuPolicy`
wraps a policy trained on the menu so that its ``predict`` returns the env's own
(5,) actions: the evaluation runs every policy on the same continuous env.
"""

from __future__ import annotations

import numpy as np

from envs.sweep.config import DEFAULT_MAX_TILT_RAD
from envs.sweep.menu import MENU, MOVES_ONLY, SegmentActions, env_scale_of, menu_actions, menu_for

__all__ = ["MENU", "MOVES_ONLY", "MenuPolicy", "SegmentActions", "env_scale_of",
           "menu_actions", "menu_for"]


class MenuPolicy:
    """A policy trained on :class:`SegmentActions` whose ``predict`` returns the env's
    (5,) actions (stable-baselines3's ``predict`` signature); the menu follows from the
    model's number of actions (:func:`menu_for`)."""

    def __init__(self, model, max_step_m: float,
                 max_tilt_rad: float = DEFAULT_MAX_TILT_RAD) -> None:
        self.model = model
        self.table = menu_actions(max_step_m, max_tilt_rad,
                                  menu_for(int(model.action_space.n)))

    def predict(self, observation, deterministic: bool = True):
        idx, state = self.model.predict(observation, deterministic=deterministic)
        idx = np.asarray(idx, dtype=np.int64)
        return self.table[idx], state
