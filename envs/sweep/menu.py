"""The segment menu: discrete choices over the sweep env's actions, and the env that
takes them (``RoboUS/LumbarSweepMenu-v1``).

:class:`envs.sweep.env.LumbarSweepEnv` takes any straight segment, with an optional
fan in place before it (``Box(-1, 1, (5,))``: dx, dy in units of ``max_step_m``,
orientation, stop, tilt in units of ``max_tilt_rad``). A policy that picks the next
segment from a short menu explores the scan far better in the few thousand episodes a
CPU affords than one that samples five continuous numbers. The default menu holds the
probe transverse (as the operator does), moves it along the spine (world y: +
cranial) or fans it:

| Index | Segment                                  |
|-------|------------------------------------------|
| 0     | 40 mm caudal                             |
| 1     | 20 mm caudal                             |
| 2     | 10 mm caudal                             |
| 3     | 10 mm cranial                            |
| 4     | 20 mm cranial                            |
| 5     | fan 30 deg cranially, then 40 mm caudal  |
| 6     | fan 30 deg caudally in place             |
| 7     | stop                                     |

A fan rocks the probe in place about its array axis (the env's fifth action): over the
start point a cranial fan images the top of L1, which a transverse sweep starting there
never reaches; near the sacrum a caudal fan images below the probe. Entry 5 fans and
then sweeps on, so that "fan first" and "sweep at once" are one choice apart at every
step.

:class:`LumbarSweepMenuEnv` is the env with ``Discrete(8)`` actions (everything else,
observations, rewards, info, render, is the continuous env's);
:class:`SegmentActions` puts the same menu on an env that is already made (a wrapper).
"""

from __future__ import annotations

from collections.abc import Sequence

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from envs.sweep.config import DEFAULT_MAX_TILT_RAD, SweepConfig
from envs.sweep.env import LumbarSweepEnv

#: The default menu: (dx m, dy m, orientation "transverse" | "sagittal", fan tilt deg)
#: per entry, and a final stop.
MENU: tuple[tuple[float, float, str, float], ...] = (
    (0.0, -0.04, "transverse", 0.0), (0.0, -0.02, "transverse", 0.0),
    (0.0, -0.01, "transverse", 0.0), (0.0, 0.01, "transverse", 0.0),
    (0.0, 0.02, "transverse", 0.0), (0.0, -0.04, "transverse", 30.0),
    (0.0, 0.0, "transverse", -30.0))
#: The menu of the policies trained before the env could fan (moves only).
MOVES_ONLY: tuple[tuple[float, float, str, float], ...] = MENU[:5]


def menu_actions(max_step_m: float, max_tilt_rad: float = DEFAULT_MAX_TILT_RAD,
                 menu: Sequence[tuple[float, float, str, float]] = MENU) -> np.ndarray:
    """(len(menu) + 1, 5) float32 env actions, one per menu entry, the stop last.

    Raises:
        ValueError: for a move longer than ``max_step_m`` along x or y, a tilt larger
            than ``max_tilt_rad``, or an unknown orientation.
    """
    for name, val in (("max_step_m", max_step_m), ("max_tilt_rad", max_tilt_rad)):
        if not (np.isfinite(val) and val > 0):
            raise ValueError(f"{name} must be positive, got {val}")
    rows = []
    for dx, dy, ori, tilt_deg in menu:
        if ori not in ("transverse", "sagittal"):
            raise ValueError(f"menu orientation must be 'transverse' or 'sagittal', got {ori!r}")
        if max(abs(dx), abs(dy)) > max_step_m + 1e-12:
            raise ValueError(f"menu move ({dx}, {dy}) m exceeds max_step_m {max_step_m} m")
        tilt = float(np.deg2rad(tilt_deg))
        if abs(tilt) > max_tilt_rad + 1e-9:
            raise ValueError(f"menu tilt {tilt_deg} deg exceeds max_tilt_rad {max_tilt_rad} rad")
        rows.append([dx / max_step_m, dy / max_step_m, 1.0 if ori == "sagittal" else -1.0,
                     -1.0, tilt / max_tilt_rad])
    rows.append([0.0, 0.0, 0.0, 1.0, 0.0])
    return np.asarray(rows, dtype=np.float32)


def menu_for(n_actions: int) -> tuple[tuple[float, float, str, float], ...]:
    """The menu of a policy with ``n_actions`` discrete actions (:data:`MENU`, or
    :data:`MOVES_ONLY` for policies trained before the fan)."""
    for menu in (MENU, MOVES_ONLY):
        if n_actions == len(menu) + 1:
            return menu
    raise ValueError(f"no segment menu has {n_actions} actions (known: {len(MENU) + 1}, "
                     f"{len(MOVES_ONLY) + 1})")


def env_scale_of(env_kwargs: dict) -> tuple[float, float]:
    """``(max_step_m, max_tilt_rad)`` of a ``LumbarSweepEnv`` made with ``env_kwargs``."""
    defaults = SweepConfig()
    return tuple(float(env_kwargs.get(k, getattr(defaults, k)))
                 for k in ("max_step_m", "max_tilt_rad"))


def menu_action(table: np.ndarray, action) -> np.ndarray:
    """The env action (a copy of a row of ``table``) of menu index ``action`` (an int,
    or an array of one); ValueError naming an index outside the menu."""
    flat = np.asarray(action).reshape(-1)
    if flat.size != 1 or not np.issubdtype(flat.dtype, np.integer) and \
            not float(flat[0]).is_integer():
        raise ValueError(f"a menu action is one integer index, got {action!r}")
    i = int(flat[0])
    if not 0 <= i < len(table):
        raise ValueError(f"menu action must be in [0, {len(table) - 1}], got {i}")
    return table[i].copy()


class SegmentActions(gym.ActionWrapper):
    """``Discrete(len(menu) + 1)`` actions over a ``LumbarSweepEnv``: index i sweeps
    menu entry i, the last index stops."""

    def __init__(self, env: gym.Env, menu: Sequence[tuple[float, float, str, float]] = MENU
                 ) -> None:
        super().__init__(env)
        self.table = menu_actions(env.unwrapped.max_step_m, env.unwrapped.max_tilt_rad, menu)
        self.action_space = gym.spaces.Discrete(len(self.table))

    def action(self, action) -> np.ndarray:
        return menu_action(self.table, action)


class LumbarSweepMenuEnv(LumbarSweepEnv):
    """:class:`envs.sweep.env.LumbarSweepEnv` with ``Discrete(len(MENU) + 1)`` actions:
    index i sweeps entry i of :data:`MENU` (see the table of :mod:`envs.sweep.menu`),
    the last index stops. Every argument is the continuous env's; the menu's moves and
    tilts must fit its ``max_step_m`` and ``max_tilt_rad``.

    >>> import gymnasium as gym, envs
    >>> env = gym.make("RoboUS/LumbarSweepMenu-v1", perception="oracle")
    >>> obs, info = env.reset(seed=0)
    >>> obs, reward, terminated, truncated, info = env.step(4)  # 20 mm cranial
    """

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.menu_table = menu_actions(self.config.max_step_m, self.config.max_tilt_rad)
        self.action_space = spaces.Discrete(len(self.menu_table))

    def step(self, action):
        return super().step(menu_action(self.menu_table, action))

    def scripted_actions(self, protocol: str | None = None, stop: bool = True) -> np.ndarray:
        raise NotImplementedError("scripted protocols need the continuous actions: run them "
                                  "on RoboUS/LumbarSweep-v1 (LumbarSweepEnv)")
