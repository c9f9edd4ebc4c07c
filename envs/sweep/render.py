"""Frames of the sweep environment's ``rgb_array`` render mode.

Left panel: the latest B-mode frame with the completed shape (green) and the observed
bone surface points (red) that lie within 2 mm of its image plane drawn on it. Right
panel: the robot, the skin and the completed vertebrae in 3D (MuJoCo offscreen).
"""

from __future__ import annotations

import numpy as np

from envs.render.overlay import to_image

#: Distance (m) from the image plane within which points are drawn on the B-mode.
PLANE_TOLERANCE_M = 2e-3
#: Completed points drawn as spheres in the 3D view.
SCENE_POINTS = 600


def _resize_nearest(img: np.ndarray, size: int) -> np.ndarray:
    h, w = img.shape[:2]
    rows = np.minimum((np.arange(size) * h) // size, h - 1)
    cols = np.minimum((np.arange(size) * w) // size, w - 1)
    return img[rows][:, cols]


def bmode_panel(env, size: int) -> np.ndarray:
    """(size, size, 3) uint8: the latest frame with the shapes in its plane overlaid."""
    shape = env.probe.image_shape
    img = env.last_image if env.last_image is not None else np.zeros(shape, np.uint8)
    rgb = np.repeat(img[..., None], 3, axis=2)
    if env.last_T_world_image is not None:
        layers = [(env.points_m, (230, 40, 40))]
        if env.levels_state:
            comp = np.concatenate([s["completion"] for s in env.levels_state.values()])
            layers.insert(0, (comp, (40, 230, 80)))
        for pts, color in layers:
            if len(pts) == 0:
                continue
            c = to_image(env.last_T_world_image, pts)
            near = np.abs(c[:, 2]) < PLANE_TOLERANCE_M
            col, row = np.rint(c[near, 0]).astype(int), np.rint(c[near, 1]).astype(int)
            ok = (row >= 0) & (row < shape[0]) & (col >= 0) & (col < shape[1])
            rgb[row[ok], col[ok]] = color
    return np.ascontiguousarray(_resize_nearest(rgb, size))


def scene_panel(env, size: int) -> np.ndarray:
    """(size, size, 3) uint8: the robot at its last posture over the back, in 3D."""
    import mujoco

    sim = env.patient.robot
    model = sim.model
    if env._renderer is None or env._renderer[0] is not model:
        env.close()
        env._renderer = (model, mujoco.Renderer(model, size, size), mujoco.MjData(model))
    _, renderer, data = env._renderer
    data.qpos[:7] = env.last_qpos
    mujoco.mj_kinematics(model, data)
    cam = mujoco.MjvCamera()
    cam.lookat[:] = [0.0, float(env.xy[1]), 0.15]
    cam.distance, cam.azimuth, cam.elevation = 0.8, 200.0, -25.0
    # The completed vertebrae lie under the skin: draw the skin translucent (colour
    # only, so the physics of the shared model is untouched).
    skin = model.geom_type == mujoco.mjtGeom.mjGEOM_HFIELD
    alpha = model.geom_rgba[skin, 3].copy()
    model.geom_rgba[skin, 3] = 0.35
    try:
        renderer.update_scene(data, cam)
    finally:
        model.geom_rgba[skin, 3] = alpha
    scene = renderer.scene
    if env.levels_state:
        pts = np.concatenate([s["completion"] for s in env.levels_state.values()])
        for p in pts[:: max(1, len(pts) // SCENE_POINTS)]:
            if scene.ngeom >= scene.maxgeom:
                break
            mujoco.mjv_initGeom(scene.geoms[scene.ngeom], mujoco.mjtGeom.mjGEOM_SPHERE,
                                np.array([0.0025, 0, 0]), p, np.eye(3).ravel(),
                                np.array([0.95, 0.95, 0.8, 1.0], dtype=np.float32))
            scene.ngeom += 1
    return renderer.render().copy()
