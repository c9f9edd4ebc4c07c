"""Posterior, lateral and axial renderings of a spine, for people to judge it.

A small depth-buffer renderer: every mesh vertex is splatted into a pixel grid seen
along one world axis, the nearest wins, and it is shaded by its normal.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from envs.core.io import save_figure

#: colour per level name (RGB 0-1)
COLOURS = {"T12": (0.55, 0.55, 0.8), "L1": (0.85, 0.45, 0.4), "L2": (0.9, 0.7, 0.35),
           "L3": (0.55, 0.8, 0.45), "L4": (0.4, 0.7, 0.85), "L5": (0.7, 0.5, 0.85),
           "S": (0.8, 0.8, 0.75)}


def render(meshes: dict, axes: tuple[int, int], depth_axis: int, toward: float,
           pixel_m: float = 0.6e-3) -> tuple[np.ndarray, tuple[float, float, float, float]]:
    """Render ``meshes`` (name -> trimesh) seen along world axis ``depth_axis``.

    Args:
        axes: world axes shown horizontally and vertically.
        depth_axis: the viewing axis; ``toward`` (+1 / -1) is the side of the camera.
        pixel_m: pixel size in metres.

    Returns:
        (H, W, 3) float image (rows go up the vertical axis when drawn with
        ``origin="lower"``) and its extent (left, right, bottom, top) in metres.
    """
    if toward not in (1, -1, 1.0, -1.0):
        raise ValueError(f"toward must be +1 or -1, got {toward}")
    pts, nrm, col = [], [], []
    for name, m in meshes.items():
        # vertices and face centres: dense enough to cover pixels about one edge long
        p = np.concatenate([m.vertices, m.triangles_center])
        pts.append(p)
        nrm.append(np.concatenate([m.vertex_normals, m.face_normals]))
        col.append(np.tile(COLOURS.get(name, (0.8, 0.8, 0.8)), (len(p), 1)))
    p = np.concatenate(pts)
    n = np.concatenate(nrm)
    c = np.concatenate(col)
    a, b = axes
    lo = p[:, [a, b]].min(0) - 2e-3
    hi = p[:, [a, b]].max(0) + 2e-3
    size = np.ceil((hi - lo) / pixel_m).astype(int) + 1
    ij = np.floor((p[:, [a, b]] - lo) / pixel_m).astype(int)
    light = np.zeros(3)
    light[depth_axis] = toward
    shade = 0.25 + 0.75 * np.clip(n @ light, 0.0, 1.0)
    pid = ij[:, 1] * size[0] + ij[:, 0]
    order = np.lexsort((toward * p[:, depth_axis], pid))
    ps = pid[order]
    last = order[np.r_[ps[1:] != ps[:-1], True]]  # nearest vertex per pixel
    img = np.ones((size[1], size[0], 3))
    img[ij[last, 1], ij[last, 0]] = c[last] * shade[last, None]
    return img, (lo[0], hi[0], lo[1], hi[1])


def save_views(spine, path: Path | str, axial_level: str = "L3",
               pixel_m: float | None = None) -> Path:
    """Write a PNG with posterior, lateral (from the right, world +x) and axial (from above,
    ``axial_level`` only) views of ``spine``; return its path. ``pixel_m`` defaults
    to the mesh edge length (0.6 mm at the default 0.5 mm meshing)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if axial_level not in spine.meshes:
        raise ValueError(f"axial_level {axial_level!r} not in the spine ({spine.levels})")
    axial = spine.meshes[axial_level]
    frames = spine.params.get("frames", {}) if spine.params else {}
    axial_frame = "world"
    if axial_level in frames:
        # seen along its own body axis, so lordosis does not smear the section
        T = np.asarray(frames[axial_level])
        axial = axial.copy()
        axial.apply_transform(np.linalg.inv(T))
        axial.apply_translation(T[:3, 3])
        axial_frame = "body axis"
    if pixel_m is None:
        edge = float(np.mean(axial.edges_unique_length))
        pixel_m = max(0.6e-3, 1.2 * edge)
    views = [
        ("posterior (x right, y cranial)", render(spine.meshes, (0, 1), 2, 1.0, pixel_m), "x", "y"),
        ("lateral from the right (z posterior, y cranial)",
         render(spine.meshes, (2, 1), 0, 1.0, pixel_m), "z", "y"),
        (f"axial {axial_level} from above along its {axial_frame} (x right, z posterior)",
         render({axial_level: axial}, (0, 2), 1, 1.0, pixel_m), "x", "z"),
    ]
    fig, axs = plt.subplots(1, 3, figsize=(16, 7), gridspec_kw={"width_ratios": [1.0, 1.0, 1.1]})
    for ax, (title, (img, ext), xl, yl) in zip(axs, views, strict=True):
        ax.imshow(img, origin="lower", extent=[e * 1e3 for e in ext], interpolation="nearest")
        ax.set_title(title, fontsize=10)
        ax.set_xlabel(f"{xl} (mm)")
        ax.set_ylabel(f"{yl} (mm)")
    seed = getattr(spine, "seed", None)
    fig.suptitle(f"procedural lumbar spine, seed {seed}")
    fig.tight_layout()
    path = Path(path)
    save_figure(fig, path, dpi=110)
    return path
