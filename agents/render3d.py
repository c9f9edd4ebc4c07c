"""3D view of a scan: partial (red), completion (blue), truth (green), with the robot,
the probe and its image plane (MuJoCo offscreen rendering), and the paper-style
qualitative figure (matplotlib).

Colours follow the paper's figures. MuJoCo draws the points as small spheres added to
the scene (at most ``max_points`` per cloud) and the image plane as the outline of the
fan; the skin (or gel top) is drawn translucent so the bones under it show. Headless
machines need ``MUJOCO_GL=egl`` (``import envs`` sets it when there is no display).

World frame (DESIGN.md), metres.
"""

from __future__ import annotations

import copy
import os

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402

from envs.core.io import save_figure  # noqa: E402
from envs.core.labels import LUMBAR  # noqa: E402
from envs.render.scene import Camera, RobotScene, fan_outline_m  # noqa: E402

PARTIAL_RGBA = (0.90, 0.15, 0.15, 1.0)
COMPLETION_RGBA = (0.15, 0.35, 0.95, 1.0)
TRUTH_RGBA = (0.15, 0.80, 0.25, 0.45)  # translucent: the completion shows through
PLANE_RGBA = (1.0, 0.9, 0.1, 1.0)
SKIN_ALPHA = 0.15


class SceneRenderer:
    """Offscreen MuJoCo view (:class:`envs.render.scene.RobotScene`) of the robot over
    the patient, with clouds and the image plane added.

    Args:
        sim: the :class:`envs.world.robot.RobotSim` (its model is copied, not changed).
        width, height: image size (pixels).
        lookat_m: (3,) camera target (world m); default above the lumbar spine.
        distance_m, azimuth_deg, elevation_deg: the orbit camera.
        max_points: spheres per cloud (clouds are evenly subsampled).
        point_radius_m: sphere radius (m).
    """

    def __init__(self, sim, width: int = 480, height: int = 480, lookat_m=None,
                 distance_m: float = 0.45, azimuth_deg: float = 200.0,
                 elevation_deg: float = -45.0, max_points: int = 1500,
                 point_radius_m: float = 0.0013) -> None:
        if int(width) < 16 or int(height) < 16:
            raise ValueError(f"width and height must be >= 16, got {width}, {height}")
        if int(max_points) < 1 or not point_radius_m > 0:
            raise ValueError(f"max_points must be >= 1 and point_radius_m > 0, got "
                             f"{max_points}, {point_radius_m}")
        self.sim = sim
        model = copy.copy(sim.model)
        back = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "back")
        if back >= 0:
            model.geom_matid[back] = -1
            model.geom_rgba[back] = (0.93, 0.75, 0.65, SKIN_ALPHA)
        camera = Camera(lookat=(0.0, 0.0, 0.13) if lookat_m is None else tuple(lookat_m),
                        distance=distance_m, azimuth=azimuth_deg, elevation=elevation_deg)
        self.scene = RobotScene(model, int(width), int(height), camera,
                                max_geom=3 * int(max_points) + 400)
        self.model, self.data = self.scene.model, self.scene.data
        self.renderer, self.camera = self.scene.renderer, self.scene.camera
        self.max_points = int(max_points)
        self.point_radius_m = float(point_radius_m)

    def close(self) -> None:
        self.scene.close()

    def __enter__(self) -> SceneRenderer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def render(self, qpos: np.ndarray, clouds: list[tuple[np.ndarray, tuple]] = (),
               T_world_probe: np.ndarray | None = None, probe=None,
               compression_m: float = 0.0) -> np.ndarray:
        """(height, width, 3) uint8 view of the robot at ``qpos`` (7,) rad.

        Args:
            clouds: ``(points (N, 3) world m, rgba)`` pairs drawn as spheres.
            T_world_probe: (4, 4) probe pose whose image plane (fan outline) is drawn,
                with ``probe`` (a :class:`envs.world.ultrasound.CurvilinearProbe`).
            compression_m: skin compression under the probe face (m), for the face's
                sprung joint.
        """
        q = np.asarray(qpos, dtype=np.float64).reshape(-1)
        if q.shape != (7,) or not np.isfinite(q).all():
            raise ValueError(f"qpos must be 7 finite joint angles (rad), got {q.shape}")
        spheres = []
        for pts, rgba in clouds:
            pts = np.asarray(pts, dtype=np.float64).reshape(-1, 3)
            step = max(1, int(np.ceil(len(pts) / self.max_points)))
            spheres.append((pts[::step], self.point_radius_m, rgba))
        polylines = []
        if T_world_probe is not None:
            if probe is None:
                raise ValueError("drawing the image plane needs the probe geometry")
            polylines.append((fan_outline_m(T_world_probe, probe), PLANE_RGBA, 3.0))
        return self.scene.render(q, compression_m=compression_m, spheres=spheres,
                                 polylines=polylines)


def qualitative_figure(path, partial: dict, completion: dict, truth: dict,
                       title: str = "") -> None:
    """Write a PNG in the paper's style: per level, partial (red), completion (blue)
    and truth (green), posterior and lateral views (mm, world axes).

    Args:
        partial, completion, truth: level -> (N, 3) world metres (missing levels
            are drawn empty).
    """
    import matplotlib  # optional: matplotlib, only for this figure

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    levels = [lv for lv in LUMBAR
              if lv in completion or lv in truth or lv in partial]
    if not levels:
        raise ValueError("no level to draw")
    fig, axes = plt.subplots(2, len(levels), figsize=(2.6 * len(levels), 5.2), squeeze=False)
    for j, lv in enumerate(levels):
        for i, (a, b, name) in enumerate(((0, 1, "posterior (x, y)"), (1, 2, "lateral (y, z)"))):
            ax = axes[i, j]
            for cloud, color, size in ((truth.get(lv), "tab:green", 1.0),
                                       (completion.get(lv), "tab:blue", 1.0),
                                       (partial.get(lv), "tab:red", 1.5)):
                if cloud is not None and len(cloud):
                    c = 1e3 * np.asarray(cloud)
                    ax.scatter(c[:, a], c[:, b], s=size, c=color, linewidths=0)
            ax.set_aspect("equal")
            ax.tick_params(labelsize=6)
            if i == 0:
                ax.set_title(lv)
            if j == 0:
                ax.set_ylabel(name, fontsize=7)
    fig.suptitle(title + "  (red partial, blue completion, green truth; mm)", fontsize=8)
    fig.tight_layout()
    save_figure(fig, path, dpi=120)
