"""Top-down maps of the scan region: the image part of the sweep environment's observation.

The region is an axis-aligned rectangle of the world x-y plane (metres) seen from
above (from +z, posterior). A map is an (H, W) grid: row 0 is the cranial edge
(largest y), row H - 1 the caudal one; column 0 is the smallest x (the patient's
left), column W - 1 the largest (the right). Each cell holds one channel value per map:

========  ==================  =======================================================
channel   name                value (uint8)
========  ==================  =======================================================
0         coverage            255 where an acquired image plane passed over the cell
1         surface_depth       observed bone surface (topmost point of the cell)
2         completion_depth    completed shape of every level (topmost point)
3         uncertainty         expected error of the completed points (largest in the cell)
========  ==================  =======================================================

Depths are encoded as ``1 + 254 * clip((z_ref - z) / depth_scale_m, 0, 1)`` with
``z_ref`` the probe face height at the start of the episode, so 0 means "nothing
here" and larger values lie deeper; uncertainty as
``1 + 254 * clip(error / uncertainty_scale_m, 0, 1)`` with ``error`` the calibrated
expected distance of a completed point to the true surface
(:class:`completion.uncertainty.ErrorModel`).
"""

from __future__ import annotations

import numpy as np
from numba import njit

CHANNELS = ("coverage", "surface_depth", "completion_depth", "uncertainty")


class ScanMaps:
    """The four top-down maps of one episode.

    Args:
        region_m: (2, 2) [[xmin, ymin], [xmax, ymax]] world x-y of the region (m).
        shape: (H, W) cells (rows along -y, columns along +x).
        z_ref_m: reference height (m, world z) the depths are measured down from.
        depth_scale_m: depth (m) mapped to the top of the uint8 range.
        uncertainty_scale_m: expected error (m) mapped to the top of the range.
    """

    def __init__(self, region_m: np.ndarray, shape: tuple[int, int], z_ref_m: float,
                 depth_scale_m: float = 0.12, uncertainty_scale_m: float = 0.005) -> None:
        region = np.asarray(region_m, dtype=np.float64)
        if region.shape != (2, 2) or not np.isfinite(region).all() \
                or np.any(region[1] <= region[0]):
            raise ValueError(f"region_m must be [[xmin, ymin], [xmax, ymax]] with max > min, "
                             f"got {region.tolist()}")
        h, w = (int(v) for v in shape)
        if h < 2 or w < 2:
            raise ValueError(f"shape must be two integers >= 2, got {shape}")
        for name, v in (("z_ref_m", z_ref_m), ("depth_scale_m", depth_scale_m),
                        ("uncertainty_scale_m", uncertainty_scale_m)):
            if not np.isfinite(v):
                raise ValueError(f"{name} must be finite, got {v}")
        if depth_scale_m <= 0 or uncertainty_scale_m <= 0:
            raise ValueError("depth_scale_m and uncertainty_scale_m must be positive")
        self.region_m, self.shape = region, (h, w)
        self.z_ref_m = float(z_ref_m)
        self.depth_scale_m, self.uncertainty_scale_m = float(depth_scale_m), \
            float(uncertainty_scale_m)
        self.cell_m = (region[1] - region[0]) / np.array([w, h])  # (x, y) cell size
        self.maps = np.zeros((len(CHANNELS), h, w), dtype=np.uint8)

    # ---------------------------------------------------------------- geometry
    def cells(self, xy_m: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(rows, cols, inside) of (N, 2) world x-y points; rows/cols valid where inside."""
        xy = np.asarray(xy_m, dtype=np.float64).reshape(-1, 2)
        f = (xy - self.region_m[0]) / self.cell_m
        col = np.floor(f[:, 0]).astype(np.int64)
        row = self.shape[0] - 1 - np.floor(f[:, 1]).astype(np.int64)
        inside = (col >= 0) & (col < self.shape[1]) & (row >= 0) & (row < self.shape[0])
        return row, col, inside

    def cell_centres(self) -> np.ndarray:
        """(H, W, 2) world x-y (m) of every cell centre."""
        h, w = self.shape
        x = self.region_m[0, 0] + (np.arange(w) + 0.5) * self.cell_m[0]
        y = self.region_m[0, 1] + (h - 1 - np.arange(h) + 0.5) * self.cell_m[1]
        return np.stack(np.meshgrid(x, y, indexing="xy"), axis=-1)

    def _splat_max(self, xy: np.ndarray, values: np.ndarray) -> np.ndarray:
        """(H, W) float: the largest value per cell, -inf where none falls."""
        row, col, inside = self.cells(xy)
        out = np.full(self.shape, -np.inf)
        _maximum_at(out, row, col, inside, np.asarray(values, np.float64).reshape(-1))
        return out

    def _encode(self, v: np.ndarray, scale: float) -> np.ndarray:
        code = 1.0 + 254.0 * np.clip(v / scale, 0.0, 1.0)
        return np.where(np.isfinite(v), np.rint(code), 0.0).astype(np.uint8)

    # ---------------------------------------------------------------- updates
    def add_coverage(self, xy_m: np.ndarray) -> None:
        """Mark the cells under (N, 2) world x-y points as covered."""
        row, col, inside = self.cells(xy_m)
        self.maps[0, row[inside], col[inside]] = 255

    def _depth_map(self, points_m: np.ndarray) -> np.ndarray:
        pts = np.asarray(points_m, dtype=np.float64).reshape(-1, 3)
        top = self._splat_max(pts[:, :2], pts[:, 2])
        return self._encode(np.where(np.isfinite(top), self.z_ref_m - top, np.nan),
                            self.depth_scale_m)

    def set_surface(self, points_m: np.ndarray) -> None:
        """Redraw the observed-surface map from all (N, 3) observed world points."""
        self.maps[1] = self._depth_map(points_m)

    def set_completion(self, points_m: np.ndarray, uncertainty_m: np.ndarray) -> None:
        """Redraw the completion maps from (M, 3) completed world points and their
        (M,) uncertainty (m: the expected error of each point)."""
        pts = np.asarray(points_m, dtype=np.float64).reshape(-1, 3)
        spread = np.asarray(uncertainty_m, dtype=np.float64).reshape(-1)
        if spread.shape[0] != pts.shape[0]:
            raise ValueError(f"uncertainty_m has {spread.shape[0]} values for {len(pts)} "
                             f"points")
        self.maps[2] = self._depth_map(pts)
        worst = self._splat_max(pts[:, :2], spread)
        self.maps[3] = self._encode(np.where(np.isfinite(worst), worst, np.nan),
                                    self.uncertainty_scale_m)

    def observation(self) -> np.ndarray:
        """A fresh (4, H, W) uint8 copy of the maps."""
        return self.maps.copy()


@njit(cache=True, nogil=True)
def _maximum_at(out, row, col, inside, values):
    """``np.maximum.at(out, (row[inside], col[inside]), values[inside])`` as one loop
    (NaN wins, as in np.maximum), without its per-element dispatch."""
    for n in range(len(values)):
        if inside[n]:
            v, o = values[n], out[row[n], col[n]]
            if v > o or v != v:
                out[row[n], col[n]] = v
