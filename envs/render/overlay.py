"""Cuts of vertebra shapes through an ultrasound image plane, drawn on the B-mode.

A shape is either a watertight mesh (world metres; its plane cut is a set of line
segments, :class:`PlaneSlicer`) or a completed point cloud (world metres; its cut is
the points within a slab about the plane, :func:`cloud_section`). Both come back in
image pixel coordinates ``(col, row)``: columns are lateral, rows are depth, and
``T_world_image`` maps homogeneous ``(col, row, 0, 1)`` to world metres (its axes carry
the pixel size). :class:`Overlay` draws one colour per vertebra level.

:func:`echo_distances_m` measures how far the true bone echo of each scan line lies
from the drawn contours: the overlay's geometric accuracy.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

#: RGB colour per level (L1..L5 distinct hues, sacrum grey, T12 / L6 muted).
LEVEL_COLORS: dict[str, tuple[int, int, int]] = {
    "T12": (150, 110, 200), "L1": (255, 80, 80), "L2": (255, 170, 40),
    "L3": (250, 240, 60), "L4": (60, 220, 100), "L5": (70, 170, 255),
    "L6": (120, 200, 200), "S": (200, 200, 200),
}
_FALLBACK_COLOR = (255, 255, 255)
_LAST_ROW = np.array([0.0, 0.0, 0.0, 1.0])


def _check_T(T_world_image) -> np.ndarray:
    T = np.asarray(T_world_image, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all() or np.abs(T[3] - _LAST_ROW).max() > 1e-9:
        raise ValueError(f"T_world_image must be a finite (4, 4) affine map with last row "
                         f"[0, 0, 0, 1], got {T.tolist() if T.size == 16 else T.shape}")
    c, r = T[:3, 0], T[:3, 1]
    cc, rr = float(c @ c), float(r @ r)
    if cc == 0.0 or rr == 0.0 or float(c @ r) ** 2 > 1e-12 * cc * rr:
        raise ValueError("T_world_image column and row axes must be non-zero and orthogonal")
    return T


def plane_of(T_world_image) -> tuple[np.ndarray, np.ndarray]:
    """(origin (3,), unit normal (3,)) of the image plane in world metres."""
    T = _check_T(T_world_image)
    c, r = T[:3, 0], T[:3, 1]
    n = np.array([c[1] * r[2] - c[2] * r[1], c[2] * r[0] - c[0] * r[2], c[0] * r[1] - c[1] * r[0]])
    return T[:3, 3].copy(), n / np.sqrt(n @ n)


def to_image(T_world_image, points_m: np.ndarray) -> np.ndarray:
    """(N, 3) world metres -> (N, 3): fractional column, row, signed distance (m) from
    the plane along the plane normal (column axis x row axis)."""
    return _to_image(_check_T(T_world_image), np.asarray(points_m, dtype=np.float64))


def _to_image(T: np.ndarray, pts: np.ndarray) -> np.ndarray:
    pts = pts.reshape(-1, 3)
    c_ax, r_ax = T[:3, 0], T[:3, 1]
    _, n = plane_of(T)
    d = pts - T[:3, 3]
    return np.column_stack([d @ c_ax / (c_ax @ c_ax), d @ r_ax / (r_ax @ r_ax), d @ n])


class PlaneSlicer:
    """A mesh prepared for many fast plane cuts (one per live frame).

    Args:
        mesh: a ``trimesh.Trimesh`` (world metres); need not be watertight.
        cell_m: size (m) of the face groups tested against the plane as a whole.
    """

    def __init__(self, mesh, cell_m: float = 0.008) -> None:
        if not (np.isfinite(cell_m) and cell_m > 0):
            raise ValueError(f"cell_m must be positive, got {cell_m}")
        faces = np.asarray(getattr(mesh, "faces", np.zeros((0, 3))), dtype=np.int64)
        verts = np.asarray(getattr(mesh, "vertices", np.zeros((0, 3))), dtype=np.float64)
        if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) == 0:
            raise ValueError(f"mesh must have triangular faces, got faces of shape {faces.shape}")
        if verts.ndim != 2 or verts.shape[1] != 3 or not np.isfinite(verts).all():
            raise ValueError("mesh vertices must be finite (V, 3) world metres")
        self.vertices = verts
        # Faces grouped by a coarse grid cell of their centroid, each group with a
        # bounding sphere: a plane meets few groups, so a cut touches few faces.
        cent = verts[faces].mean(axis=1)
        cell = np.floor((cent - cent.min(0)) / cell_m).astype(np.int64)
        _, group = np.unique(cell, axis=0, return_inverse=True)
        group = group.reshape(-1)
        order = np.argsort(group, kind="stable")
        self.faces = faces[order]
        group = group[order]
        self._starts = np.flatnonzero(np.r_[True, group[1:] != group[:-1]])
        self._ends = np.r_[self._starts[1:], len(group)]
        tri = verts[self.faces]
        self._centres = np.stack([tri[a:b].reshape(-1, 3).mean(0)
                                  for a, b in zip(self._starts, self._ends, strict=True)])
        self._radii = np.array([np.linalg.norm(tri[a:b].reshape(-1, 3) - c, axis=1).max()
                                for a, b, c in zip(self._starts, self._ends, self._centres,
                                                   strict=True)])
        self.centre = verts.mean(axis=0)
        self.radius = float(np.linalg.norm(verts - self.centre, axis=1).max())

    def cut_world(self, origin_m: np.ndarray, normal: np.ndarray) -> np.ndarray:
        """(M, 2, 3) world segments where the plane (point, unit normal) cuts the mesh."""
        if abs(float(np.dot(self.centre - origin_m, normal))) > self.radius:
            return np.zeros((0, 2, 3))
        near = np.abs((self._centres - origin_m) @ normal) <= self._radii
        if not near.any():
            return np.zeros((0, 2, 3))
        faces = np.concatenate([self.faces[a:b] for a, b in
                                zip(self._starts[near], self._ends[near], strict=True)])
        tri = self.vertices[faces]
        df = (tri - origin_m) @ normal
        # A vertex exactly on the plane would make a face cross through a single point;
        # nudging it off keeps every crossing face at exactly two crossing edges.
        df[df == 0.0] = 1e-12
        pos = df > 0
        cross = pos.any(axis=1) & ~pos.all(axis=1)
        if not cross.any():
            return np.zeros((0, 2, 3))
        tri, dfc, pc = tri[cross], df[cross], pos[cross]
        # The odd vertex out is the one on its own side; its two edges cross the plane.
        lone = np.where(pc.sum(axis=1) == 1, np.argmax(pc, axis=1), np.argmin(pc, axis=1))
        rows = np.arange(len(tri))
        va, da = tri[rows, lone], dfc[rows, lone]
        ends = []
        for k in (1, 2):
            j = (lone + k) % 3
            vb, db = tri[rows, j], dfc[rows, j]
            ends.append(va + (da / (da - db))[:, None] * (vb - va))
        return np.stack(ends, axis=1)

    def cut(self, T_world_image) -> np.ndarray:
        """(M, 2, 2) segments of the cut in image pixels, each end ``(col, row)``."""
        T = _check_T(T_world_image)
        origin, normal = plane_of(T)
        return self._cut(T, origin, normal)

    def _cut(self, T: np.ndarray, origin: np.ndarray, normal: np.ndarray) -> np.ndarray:
        seg = self.cut_world(origin, normal)
        if len(seg) == 0:
            return np.zeros((0, 2, 2))
        return _to_image(T, seg)[:, :2].reshape(-1, 2, 2)


def cloud_section(points_m: np.ndarray, T_world_image, tolerance_m: float = 1.0e-3
                  ) -> np.ndarray:
    """(K, 2) pixel ``(col, row)`` of the cloud's points within ``tolerance_m`` of the
    image plane: the cut of a completed point cloud."""
    if not (np.isfinite(tolerance_m) and tolerance_m > 0):
        raise ValueError(f"tolerance_m must be positive, got {tolerance_m}")
    pts = np.asarray(points_m, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or not np.isfinite(pts).all():
        raise ValueError(f"points_m must be finite (N, 3) world metres, got shape {pts.shape}")
    c = _to_image(_check_T(T_world_image), pts)
    return c[np.abs(c[:, 2]) <= tolerance_m, :2]


def densify(segments: np.ndarray, step_px: float = 0.5) -> np.ndarray:
    """(M, 2, 2) pixel segments -> (P, 2) points along them at most ``step_px`` apart."""
    seg = np.asarray(segments, dtype=np.float64).reshape(-1, 2, 2)
    if len(seg) == 0:
        return np.zeros((0, 2))
    length = np.linalg.norm(seg[:, 1] - seg[:, 0], axis=1)
    n = np.maximum(1, np.ceil(length / step_px).astype(np.int64)) + 1
    idx = np.repeat(np.arange(len(seg)), n)
    start = np.repeat(np.cumsum(n) - n, n)
    t = ((np.arange(n.sum()) - start) / (n[idx] - 1))[:, None]
    return seg[idx, 0] + t * (seg[idx, 1] - seg[idx, 0])


def _disc(radius_px: int) -> np.ndarray:
    r = int(radius_px)
    yy, xx = np.mgrid[-r:r + 1, -r:r + 1]
    keep = xx**2 + yy**2 <= r * r + r
    return np.column_stack([xx[keep], yy[keep]])


def paint(rgb: np.ndarray, points_px: np.ndarray, color, radius_px: int = 0,
          mask: np.ndarray | None = None) -> None:
    """Set the pixels of (K, 2) ``(col, row)`` points (grown by ``radius_px``) to
    ``color`` in the (H, W, 3) uint8 image ``rgb``, in place; ``mask`` (H, W) bool
    limits drawing (e.g. to the fan)."""
    pts = np.rint(np.asarray(points_px, dtype=np.float64).reshape(-1, 2)).astype(np.int64)
    if len(pts) == 0:
        return
    if radius_px > 0:
        pts = (pts[:, None, :] + _disc(radius_px)[None]).reshape(-1, 2)
    h, w = rgb.shape[:2]
    ok = (pts[:, 0] >= 0) & (pts[:, 0] < w) & (pts[:, 1] >= 0) & (pts[:, 1] < h)
    col, row = pts[ok, 0], pts[ok, 1]
    if mask is not None:
        keep = mask[row, col]
        col, row = col[keep], row[keep]
    rgb[row, col] = color


@dataclass
class FrameOverlay:
    """One frame's overlay.

    Attributes:
        rgb: (H, W, 3) uint8 B-mode with the contours drawn.
        contours: level -> (M, 2, 2) pixel segments (meshes) or (K, 2) pixel points
            (clouds); levels the plane misses are left out.
    """

    rgb: np.ndarray
    contours: dict[str, np.ndarray]


class Overlay:
    """Per-level contours of vertebra shapes on B-mode frames.

    Args:
        shapes: level name -> ``trimesh.Trimesh`` (cut as a contour) or (N, 3) world
            metres point cloud (cut as the points within ``tolerance_m`` of the plane).
        fan_mask: optional (H, W) bool; drawing is kept inside it.
        colors: level -> RGB; defaults to :data:`LEVEL_COLORS`.
        tolerance_m: half thickness of the slab of a point cloud's section (m).
        thickness_px: contour half width in pixels (0: one pixel wide).
    """

    def __init__(self, shapes: dict, fan_mask: np.ndarray | None = None,
                 colors: dict[str, tuple[int, int, int]] | None = None,
                 tolerance_m: float = 1.0e-3, thickness_px: int = 1) -> None:
        if not isinstance(shapes, dict) or not shapes:
            raise ValueError("shapes must be a non-empty dict level -> mesh or (N, 3) points")
        if not (np.isfinite(tolerance_m) and tolerance_m > 0):
            raise ValueError(f"tolerance_m must be positive, got {tolerance_m}")
        if int(thickness_px) < 0:
            raise ValueError(f"thickness_px must be >= 0, got {thickness_px}")
        self._slicers: dict[str, PlaneSlicer] = {}
        self._clouds: dict[str, np.ndarray] = {}
        for name, shape in shapes.items():
            if hasattr(shape, "faces"):
                self._slicers[name] = PlaneSlicer(shape)
            else:
                pts = np.asarray(shape, dtype=np.float64)
                if pts.ndim != 2 or pts.shape[1] != 3 or not np.isfinite(pts).all():
                    raise ValueError(f"shape of {name!r} must be a mesh or finite (N, 3) "
                                     f"points, got shape {pts.shape}")
                self._clouds[name] = pts
        self.fan_mask = None if fan_mask is None else np.asarray(fan_mask, dtype=bool)
        self.colors = {**LEVEL_COLORS, **(colors or {})}
        self.tolerance_m = float(tolerance_m)
        self.thickness_px = int(thickness_px)

    @property
    def levels(self) -> list[str]:
        return [*self._slicers, *self._clouds]

    def contours(self, T_world_image) -> dict[str, np.ndarray]:
        """level -> pixel segments (M, 2, 2) or section points (K, 2) in this plane."""
        out: dict[str, np.ndarray] = {}
        T = _check_T(T_world_image)
        origin, normal = plane_of(T)
        for name, s in self._slicers.items():
            seg = s._cut(T, origin, normal)
            if len(seg):
                out[name] = seg
        for name, pts in self._clouds.items():
            c = _to_image(T, pts)
            sec = c[np.abs(c[:, 2]) <= self.tolerance_m, :2]
            if len(sec):
                out[name] = sec
        return out

    def draw(self, image: np.ndarray, T_world_image) -> FrameOverlay:
        """Draw the cuts on a (H, W) uint8 B-mode (or (H, W, 3) RGB) frame."""
        img = np.asarray(image)
        if img.ndim == 2:
            rgb = np.repeat(img.astype(np.uint8)[..., None], 3, axis=2)
        elif img.ndim == 3 and img.shape[2] == 3:
            rgb = img.astype(np.uint8, copy=True)
        else:
            raise ValueError(f"image must be (H, W) or (H, W, 3), got shape {img.shape}")
        if self.fan_mask is not None and self.fan_mask.shape != rgb.shape[:2]:
            raise ValueError(f"fan_mask shape {self.fan_mask.shape} differs from the image "
                             f"{rgb.shape[:2]}")
        cont = self.contours(T_world_image)
        for name, c in cont.items():
            color = self.colors.get(name, _FALLBACK_COLOR)
            if c.ndim == 3:
                paint(rgb, densify(c), color, self.thickness_px, self.fan_mask)
            else:
                paint(rgb, c, color, self.thickness_px + 1, self.fan_mask)
        return FrameOverlay(rgb, cont)


def contour_points(contours: dict[str, np.ndarray], step_px: float = 0.25) -> np.ndarray:
    """(P, 2) pixel points of every level's contour (segments densified)."""
    parts = [densify(c, step_px) if c.ndim == 3 else c for c in contours.values()]
    parts = [p for p in parts if len(p)]
    return np.concatenate(parts) if parts else np.zeros((0, 2))


def echo_pixels(bone_depth_m: np.ndarray, probe) -> np.ndarray:
    """(K, 2) pixel ``(col, row)`` of the true first bone hit of each scan line.

    Args:
        bone_depth_m: (n_lines,) depth (m) of the first bone hit along each line, NaN
            where the line reaches no bone (``BModeResult.bone_depth_m[i]``).
        probe: the :class:`envs.world.us_probe.CurvilinearProbe` that made the frame.
    """
    depth = np.asarray(bone_depth_m, dtype=np.float64).reshape(-1)
    if depth.shape != (probe.n_lines,):
        raise ValueError(f"bone_depth_m must have {probe.n_lines} entries, got {depth.shape}")
    lines = np.flatnonzero(np.isfinite(depth))
    p = probe.polar_to_probe(lines, depth[lines] / probe.sample_spacing_m)
    T = probe.T_probe_image
    return np.column_stack([(p[:, 0] - T[0, 3]) / T[0, 0], (p[:, 2] - T[2, 3]) / T[2, 1]])


def echo_distances_m(contours: dict[str, np.ndarray], bone_depth_m: np.ndarray, probe
                     ) -> np.ndarray:
    """(K,) distance (m) in the image plane from each scan line's true bone echo to the
    nearest drawn contour; empty when the frame has no echo, inf when no contour."""
    echo = echo_pixels(bone_depth_m, probe)
    if len(echo) == 0:
        return np.zeros(0)
    pts = contour_points(contours)
    if len(pts) == 0:
        return np.full(len(echo), np.inf)
    return cKDTree(pts).query(echo)[0] * probe.pixel_size_m

