"""A 3D view in which the lumbar spine is plain to see: the completed vertebrae as
surfaces in their level colours, the partial (observed) points, the true meshes as a
translucent option, the skin translucent, the robot drawn light, and the probe with its
image plane carrying the live B-mode as a texture. MuJoCo offscreen rendering.

:class:`SpineView` builds its own MuJoCo model from the robot's MJCF
(:attr:`envs.world.robot.RobotSim.model_xml`) with the shapes added as visual-only mesh
geoms (they take no part in contact or dynamics) and the image plane as a fan-shaped
mesh on a mocap body that follows the probe. Each :meth:`SpineView.render` puts the arm
at its posture, the image plane at the probe pose, uploads the B-mode into the plane's
texture and draws; the default camera frames the lumbar spine from the patient's
right, above.

World frame of DESIGN.md (x to the patient's right, y cranial, z posterior), metres.
Headless machines need ``MUJOCO_GL=egl`` (``import envs`` sets it when there is no
display).
"""

from __future__ import annotations

import mujoco
import numpy as np

from envs.render.overlay import LEVEL_COLORS
from envs.render.scene import Camera, RobotScene, fan_mesh, grid_faces

#: Opacity of the true meshes, the skin and the robot's links.
TRUTH_ALPHA, SKIN_ALPHA, ROBOT_ALPHA = 0.22, 0.18, 0.22
PARTIAL_RGBA = (0.9, 0.15, 0.15, 1.0)
SKIN_RGBA = (0.93, 0.75, 0.65, SKIN_ALPHA)
_ROBOT_RGB = (0.92, 0.92, 0.95)


def _rgba(level: str, alpha: float = 1.0) -> list[float]:
    return [c / 255.0 for c in LEVEL_COLORS.get(level, (220, 220, 220))] + [float(alpha)]


def display_mesh(mesh, max_faces: int):
    """``mesh`` with at most ``max_faces`` faces (quadric decimation,
    ``trimesh.Trimesh.simplify_quadric_decimation``): a vertebra reads as well with a
    few thousand faces, and a software renderer draws several times faster."""
    if len(mesh.faces) <= max_faces:
        return mesh
    return mesh.simplify_quadric_decimation(face_count=int(max_faces))


def points_mesh(points_m: np.ndarray, radius_m: float):
    """One mesh of small octahedra (8 faces each) centred on ``points_m`` (N, 3): a
    point cloud drawn in one call instead of one tessellated sphere per point."""
    import trimesh

    pts = np.asarray(points_m, dtype=np.float64).reshape(-1, 3)
    corner = radius_m * np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0],
                                  [0, 0, 1], [0, 0, -1]], dtype=np.float64)
    tri = np.array([[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4],
                    [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]])
    verts = (pts[:, None, :] + corner[None]).reshape(-1, 3)
    faces = (tri[None] + 6 * np.arange(len(pts))[:, None, None]).reshape(-1, 3)
    return trimesh.Trimesh(verts, faces, process=False)


def skin_mesh(model: mujoco.MjModel, stride: int = 2):
    """The top surface of ``model``'s height field (the skin) as a mesh in world metres,
    every ``stride``-th row and column; None without a height field. Drawn translucent
    instead of the height field, which a renderer draws with its sides and floor: the
    same look for a third of the blended pixels."""
    import trimesh

    ids = np.flatnonzero(model.geom_type == mujoco.mjtGeom.mjGEOM_HFIELD)
    if len(ids) == 0:
        return None
    g = int(ids[0])
    h = int(model.geom_dataid[g])
    nrow, ncol = int(model.hfield_nrow[h]), int(model.hfield_ncol[h])
    rx, ry, rz, _ = model.hfield_size[h]
    adr = int(model.hfield_adr[h])
    z = model.hfield_data[adr:adr + nrow * ncol].reshape(nrow, ncol)[::stride, ::stride]
    ys = np.linspace(-ry, ry, nrow)[::stride]  # row 0 at -y
    xs = np.linspace(-rx, rx, ncol)[::stride]
    X, Y = np.meshgrid(xs, ys)
    local = np.c_[X.ravel(), Y.ravel(), rz * z.ravel()]
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, model.geom_quat[g])
    verts = local @ R.reshape(3, 3).T + model.geom_pos[g]
    return trimesh.Trimesh(verts, grid_faces(*z.shape), process=False)


def _add_mesh(spec, name: str, mesh, rgba, body=None) -> None:
    m = spec.add_mesh(name=name)
    m.uservert = np.asarray(mesh.vertices, dtype=np.float64).ravel().tolist()
    m.userface = np.asarray(mesh.faces, dtype=np.int32).ravel().tolist()
    m.inertia = mujoco.mjtMeshInertia.mjMESH_INERTIA_SHELL
    parent = spec.worldbody if body is None else body
    g = parent.add_geom(name=f"geom_{name}", type=mujoco.mjtGeom.mjGEOM_MESH, meshname=name,
                        contype=0, conaffinity=0, group=2, rgba=list(rgba))
    g.mass = 0.0


def default_camera(shapes: dict) -> Camera:
    """A camera that frames ``shapes`` (level -> mesh, world m) from the patient's
    right, caudal side and above: the spine runs diagonally across the image and a
    transverse image plane is seen obliquely, not edge-on."""
    pts = np.concatenate([np.asarray(m.vertices) for m in shapes.values()])
    lo, hi = pts.min(0), pts.max(0)
    centre = 0.5 * (lo + hi)
    extent = float(np.max(hi - lo))
    return Camera(lookat=tuple(centre), distance=max(1.35 * extent, 0.1), azimuth=215.0,
                  elevation=-35.0)


class SpineView:
    """Offscreen view of the spine, the probe and its live image plane.

    Args:
        sim: the :class:`envs.world.robot.RobotSim` over the patient (its model is not
            changed; the view compiles one of its own).
        probe: the :class:`envs.world.us_probe.CurvilinearProbe` whose images are shown.
        completed: level -> completed surface (trimesh, world m), drawn opaque in the
            level colours.
        truth: level -> true mesh, drawn translucent in the level colours (None: none).
        partial_m: (N, 3) observed points (world m), drawn red; fixed for the view's
            life (points that change go to :meth:`render`).
        width, height: image size (pixels).
        camera: the orbit camera; default :func:`default_camera` of the shapes.
        max_points: points drawn of ``partial_m`` (evenly subsampled).
        point_radius_m: their size (m).
        max_faces: faces per drawn mesh (finer meshes are decimated, :func:`display_mesh`).
        shadows, multisample: shadow maps and multisample anti-aliasing (samples per
            pixel; 0 none). Both off by default: on a CPU's software OpenGL they cost
            more than the rest of the frame (about 4x at 640 x 480).
    """

    def __init__(self, sim, probe, completed: dict | None = None, truth: dict | None = None,
                 partial_m: np.ndarray | None = None, width: int = 640, height: int = 480,
                 camera: Camera | None = None, max_points: int = 4000,
                 point_radius_m: float = 0.0008, max_faces: int = 3000,
                 shadows: bool = False, multisample: int = 0) -> None:
        completed, truth = dict(completed or {}), dict(truth or {})
        if not completed and not truth:
            raise ValueError("give completed surfaces, true meshes or both to draw")
        if int(width) < 16 or int(height) < 16 or int(max_points) < 0 or int(max_faces) < 100:
            raise ValueError(f"width and height must be >= 16, max_points >= 0 and "
                             f"max_faces >= 100, got {width}, {height}, {max_points}, "
                             f"{max_faces}")
        self.probe = probe
        self.image_shape = tuple(int(v) for v in probe.image_shape)
        spec = mujoco.MjSpec.from_string(sim.model_xml)
        spec.visual.global_.offwidth = max(int(width), spec.visual.global_.offwidth)
        spec.visual.global_.offheight = max(int(height), spec.visual.global_.offheight)
        for lv, mesh in completed.items():
            _add_mesh(spec, f"completed_{lv}", display_mesh(mesh, max_faces), _rgba(lv))
        for lv, mesh in truth.items():
            _add_mesh(spec, f"truth_{lv}", display_mesh(mesh, max_faces),
                      _rgba(lv, TRUTH_ALPHA))
        if partial_m is not None and len(partial_m) and int(max_points) > 0:
            pts = np.asarray(partial_m, dtype=np.float64).reshape(-1, 3)
            pts = pts[::max(1, int(np.ceil(len(pts) / int(max_points))))]
            _add_mesh(spec, "partial", points_mesh(pts, float(point_radius_m)), PARTIAL_RGBA)
        skin = skin_mesh(sim.model)
        if skin is not None:
            _add_mesh(spec, "skin", skin, SKIN_RGBA)
        self._add_image_plane(spec)
        model = spec.compile()
        model.hfield_data[:] = sim.model.hfield_data
        # A software renderer spends most of a frame on shadow maps and multisampling.
        model.vis.quality.shadowsize = 4096 if shadows else 0
        model.vis.quality.offsamples = int(multisample)
        self._lighten(model)
        self.plane_tex = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_TEXTURE, "bmode")
        self.scene = RobotScene(model, int(width), int(height),
                                camera or default_camera(completed or truth),
                                max_geom=model.ngeom + 2000)
        # The sky box and the floor's reflection add nothing to the anatomy and cost a
        # software renderer a fifth of the frame.
        self.scene.render_flags = {mujoco.mjtRndFlag.mjRND_SKYBOX: False,
                                   mujoco.mjtRndFlag.mjRND_REFLECTION: False}
        self.model, self.data = self.scene.model, self.scene.data
        self._mocap = int(model.body_mocapid[model.body("image_plane").id])

    def _add_image_plane(self, spec) -> None:
        h, w = self.image_shape
        tex = spec.add_texture(name="bmode", type=mujoco.mjtTexture.mjTEXTURE_2D,
                               width=w, height=h, nchannel=3)
        tex.data = bytes(w * h * 3)
        mat = spec.add_material(name="bmode")
        mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = "bmode"
        mat.emission = 1.0  # the image is shown as it is, not shaded
        verts, faces, uv = fan_mesh(self.probe)
        m = spec.add_mesh(name="image_plane")
        m.uservert = verts.ravel().tolist()
        m.userface = faces.astype(np.int32).ravel().tolist()
        m.usertexcoord = uv.astype(np.float64).ravel().tolist()
        m.inertia = mujoco.mjtMeshInertia.mjMESH_INERTIA_SHELL
        body = spec.worldbody.add_body(name="image_plane", mocap=True)
        g = body.add_geom(name="image_plane", type=mujoco.mjtGeom.mjGEOM_MESH,
                          meshname="image_plane", material="bmode", contype=0, conaffinity=0,
                          group=2)
        g.mass = 0.0

    @staticmethod
    def _lighten(model: mujoco.MjModel) -> None:
        """The height field hidden (:func:`skin_mesh` draws the skin); the arm, the
        probe's housing and the pedestal light and translucent (the probe's face stays
        as it is)."""
        for i in range(model.ngeom):
            name = model.geom(i).name
            if model.geom_type[i] == mujoco.mjtGeom.mjGEOM_HFIELD:
                model.geom_matid[i] = -1
                model.geom_rgba[i, 3] = 0.0  # a geom of zero alpha is not drawn
            elif name == "pedestal" or (model.geom_bodyid[i] != 0 and name != "probe_face"
                                        and model.geom_group[i] in (0, 1)):
                model.geom_rgba[i] = (*_ROBOT_RGB, ROBOT_ALPHA)

    def close(self) -> None:
        self.scene.close()

    def __enter__(self) -> SpineView:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def set_image(self, image: np.ndarray | None) -> None:
        """Upload the B-mode (H, W) uint8 (None: black) into the image plane's texture."""
        h, w = self.image_shape
        if image is None:
            rgb = np.zeros((h, w, 3), np.uint8)
        else:
            img = np.asarray(image)
            if img.shape != (h, w) or img.dtype != np.uint8:
                raise ValueError(f"image must be ({h}, {w}) uint8, got {img.shape} {img.dtype}")
            rgb = np.repeat(img[..., None], 3, axis=2)
        adr = int(self.model.tex_adr[self.plane_tex])
        self.model.tex_data[adr:adr + rgb.size] = rgb.ravel()
        renderer = self.scene.renderer
        # The texture lives in the renderer's OpenGL context: upload it there (the
        # context is not public API of mujoco.Renderer; fail clearly if it moves).
        gl, mjr = (getattr(renderer, n, None) for n in ("_gl_context", "_mjr_context"))
        if gl is None or mjr is None:
            raise RuntimeError(f"mujoco {mujoco.__version__}: mujoco.Renderer has no "
                               f"_gl_context / _mjr_context to upload the B-mode texture")
        gl.make_current()
        mujoco.mjr_uploadTexture(self.model, mjr, self.plane_tex)

    def render(self, qpos: np.ndarray, T_world_probe: np.ndarray, image: np.ndarray | None,
               points_m: np.ndarray | None = None, compression_m: float = 0.0,
               points_rgba=PARTIAL_RGBA, point_radius_m: float = 0.0009,
               max_points: int = 500) -> np.ndarray:
        """(height, width, 3) uint8: the arm at ``qpos`` (7,) rad, the image plane at
        ``T_world_probe`` (4, 4) world with ``image`` on it, and ``points_m`` (N, 3) world
        m that change from frame to frame as spheres (at most ``max_points``; each costs
        a tessellated sphere, so the static cloud belongs in the constructor)."""
        T = np.asarray(T_world_probe, dtype=np.float64)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise ValueError(f"T_world_probe must be a finite (4, 4) pose, got {T.shape}")
        self.set_image(image)
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, T[:3, :3].ravel())
        self.data.mocap_pos[self._mocap] = T[:3, 3]
        self.data.mocap_quat[self._mocap] = quat
        spheres = []
        if points_m is not None and len(points_m) and max_points > 0:
            pts = np.asarray(points_m, dtype=np.float64).reshape(-1, 3)
            step = max(1, int(np.ceil(len(pts) / max_points)))
            spheres.append((pts[::step], point_radius_m, points_rgba))
        return self.scene.render(qpos, compression_m=compression_m, spheres=spheres)
