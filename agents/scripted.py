"""Scripted scanning policies: the paper's Linear, U-shape and Zig-Zag protocols (from
:mod:`envs.world.protocols`, re-exported here as the public ``agents.scripted`` names)
and :class:`FanFirst`, Linear with one cranial fan first.
"""

from __future__ import annotations

import numpy as np

from envs.world.protocols import (
    MIN_SPAN_M,
    PROTOCOLS,
    linear,
    make,
    operator_points,
    u_shape,
    zigzag,
)

__all__ = ["MIN_SPAN_M", "PROTOCOLS", "FanFirst", "linear", "make", "operator_points",
           "u_shape", "zigzag"]


class FanFirst:
    """A scripted reference beside the paper's protocols: ``protocol``'s actions with a
    cranial fan of ``tilt`` (x the env's ``max_tilt_rad``) before the first segment.

    It shows what the env's fan alone buys: over the T12/L1 start point, the fan images
    the top of L1 that the protocol's sweep never reaches. ``predict`` has
    stable-baselines3's signature; the actions are planned at each episode's first step
    from that episode's operator points (``env`` must be the env it acts on).
    """

    def __init__(self, env, protocol: str = "linear", tilt: float = 1.0) -> None:
        if protocol not in PROTOCOLS:
            raise ValueError(f"protocol must be one of {PROTOCOLS}, got {protocol!r}")
        if not (np.isfinite(tilt) and 0 < abs(tilt) <= 1):
            raise ValueError(f"tilt must be in [-1, 1] without 0, got {tilt}")
        self.env, self.protocol, self.tilt = env.unwrapped, protocol, float(tilt)
        self._actions: np.ndarray | None = None

    def predict(self, observation, deterministic: bool = True):
        step = self.env.steps
        if step == 0 or self._actions is None:
            self._actions = self.env.scripted_actions(self.protocol).copy()
            self._actions[0, 4] = self.tilt
        return self._actions[min(step, len(self._actions) - 1)].copy(), None
