"""Gallery of typical lumbar views: ``python -m envs.world.us_gallery --out DIR``.

``--seeds 0 1 2 --gel`` instead writes ``views.png``: the three standard views (one
column each) of several patients and the gel phantom (one row each), labelled as a
sonographer would name what shows: each bone echo by its level (from the first bone
each scan line meets) and the landmarks within 4 mm of the image plane (SP spinous
process tip, LAM lamina, AP articular process / facet joint, TP transverse process).

Samples a spine, builds its phantom and writes, for each view, a PNG of the B-mode
image beside the true bone mask (drawn over a dimmed copy of the image), plus
``gallery.png`` with all views stacked:

* ``transverse_spinous.png``: transverse, over the L3 spinous process (the process
  and the laminae form a fan, dark shadow below);
* ``transverse_interspace.png``: transverse, between the L3 and L4 spinous processes
  at the facet joints (paired articular humps, the deeper line through the window);
* ``paramedian_sagittal.png``: paramedian sagittal oblique, over the laminae about
  1 cm off the midline and tilted towards it, of the level and the next one down
  (the "sawtooth" of consecutive laminae with the interlaminar windows between),
  where the skin lets the face couple best.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from envs.core import labels as lab
from envs.core.io import atomic_path, save_figure
from envs.world.anatomy import sample_spine
from envs.world.phantom import Phantom
from envs.world.ultrasound import (
    CurvilinearProbe,
    line_points_world,
    probe_pose_looking_down,
    simulate_bmode,
)


def skin_point(phantom: Phantom, x_m: float, y_m: float) -> np.ndarray:
    """(3,) world point where a vertical line at (x, y) first enters the body from above."""
    i, j, _ = np.rint(phantom.world_to_index([x_m, y_m, 0.0])).astype(int)
    nx, ny, _ = phantom.shape
    if not (0 <= i < nx and 0 <= j < ny):
        raise ValueError(f"(x, y) = ({x_m}, {y_m}) m lies outside the phantom")
    column = phantom.labels[i, j]
    body = np.flatnonzero(column != lab.AIR)
    if body.size == 0:
        raise ValueError(f"no tissue under (x, y) = ({x_m}, {y_m}) m")
    k = body[-1]  # z is up: the highest non-air voxel is the skin (or gel top)
    return phantom.index_to_world([i, j, k]) + [0.0, 0.0, 0.5 * phantom.spacing_m]


def first_bone_depth(phantom: Phantom, x_m: float, y_m: float) -> float:
    """Depth (metres below the skin) of the first bone on the vertical line at (x, y);
    inf when the line meets no bone."""
    top = skin_point(phantom, x_m, y_m)
    i, j, k = np.rint(phantom.world_to_index(top - [0.0, 0.0, 0.5 * phantom.spacing_m]))
    column = phantom.labels[int(i), int(j), : int(k) + 1][::-1]
    hits = np.flatnonzero(np.isin(column, list(lab.BONE_LABELS)))
    return float(hits[0] * phantom.spacing_m) if hits.size else float("inf")


def interlaminar_window_y(phantom: Phantom, level: str, below: str) -> float:
    """World y (metres) between ``level`` and ``below`` where the midline beam reaches
    deepest before it meets bone: the interlaminar window."""
    lm = phantom.spine.landmarks
    x = 0.5 * (lm[f"{level}/lamina_center"][0] + lm[f"{below}/lamina_center"][0])
    y0, y1 = sorted((lm[f"{level}/lamina_center"][1], lm[f"{below}/lamina_center"][1]))
    ys = np.arange(y0, y1, 0.5e-3)
    depths = np.array([first_bone_depth(phantom, x, y) for y in ys])
    # Centre of the deepest plateau (a line through the disc meets no bone at all),
    # so the view sits in the middle of the window.
    best = np.flatnonzero(depths >= np.max(depths) - 1e-3)
    return float(ys[best].mean())


def best_coupled_pose(phantom: Phantom, poses: np.ndarray) -> np.ndarray:
    """The pose of ``poses`` (N, 4, 4) whose image shows most of its fan: on a bumpy
    back the curved face couples fully only where the skin is flat enough."""
    probe = CurvilinearProbe()
    images = simulate_bmode(phantom, poses, probe).images
    return poses[int(np.argmax((images[:, probe.fan_mask] > 0).mean(axis=1)))]


#: Paramedian sagittal oblique view: the plane over the laminae, this fraction of the
#: way from the midline to the facet joints, the beam tilted this much towards the
#: midline (sonographers aim 10-15 degrees medially to see through the interlaminar
#: windows; Karmakar, Anaesthesia 64 (2009) 1121).
PSO_LATERAL_FRACTION = 0.55
PSO_TILT_RAD = np.deg2rad(12.0)


def tilted_towards_midline(T: np.ndarray, x_m: float, angle_rad: float) -> np.ndarray:
    """(4, 4) ``T`` turned about its own position by ``angle_rad`` around world y, so
    that a beam at world x = ``x_m`` points towards x = 0."""
    a = np.sign(x_m) * angle_rad  # the beam (0, 0, -1) turns to (-sin a, 0, -cos a)
    R = np.array([[np.cos(a), 0.0, np.sin(a)], [0.0, 1.0, 0.0], [-np.sin(a), 0.0, np.cos(a)]])
    out = T.copy()
    out[:3, :3] = R @ T[:3, :3]
    return out


def gallery_views(phantom: Phantom, level: str = "L3") -> dict[str, np.ndarray]:
    """name -> T_world_probe (4, 4) of the standard views around ``level``."""
    if phantom.spine is None:
        raise ValueError("the phantom has no spine landmarks")
    lm = phantom.spine.landmarks
    nxt = {"L1": "L2", "L2": "L3", "L3": "L4", "L4": "L5"}.get(level)
    if nxt is None:
        raise ValueError(f"level must be one of L1..L4, got {level!r}")
    tip = lm[f"{level}/spinous_tip"]
    lamina = lm[f"{level}/lamina_center"]
    side_x = 0.5 * (abs(lm[f"{level}/facet_left"][0]) + abs(lm[f"{level}/facet_right"][0]))
    window_y = interlaminar_window_y(phantom, level, nxt)
    pso_x = lamina[0] + PSO_LATERAL_FRACTION * side_x
    return {
        "transverse_spinous": probe_pose_looking_down(skin_point(phantom, tip[0], tip[1])),
        "transverse_interspace": probe_pose_looking_down(
            skin_point(phantom, lamina[0], window_y)),
        "paramedian_sagittal": best_coupled_pose(phantom, np.stack([
            tilted_towards_midline(probe_pose_looking_down(skin_point(phantom, pso_x, y),
                                                           np.pi / 2), pso_x - lamina[0],
                                   PSO_TILT_RAD)
            for y in np.linspace(lm[f"{nxt}/lamina_center"][1], lamina[1], 9)])),
    }


def side_by_side(image: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(H, 2W + 4, 3) uint8: the B-mode, a gap, and the mask in red over the dimmed image."""
    grey = np.repeat(image[..., None], 3, axis=2)
    over = (0.5 * grey).astype(np.uint8)
    over[mask] = [255, 40, 40]
    gap = np.full((image.shape[0], 4, 3), 255, np.uint8)
    return np.concatenate([grey, gap, over], axis=1)


def write_png(path: Path, rgb: np.ndarray) -> None:
    import imageio.v3 as iio

    with atomic_path(path) as tmp:
        iio.imwrite(tmp, rgb, extension=".png")


#: What a sonographer names in each view (the column titles of ``views.png``).
VIEW_TITLES = {
    "transverse_spinous": "transverse, spinous process:\nSP tip echo, laminae, shadow",
    "transverse_interspace": "transverse interlaminar:\nAP, TP, posterior / anterior complex",
    "paramedian_sagittal": "paramedian sagittal oblique:\nlaminae of two levels, gap between",
}
#: Landmark name suffix -> the sonographer's abbreviation.
LANDMARK_TAGS = {"spinous_tip": "SP", "lamina_center": "LAM", "facet_left": "AP",
                 "facet_right": "AP", "tp_left": "TP", "tp_right": "TP"}


def view_labels(phantom: Phantom, T_world_probe: np.ndarray, probe: CurvilinearProbe,
                max_off_plane_m: float = 4e-3) -> list[tuple[float, float, str]]:
    """``(row, col, text)`` image positions to label in one view: each level whose
    bone is the first that at least 3 scan lines meet (at the median of those hits),
    and the spine landmarks within ``max_off_plane_m`` of the image plane."""
    T_img = T_world_probe @ probe.T_probe_image
    inv = np.linalg.inv(T_img)
    pts = line_points_world(T_world_probe[None], probe)[0]  # (L, S, 3)
    labels = phantom.label_at(pts.reshape(-1, 3)).reshape(pts.shape[:2])
    bone = np.isin(labels, list(lab.BONE_LABELS))
    first = np.where(bone.any(1), bone.argmax(1), -1)
    out: list[tuple[float, float, str]] = []
    hits = {}
    for ln in np.flatnonzero(first >= 0):
        hits.setdefault(int(labels[ln, first[ln]]), []).append(pts[ln, first[ln]])
    for level, p in hits.items():
        if len(p) >= 3:
            c = inv @ np.append(np.median(np.stack(p), 0), 1.0)
            out.append((c[1] - 6.0, c[0], lab.NAMES.get(level, str(level))))
    if phantom.spine is not None:
        for name, p in phantom.spine.landmarks.items():
            tag = LANDMARK_TAGS.get(name.split("/")[-1])
            if tag is None:
                continue
            c = inv @ np.append(p, 1.0)
            h, w = probe.image_shape
            r, k = int(round(c[1])), int(round(c[0]))
            if (abs(c[2]) * probe.pixel_size_m < max_off_plane_m and 0 <= k < w and 0 <= r < h
                    and probe.fan_mask[r, k]):
                out.append((c[1], c[0], tag))
    return out


def views_figure(path: Path, seeds: list[int], gel: bool, level: str = "L3") -> Path:
    """``views.png``: the standard views of each patient seed (and the gel phantom),
    labelled by :func:`view_labels`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [(f"patient {s}", Phantom.from_spine(sample_spine(s), kind="patient"), s)
            for s in seeds]
    if gel:
        rows.append(("gel phantom", Phantom.from_spine(sample_spine(seeds[0]), kind="phantom"),
                     seeds[0]))
    probe = CurvilinearProbe()
    fig, axes = plt.subplots(len(rows), 3, figsize=(10.5, 3.3 * len(rows)), squeeze=False)
    for r, (name, phantom, seed) in enumerate(rows):
        views = gallery_views(phantom, level)
        res = simulate_bmode(phantom, np.stack(list(views.values())), probe, seed=seed)
        for c, view in enumerate(views):
            ax = axes[r, c]
            ax.imshow(res.images[c], cmap="gray", vmin=0, vmax=255)
            for row, col, text in view_labels(phantom, views[view], probe):
                ax.text(col, row, text, color="yellow", fontsize=7, ha="center",
                        va="bottom", bbox=dict(fc="black", alpha=0.4, lw=0, pad=0.5))
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_ylim(probe.image_shape[0] * 0.75, 0)
            if r == 0:
                ax.set_title(VIEW_TITLES[view], fontsize=8)
            if c == 0:
                ax.set_ylabel(f"{name}, {level}", fontsize=8)
    fig.tight_layout()
    save_figure(fig, path, dpi=110)
    return path


def main(argv: list[str] | None = None) -> list[Path]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, required=True, help="folder for the PNGs")
    p.add_argument("--seed", type=int, default=0, help="spine and speckle seed")
    p.add_argument("--seeds", type=int, nargs="+", default=None,
                   help="several patients: write the labelled views.png only")
    p.add_argument("--gel", action="store_true", help="with --seeds: add the gel phantom")
    p.add_argument("--kind", choices=("patient", "phantom"), default="patient")
    p.add_argument("--level", default="L3", help="vertebra of the views (L1..L4)")
    args = p.parse_args(argv)
    if args.seeds:
        path = views_figure(args.out / "views.png", args.seeds, args.gel, args.level)
        print(path)
        return [path]
    phantom = Phantom.from_spine(sample_spine(args.seed), kind=args.kind)
    views = gallery_views(phantom, args.level)
    # A water-like gel barely attenuates: the operator turns the TGC down.
    probe = CurvilinearProbe()
    res = simulate_bmode(phantom, np.stack(list(views.values())), probe, seed=args.seed)
    written, panels = [], []
    for k, name in enumerate(views):
        rgb = side_by_side(res.images[k], res.bone_masks[k])
        path = args.out / f"{name}.png"
        write_png(path, rgb)
        written.append(path)
        panels.append(rgb)
    gap = np.full((4, panels[0].shape[1], 3), 255, np.uint8)
    stacked = np.concatenate([x for pnl in panels for x in (pnl, gap)][:-1], axis=0)
    write_png(args.out / "gallery.png", stacked)
    written.append(args.out / "gallery.png")
    for path in written:
        print(path)
    return written


if __name__ == "__main__":
    main()
