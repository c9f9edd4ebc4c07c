"""The env's action vector, and scripted trajectories as actions.

An action is ``Box(-1, 1, (5,), float32)``: (dx, dy) world displacement in units of
``max_step_m``, orientation (> 0 sagittal), stop (> 0), fan tilt in units of
``max_tilt_rad`` (see :class:`envs.sweep.env.LumbarSweepEnv`).
"""

from __future__ import annotations

import math

import numpy as np

from envs.world.robot import Trajectory

ACTION_SIZE = 5


def check_action(action) -> np.ndarray:
    """The action as (5,) float64 clipped to [-1, 1]; ValueError for a wrong shape or a
    NaN / infinite entry (naming it)."""
    a = np.asarray(action, dtype=np.float64)
    if a.shape != (ACTION_SIZE,):
        raise ValueError(f"action must have shape ({ACTION_SIZE},), got {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"action must be finite, got {a.tolist()}")
    return np.clip(a, -1.0, 1.0)


def trajectory_to_actions(trajectory, max_step_m: float = 0.04, stop: bool = True
                          ) -> np.ndarray:
    """The env actions that drive ``trajectory`` (an :class:`envs.world.robot.Trajectory`).

    Each segment is split into the fewest equal pieces whose x and y displacement are
    both within ``max_step_m``; a piece becomes the action
    ``(dx / max_step_m, dy / max_step_m, +1 sagittal | -1 transverse, -1, 0)`` (no
    tilt). With
    ``stop``, a final stop action ``(0, 0, 0, 1, 0)`` ends the episode. The env must start
    at ``trajectory.points_m[0]`` (true after ``reset`` for the protocols of
    :mod:`envs.world.protocols` built from the episode's operator points).

    Returns:
        (n, 5) float32 actions in [-1, 1].
    """
    if not isinstance(trajectory, Trajectory):
        raise ValueError(f"trajectory must be an envs.world.robot.Trajectory, got "
                         f"{type(trajectory).__name__}")
    if not (np.isfinite(max_step_m) and max_step_m > 0):
        raise ValueError(f"max_step_m must be positive, got {max_step_m}")
    rows = []
    for vec, ori in zip(trajectory.segment_vectors_m, trajectory.orientations, strict=True):
        n = max(1, math.ceil(float(np.abs(vec).max()) / max_step_m - 1e-9))
        piece = vec / n / max_step_m
        rot = 1.0 if ori == "sagittal" else -1.0
        rows.extend([[piece[0], piece[1], rot, -1.0, 0.0]] * n)
    if stop:
        rows.append([0.0, 0.0, 0.0, 1.0, 0.0])
    return np.clip(np.asarray(rows, dtype=np.float32), -1.0, 1.0)
