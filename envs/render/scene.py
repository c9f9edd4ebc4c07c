"""One offscreen MuJoCo view of the robot over the patient.

:class:`RobotScene` owns a model's ``MjData``, a ``mujoco.Renderer`` and an orbit
camera. :meth:`RobotScene.render` puts the arm at a posture and draws the scene with
extra spheres and polylines (world metres), e.g. point clouds, paths and the image
plane. The robot videos (:mod:`envs.render.robot_video`), the sweep env's 3D panel
(:mod:`envs.sweep.render`) and the spine view (:class:`envs.render.spine_view.SpineView`)
all draw through it. Headless machines need ``MUJOCO_GL=egl`` (``import envs`` sets it
when there is no display).

World frame (DESIGN.md), metres.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import mujoco
import numpy as np

#: Scene geoms of a ``mujoco.Renderer`` by default (robot, patient and added geoms).
DEFAULT_MAX_GEOM = 10000
_ARM_JOINTS = 7  # qpos[:7] the iiwa's joints, qpos[7] the probe face's skin slide


@dataclass(frozen=True)
class Camera:
    """An orbit camera: ``lookat`` (3,) target (world m), ``distance`` (m),
    ``azimuth`` and ``elevation`` (deg)."""

    lookat: tuple[float, float, float]
    distance: float
    azimuth: float
    elevation: float


def fan_outline_m(T_world_probe: np.ndarray, probe, n_arc: int = 24) -> np.ndarray:
    """(K, 3) world metres of the fan's outline (array arc, a side, deep arc, side)."""
    T = np.asarray(T_world_probe, dtype=np.float64)
    lines = np.linspace(0, probe.n_lines - 1, n_arc)
    deep = probe.n_samples - 1
    loop = np.concatenate([
        probe.polar_to_probe(lines, np.zeros(n_arc)),
        probe.polar_to_probe(lines[::-1], np.full(n_arc, deep)),
    ])
    loop = np.concatenate([loop, loop[:1]])
    return loop @ T[:3, :3].T + T[:3, 3]


_FAN_LINES, _FAN_SAMPLES = 33, 17  # vertices of the image-plane fan mesh


def grid_faces(rows: int, cols: int) -> np.ndarray:
    """(2 (rows-1) (cols-1), 3) triangles of a row-major grid of vertices."""
    idx = np.arange(rows * cols).reshape(rows, cols)
    a, b = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel()
    c, d = idx[1:, 1:].ravel(), idx[1:, :-1].ravel()
    return np.concatenate([np.c_[a, b, c], np.c_[a, c, d]])


def fan_mesh(probe) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(vertices (V, 3) probe-frame m, faces (F, 3), texcoords (V, 2)) of the image
    plane's fan: a grid over its lines and depths, each vertex's texture coordinate the
    scan-converted image's (pixel centres at (col + 0.5) / W, (row + 0.5) / H); the
    faces twice, once per side."""
    lines = np.linspace(0.0, probe.n_lines - 1, _FAN_LINES)
    samples = np.linspace(0.0, probe.n_samples - 1, _FAN_SAMPLES)
    L, S = np.meshgrid(lines, samples, indexing="ij")
    verts = probe.polar_to_probe(L.ravel(), S.ravel())
    h, w = probe.image_shape
    T_image_probe = np.linalg.inv(probe.T_probe_image)
    px = np.c_[verts, np.ones(len(verts))] @ T_image_probe.T  # (col, row, ~0, 1)
    uv = np.c_[(px[:, 0] + 0.5) / w, (px[:, 1] + 0.5) / h].clip(0.0, 1.0)
    faces = grid_faces(_FAN_LINES, _FAN_SAMPLES)
    # both sides visible: the plane is seen from either side
    faces = np.concatenate([faces, faces[:, ::-1]])
    return verts, faces, uv


#: A cloud of spheres: points (N, 3) world m, radius (m), RGBA in [0, 1].
Spheres = tuple[np.ndarray, float, tuple]
#: A polyline: points (K, 3) world m, RGBA in [0, 1], line width (px).
Polyline = tuple[np.ndarray, tuple, float]


class RobotScene:
    """Offscreen renderer of a robot model (:attr:`envs.world.robot.RobotSim.model`).

    Args:
        model: the ``MjModel`` drawn (used as given, not copied; only
            :meth:`render`'s ``skin_alpha`` touches it, and restores it).
        width, height: image size (pixels).
        camera: the orbit camera (change it with :meth:`set_camera`).
        max_geom: scene geoms (the model's and the added spheres and line segments);
            geoms beyond it are left out.
    """

    def __init__(self, model: mujoco.MjModel, width: int, height: int, camera: Camera,
                 max_geom: int = DEFAULT_MAX_GEOM) -> None:
        if int(width) < 1 or int(height) < 1 or int(max_geom) < 1:
            raise ValueError(f"width, height and max_geom must be >= 1, got {width}, "
                             f"{height}, {max_geom}")
        self.model = model
        self.data = mujoco.MjData(model)
        self.renderer = mujoco.Renderer(model, int(height), int(width), max_geom=int(max_geom))
        self.camera = mujoco.MjvCamera()
        self.set_camera(camera)
        #: Scene render flags set on every frame (e.g. ``{mujoco.mjtRndFlag.mjRND_SKYBOX:
        #: False}``); empty: MuJoCo's defaults.
        self.render_flags: dict = {}

    def set_camera(self, camera: Camera) -> None:
        self.camera.lookat[:] = camera.lookat
        self.camera.distance = float(camera.distance)
        self.camera.azimuth = float(camera.azimuth)
        self.camera.elevation = float(camera.elevation)

    def close(self) -> None:
        self.renderer.close()

    def __enter__(self) -> RobotScene:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def pose(self, qpos: np.ndarray, compression_m: float = 0.0) -> None:
        """Put the arm at ``qpos`` (7,) rad, the probe face ``compression_m`` (m) into
        the skin, and update the kinematics (``self.data.xpos`` etc.)."""
        self.data.qpos[:_ARM_JOINTS] = qpos
        if self.model.nq > _ARM_JOINTS:
            self.data.qpos[_ARM_JOINTS] = -float(compression_m)
        mujoco.mj_kinematics(self.model, self.data)

    def render(self, qpos: np.ndarray, *, compression_m: float = 0.0,
               spheres: Iterable[Spheres] = (), polylines: Iterable[Polyline] = (),
               skin_alpha: float | None = None) -> np.ndarray:
        """(height, width, 3) uint8 view of the robot at ``qpos`` (7,) rad.

        Args:
            compression_m: skin compression under the probe face (m), for its slide.
            spheres: ``(points (N, 3), radius_m, rgba)`` clouds, drawn in order.
            polylines: ``(points (K, 3), rgba, width_px)`` lines, drawn after them.
            skin_alpha: draw the skin (the height-field geoms) with this opacity (colour
                only: the model's colours are restored after the scene is built).
        """
        self.pose(qpos, compression_m)
        self._update_scene(skin_alpha)
        for pts, radius, rgba in spheres:
            for p in np.asarray(pts, dtype=np.float64).reshape(-1, 3):
                if not self._add_sphere(p, radius, rgba):
                    break
        for pts, rgba, width_px in polylines:
            self._add_polyline(np.asarray(pts, dtype=np.float64).reshape(-1, 3), rgba,
                               width_px)
        return self.renderer.render().copy()

    def _update_scene(self, skin_alpha: float | None) -> None:
        if skin_alpha is None:
            self.renderer.update_scene(self.data, self.camera)
            self._set_flags()
            return
        skin = self.model.geom_type == mujoco.mjtGeom.mjGEOM_HFIELD
        alpha = self.model.geom_rgba[skin, 3].copy()
        self.model.geom_rgba[skin, 3] = skin_alpha
        try:
            self.renderer.update_scene(self.data, self.camera)
        finally:
            self.model.geom_rgba[skin, 3] = alpha
        self._set_flags()

    def _set_flags(self) -> None:
        for flag, on in self.render_flags.items():
            self.renderer.scene.flags[flag] = int(bool(on))

    def _next_geom(self):
        """The scene's next free geom (None when the scene is full)."""
        scene = self.renderer.scene
        return None if scene.ngeom >= scene.maxgeom else scene.geoms[scene.ngeom]

    def _add_sphere(self, pos: np.ndarray, radius: float, rgba) -> bool:
        g = self._next_geom()
        if g is None:
            return False
        mujoco.mjv_initGeom(g, mujoco.mjtGeom.mjGEOM_SPHERE, np.array([radius, 0.0, 0.0]),
                            pos, np.eye(3).ravel(), np.asarray(rgba, dtype=np.float32))
        self.renderer.scene.ngeom += 1
        return True

    def _add_polyline(self, pts: np.ndarray, rgba, width_px: float) -> None:
        for a, b in zip(pts[:-1], pts[1:], strict=True):
            g = self._next_geom()
            if g is None:
                return
            mujoco.mjv_initGeom(g, mujoco.mjtGeom.mjGEOM_LINE, np.zeros(3), np.zeros(3),
                                np.eye(3).ravel(), np.asarray(rgba, dtype=np.float32))
            mujoco.mjv_connector(g, mujoco.mjtGeom.mjGEOM_LINE, width_px, a, b)
            self.renderer.scene.ngeom += 1
