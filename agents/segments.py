"""A menu of sweep segments for the PPO agent: discrete choices over the env's actions.

:class:`envs.spine_sweep.LumbarSweepEnv` takes any straight segment (``Box(-1, 1, (4,))``:
dx, dy in units of ``max_step_m``, orientation, stop). A policy that picks the next
segment from a short menu explores the scan far better in the few thousand episodes a
CPU affords than one that samples four continuous numbers: one action in six stops,
the rest are whole segments along the spine. The default menu holds the probe
transverse (as the operator does) and moves it along the spine (world y: + cranial):

| Index | Segment                    |
|-------|----------------------------|
| 0     | 40 mm caudal               |
| 1     | 20 mm caudal               |
| 2     | 10 mm caudal               |
| 3     | 10 mm cranial              |
| 4     | 20 mm cranial              |
| 5     | stop                       |

:class:`SegmentActions` wraps an env so that it takes menu indices (training);
:class:`MenuPolicy` wraps a policy trained on it so that its ``predict`` returns the
env's own actions (evaluation runs every policy on the same unwrapped env).
"""

from __future__ import annotations

from collections.abc import Sequence

import gymnasium as gym
import numpy as np

#: The default menu: (dx m, dy m, orientation "transverse" | "sagittal") per move, and
#: a final stop.
MENU: tuple[tuple[float, float, str], ...] = (
    (0.0, -0.04, "transverse"), (0.0, -0.02, "transverse"), (0.0, -0.01, "transverse"),
    (0.0, 0.01, "transverse"), (0.0, 0.02, "transverse"))


def menu_actions(max_step_m: float, menu: Sequence[tuple[float, float, str]] = MENU
                 ) -> np.ndarray:
    """(len(menu) + 1, 4) float32 env actions, one per menu entry, the stop last.

    Raises:
        ValueError: for a move longer than ``max_step_m`` along x or y, or an unknown
            orientation.
    """
    if not (np.isfinite(max_step_m) and max_step_m > 0):
        raise ValueError(f"max_step_m must be positive, got {max_step_m}")
    rows = []
    for dx, dy, ori in menu:
        if ori not in ("transverse", "sagittal"):
            raise ValueError(f"menu orientation must be 'transverse' or 'sagittal', got {ori!r}")
        if max(abs(dx), abs(dy)) > max_step_m + 1e-12:
            raise ValueError(f"menu move ({dx}, {dy}) m exceeds max_step_m {max_step_m} m")
        rows.append([dx / max_step_m, dy / max_step_m, 1.0 if ori == "sagittal" else -1.0, -1.0])
    rows.append([0.0, 0.0, 0.0, 1.0])
    return np.asarray(rows, dtype=np.float32)


def max_step_of(env_kwargs: dict) -> float:
    """The ``max_step_m`` (m) of a ``LumbarSweepEnv`` made with ``env_kwargs``."""
    import inspect

    from envs.spine_sweep import LumbarSweepEnv

    default = inspect.signature(LumbarSweepEnv).parameters["max_step_m"].default
    return float(env_kwargs.get("max_step_m", default))


class SegmentActions(gym.ActionWrapper):
    """``Discrete(len(menu) + 1)`` actions over a ``LumbarSweepEnv``: index i sweeps
    menu entry i, the last index stops."""

    def __init__(self, env: gym.Env, menu: Sequence[tuple[float, float, str]] = MENU) -> None:
        super().__init__(env)
        self.table = menu_actions(env.unwrapped.max_step_m, menu)
        self.action_space = gym.spaces.Discrete(len(self.table))

    def action(self, action) -> np.ndarray:
        i = int(np.asarray(action).reshape(-1)[0])
        if not 0 <= i < len(self.table):
            raise ValueError(f"menu action must be in [0, {len(self.table) - 1}], got {i}")
        return self.table[i].copy()


class MenuPolicy:
    """A policy trained on :class:`SegmentActions` whose ``predict`` returns the env's
    (4,) actions (stable-baselines3's ``predict`` signature)."""

    def __init__(self, model, max_step_m: float,
                 menu: Sequence[tuple[float, float, str]] = MENU) -> None:
        self.model = model
        self.table = menu_actions(max_step_m, menu)

    def predict(self, observation, deterministic: bool = True):
        idx, state = self.model.predict(observation, deterministic=deterministic)
        idx = np.asarray(idx, dtype=np.int64)
        return self.table[idx], state
