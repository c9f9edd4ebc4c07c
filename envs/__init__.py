"""envs: the simulated world, the one scan pipeline and the Gymnasium env, in layers.

======================  =============================================================
``envs.core``           labels, atomic file writes and weights, geometry (fits, rotations)
``envs.world``          anatomy, phantom and soft tissue, ultrasound, robot, protocols,
                        patient sources
``envs.render``         B-mode overlays, the MuJoCo scene renderer, robot videos
``envs.pipeline``       :class:`envs.pipeline.ScanPipeline`: frames -> masks -> volume ->
                        points -> levels -> completions
``envs.sweep``          :class:`envs.sweep.env.LumbarSweepEnv`, its config, maps, render
======================  =============================================================

A module imports only from its own layer or lower ones (``lint-imports`` checks it);
perception/ and completion/ sit between the world and the pipeline.

``import envs`` registers four ids with Gymnasium (:data:`ENV_IDS`; the entry points
are imported only when an env is made, keeping this import light):
``RoboUS/LumbarSweep-v1`` (continuous actions), ``RoboUS/LumbarSweepMenu-v1`` (a
``Discrete`` segment menu) and their ``Oracle`` variants (true masks and levels, no
networks in the perception chain). ``gymnasium.make("envs:RoboUS/LumbarSweep-v1")``
imports this package by name before making the env (for tools that take only an id);
a folder of your own named ``envs/`` earlier on ``sys.path`` shadows it.
The public short names of DESIGN.md (``envs.anatomy``, ``envs.phantom``,
``envs.ultrasound``, ``envs.robot``) are the modules of ``envs.world``, loaded on first
import.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.util
import os
import sys
from typing import Any

# Headless machines have no window system: MuJoCo's offscreen renderer then needs EGL.
if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
    os.environ["MUJOCO_GL"] = "egl"

ENV_ID = "RoboUS/LumbarSweep-v1"
MENU_ENV_ID = "RoboUS/LumbarSweepMenu-v1"
ORACLE_ENV_ID = "RoboUS/LumbarSweepOracle-v1"
MENU_ORACLE_ENV_ID = "RoboUS/LumbarSweepMenuOracle-v1"
#: The registered ids: (entry point, vector entry point, default keyword arguments).
#: The ``Oracle`` variants take the true masks and levels instead of the U-Net and
#: PointNet (about 3x faster per step, for training and tests); the ``Menu`` variants
#: take ``Discrete(8)`` segment-menu actions (:mod:`envs.sweep.menu`).
_CONTINUOUS = ("envs.sweep.env:LumbarSweepEnv", "envs.sweep.vector:make_vector_env")
_MENU = ("envs.sweep.menu:LumbarSweepMenuEnv", "envs.sweep.vector:make_menu_vector_env")
ENV_IDS = {
    ENV_ID: (*_CONTINUOUS, {}),
    MENU_ENV_ID: (*_MENU, {}),
    ORACLE_ENV_ID: (*_CONTINUOUS, {"perception": "oracle"}),
    MENU_ORACLE_ENV_ID: (*_MENU, {"perception": "oracle"}),
}
#: ``max_episode_steps`` of every registered id (the env's default ``max_steps``).
MAX_EPISODE_STEPS = 50
#: Public short module names -> the modules that implement them.
PUBLIC_MODULES = {f"envs.{m}": f"envs.world.{m}"
                  for m in ("anatomy", "phantom", "ultrasound", "robot", "patients")}


class _PublicNames(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Resolves ``import envs.anatomy`` (etc.) to the ``envs.world`` module itself (the
    same module object, not a copy)."""

    def find_spec(self, fullname, path, target=None):
        if fullname in PUBLIC_MODULES:
            return importlib.util.spec_from_loader(fullname, self)
        return None

    def create_module(self, spec):
        return importlib.import_module(PUBLIC_MODULES[spec.name])

    def exec_module(self, module) -> None:
        """Nothing to run: the real module is already executed."""


if not any(isinstance(f, _PublicNames) for f in sys.meta_path):
    sys.meta_path.append(_PublicNames())


def _register() -> None:
    import gymnasium

    for env_id, (entry_point, vector_entry_point, kwargs) in ENV_IDS.items():
        if env_id not in gymnasium.registry:
            gymnasium.register(id=env_id, entry_point=entry_point, kwargs=kwargs,
                               vector_entry_point=vector_entry_point,
                               max_episode_steps=MAX_EPISODE_STEPS)


_register()


def __getattr__(name: str) -> Any:
    if name == "LumbarSweepEnv":
        return importlib.import_module("envs.sweep.env").LumbarSweepEnv
    if f"envs.{name}" in PUBLIC_MODULES:
        return importlib.import_module(f"envs.{name}")
    raise AttributeError(f"module 'envs' has no attribute {name!r}")
