"""Frames of the sweep environment's ``rgb_array`` render mode.

Left panel: the latest B-mode frame with the completed shape (green) and the observed
bone surface points (red) that lie within 2 mm of its image plane drawn on it. Right
panel: the robot, the skin and the completed vertebrae in 3D (MuJoCo offscreen).
"""

from __future__ import annotations

import numpy as np

from envs.pipeline import completed_points
from envs.render.overlay import to_image
from envs.render.scene import Camera, RobotScene

#: Distance (m) from the image plane within which points are drawn on the B-mode.
PLANE_TOLERANCE_M = 2e-3
#: Completed points drawn as spheres in the 3D view.
SCENE_POINTS = 600
#: Opacity of the skin in the 3D view (the completed vertebrae lie under it).
SKIN_ALPHA = 0.35
_POINT = (0.0025, (0.95, 0.95, 0.8, 1.0))  # radius (m), RGBA of a completed point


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
        if env.estimate.levels:
            comp = completed_points(env.estimate)[0]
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


def scene_camera(env) -> Camera:
    """The 3D view's camera: over the table, level with the probe along the spine."""
    return Camera(lookat=(0.0, float(env.xy[1]), 0.15), distance=0.8, azimuth=200.0,
                  elevation=-25.0)


def scene_panel(env, size: int) -> np.ndarray:
    """(size, size, 3) uint8: the robot at its last posture over the back, in 3D.

    The :class:`envs.render.scene.RobotScene` is kept in ``env._renderer`` (made again
    when the patient's robot model changes); ``env.close()`` closes it."""
    model = env.robot.model
    if env._renderer is None or env._renderer.model is not model:
        if env._renderer is not None:
            env._renderer.close()
            env._renderer = None
        env._renderer = RobotScene(model, size, size, scene_camera(env))
    scene = env._renderer
    scene.set_camera(scene_camera(env))
    spheres = []
    if env.estimate.levels:
        pts = completed_points(env.estimate)[0]
        spheres.append((pts[:: max(1, len(pts) // SCENE_POINTS)], *_POINT))
    # The completed vertebrae lie under the skin: draw it translucent (colour only, so
    # the physics of the shared model is untouched).
    return scene.render(env.last_qpos, spheres=spheres, skin_alpha=SKIN_ALPHA)
