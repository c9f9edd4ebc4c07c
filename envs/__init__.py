"""envs: the simulated world (anatomy, phantom, ultrasound, robot) and the Gymnasium env.

``import envs`` registers ``RoboUS/LumbarSweep-v1`` with Gymnasium, so that
``gymnasium.make("RoboUS/LumbarSweep-v1", ...)`` finds :class:`envs.spine_sweep.LumbarSweepEnv`
(the entry point is imported only when an env is made, keeping this import light).
"""

from __future__ import annotations

import os
from typing import Any

# Headless machines have no window system: MuJoCo's offscreen renderer then needs EGL.
if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
    os.environ["MUJOCO_GL"] = "egl"

ENV_ID = "RoboUS/LumbarSweep-v1"


def _register() -> None:
    import gymnasium

    if ENV_ID not in gymnasium.registry:
        gymnasium.register(id=ENV_ID, entry_point="envs.spine_sweep:LumbarSweepEnv",
                           max_episode_steps=None)


_register()


def __getattr__(name: str) -> Any:
    if name == "LumbarSweepEnv":
        from envs.spine_sweep import LumbarSweepEnv

        return LumbarSweepEnv
    raise AttributeError(f"module 'envs' has no attribute {name!r}")
