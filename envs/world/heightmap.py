"""Height map of the back: the skin (or gel top) ray-cast from above on a regular x-y grid.

MuJoCo collides a mesh geom as its convex hull, so the robot collides with this height
map (as an ``hfield``) instead of the back-surface mesh. The same grid gives the robot's
planner the skin height and normal under any x-y point.

World frame (DESIGN.md): x to the patient's right, y cranial, z up out of the back.
Grid node ``[r, c]`` (row along y, column along x) sits at
``(x0_m + c * spacing_m, y0_m + r * spacing_m)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import distance_transform_edt, gaussian_filter

from envs.world.phantom import Phantom


@dataclass(frozen=True)
class HeightMap:
    """Skin height z(x, y) on a regular grid.

    Attributes:
        heights_m: (ny, nx) world z (m) of the topmost surface hit at each node; the
            table height (0) where the ray missed the body.
        on_body: (ny, nx) bool, True where the ray hit the surface.
        x0_m, y0_m: world x, y (m) of node [0, 0].
        spacing_m: grid step (m), the same along x and y.
        normal_sigma_m: Gaussian smoothing (m) applied before taking normals, about the
            half-width of the probe face, so that the commanded orientation follows the
            skin the probe actually rests on rather than every small bump.
    """

    heights_m: np.ndarray
    on_body: np.ndarray
    x0_m: float
    y0_m: float
    spacing_m: float
    normal_sigma_m: float = 0.008

    @classmethod
    def from_mesh(cls, mesh, spacing_m: float = 0.002, margin_m: float = 0.0,
                  bounds_xy: np.ndarray | None = None) -> HeightMap:
        """Ray-cast ``mesh`` (trimesh, world metres) straight down on a grid.

        Args:
            mesh: the back surface; need not be watertight.
            spacing_m: grid step (m), > 0.
            margin_m: grid padding (m) around the mesh's x-y bounds (off-body nodes).
            bounds_xy: optional (2, 2) [[xmin, ymin], [xmax, ymax]] to cast over instead.
        """
        if not (np.isfinite(spacing_m) and spacing_m > 0):
            raise ValueError(f"spacing_m must be positive, got {spacing_m}")
        if mesh is None or len(getattr(mesh, "faces", ())) == 0:
            raise ValueError("back surface mesh is missing or has no faces")
        lo, hi = (np.asarray(bounds_xy, dtype=float) if bounds_xy is not None
                  else mesh.bounds[:, :2] + np.array([[-margin_m], [margin_m]]))
        nx = int(np.floor((hi[0] - lo[0]) / spacing_m)) + 1
        ny = int(np.floor((hi[1] - lo[1]) / spacing_m)) + 1
        if nx < 2 or ny < 2:
            raise ValueError(f"height-map grid too small ({ny} x {nx}); check bounds_xy")
        xs = lo[0] + spacing_m * np.arange(nx)
        ys = lo[1] + spacing_m * np.arange(ny)
        gx, gy = np.meshgrid(xs, ys)
        top = float(mesh.bounds[1, 2]) + 1.0
        origins = np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, top)])
        dirs = np.tile([0.0, 0.0, -1.0], (origins.shape[0], 1))
        locs, ray_idx, _ = mesh.ray.intersects_location(origins, dirs, multiple_hits=False)
        heights = np.zeros(gx.size)
        hit = np.zeros(gx.size, dtype=bool)
        heights[ray_idx] = locs[:, 2]
        hit[ray_idx] = True
        return cls(heights.reshape(ny, nx), hit.reshape(ny, nx), float(lo[0]), float(lo[1]),
                   float(spacing_m))

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(self.heights_m.shape)  # type: ignore[return-value]

    @property
    def bounds_xy(self) -> np.ndarray:
        """(2, 2) [[xmin, ymin], [xmax, ymax]] of the grid nodes (m)."""
        ny, nx = self.shape
        return np.array([[self.x0_m, self.y0_m],
                         [self.x0_m + (nx - 1) * self.spacing_m,
                          self.y0_m + (ny - 1) * self.spacing_m]])

    def _frac_index(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        xy = np.asarray(xy, dtype=np.float64)
        c = (xy[..., 0] - self.x0_m) / self.spacing_m
        r = (xy[..., 1] - self.y0_m) / self.spacing_m
        return r, c

    def contains(self, xy: np.ndarray) -> np.ndarray:
        """(...,) bool: inside the grid and on the body (all four neighbouring nodes hit)."""
        r, c = self._frac_index(xy)
        ny, nx = self.shape
        inside = (r >= 0) & (c >= 0) & (r <= ny - 1) & (c <= nx - 1)
        r0 = np.clip(np.floor(r).astype(int), 0, ny - 2)
        c0 = np.clip(np.floor(c).astype(int), 0, nx - 2)
        ok = (self.on_body[r0, c0] & self.on_body[r0 + 1, c0] & self.on_body[r0, c0 + 1]
              & self.on_body[r0 + 1, c0 + 1])
        return inside & ok

    def _bilinear(self, grid: np.ndarray, xy: np.ndarray) -> np.ndarray:
        r, c = self._frac_index(xy)
        ny, nx = self.shape
        r = np.clip(r, 0, ny - 1)
        c = np.clip(c, 0, nx - 1)
        r0 = np.clip(np.floor(r).astype(int), 0, ny - 2)
        c0 = np.clip(np.floor(c).astype(int), 0, nx - 2)
        fr, fc = r - r0, c - c0
        return ((1 - fr) * (1 - fc) * grid[r0, c0] + (1 - fr) * fc * grid[r0, c0 + 1]
                + fr * (1 - fc) * grid[r0 + 1, c0] + fr * fc * grid[r0 + 1, c0 + 1])

    def height(self, xy: np.ndarray) -> np.ndarray:
        """(..., 2) world x, y (m) -> (...,) skin z (m), bilinear between nodes."""
        return self._bilinear(self.heights_m, xy)

    def project(self, points_m: np.ndarray) -> np.ndarray:
        """(..., 3) points -> (..., 3) the same x, y with z on the skin."""
        pts = np.array(points_m, dtype=np.float64)
        pts[..., 2] = self.height(pts[..., :2])
        return pts

    def normal(self, xy: np.ndarray) -> np.ndarray:
        """(..., 2) world x, y -> (..., 3) unit outward skin normals (z > 0)."""
        gy, gx = self._gradients
        n = np.stack([-self._bilinear(gx, xy), -self._bilinear(gy, xy),
                      np.ones(np.shape(xy)[:-1])], axis=-1)
        return n / np.linalg.norm(n, axis=-1, keepdims=True)

    @property
    def _gradients(self) -> tuple[np.ndarray, np.ndarray]:
        cached = self.__dict__.get("_grad_cache")
        if cached is None:
            h = self.heights_m
            if not self.on_body.all() and self.on_body.any():
                # Extend the skin over off-body nodes so the body's edge (a drop to the
                # table) does not tilt the normals of the skin next to it.
                _, (ri, ci) = distance_transform_edt(~self.on_body, return_indices=True)
                h = h[ri, ci]
            smooth = gaussian_filter(h, self.normal_sigma_m / self.spacing_m, mode="nearest")
            cached = np.gradient(smooth, self.spacing_m)
            object.__setattr__(self, "_grad_cache", cached)
        return cached


def grid_surface_mesh(height_fn, half_x_m: float = 0.2, half_y_m: float = 0.3,
                      step_m: float = 0.005):
    """The surface z = height_fn(x, y) over [-half_x, half_x] x [-half_y, half_y] (m).

    Returns an open trimesh (world metres); ``height_fn`` maps (ny, nx) arrays of x, y
    to z. For tests and demos that need a back without the procedural anatomy.
    """
    import trimesh

    if not (step_m > 0 and half_x_m > step_m and half_y_m > step_m):
        raise ValueError(f"bad grid: half sizes {half_x_m}, {half_y_m} m, step {step_m} m")
    xs = np.arange(-half_x_m, half_x_m + 1e-9, step_m)
    ys = np.arange(-half_y_m, half_y_m + 1e-9, step_m)
    gx, gy = np.meshgrid(xs, ys)
    verts = np.column_stack([gx.ravel(), gy.ravel(), np.asarray(height_fn(gx, gy)).ravel()])
    nx = len(xs)
    a = (np.arange(len(ys) - 1)[:, None] * nx + np.arange(nx - 1)[None, :]).ravel()
    faces = np.concatenate([np.column_stack([a, a + 1, a + nx + 1]),
                            np.column_stack([a, a + nx + 1, a + nx])])
    return trimesh.Trimesh(verts, faces, process=False)


def synthetic_back_height(x: np.ndarray, y: np.ndarray, kind: str = "patient") -> np.ndarray:
    """Skin height (m) of a simple back: ``"patient"`` or a flat ``"phantom"`` gel top.

    The patient's back is a 0.25 m radius cylinder across the body with its crest at
    z = 0.2 m, a 1 cm lordotic rise over the lumbar region and a 4 mm midline groove.
    """
    if kind == "phantom":
        return np.full_like(np.asarray(x, dtype=np.float64), 0.15)
    if kind != "patient":
        raise ValueError(f"kind must be 'patient' or 'phantom', got {kind!r}")
    return (0.20 - (0.25 - np.sqrt(0.25**2 - np.asarray(x) ** 2))
            + 0.01 * np.cos(np.pi * np.asarray(y) / 0.3)
            - 0.004 * np.exp(-np.asarray(x) ** 2 / (2 * 0.01**2)))


def synthetic_phantom(kind: str = "patient"):
    """A :class:`envs.world.phantom.Phantom` with only a synthetic back surface (no anatomy).

    The label volume is a placeholder of air; use it to exercise the robot alone.
    """
    mesh = grid_surface_mesh(lambda x, y: synthetic_back_height(x, y, kind))
    return Phantom(np.zeros((2, 2, 2), np.uint8), 0.1, np.zeros(3), back_surface=mesh,
                   kind=kind, meta={"source": f"synthetic_back_height({kind!r})"})
