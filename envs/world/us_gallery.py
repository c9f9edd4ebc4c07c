"""Gallery of typical lumbar views: ``python -m envs.world.us_gallery --out DIR``.

Samples a spine, builds its phantom and writes, for each view, a PNG of the B-mode
image beside the true bone mask (drawn over a dimmed copy of the image), plus
``gallery.png`` with all views stacked:

* ``transverse_spinous.png``: transverse, over the L3 spinous process (the process
  and the laminae form a fan, dark shadow below);
* ``transverse_interspace.png``: transverse, between the L3 and L4 spinous processes
  at the facet joints (paired articular humps, the deeper line through the window);
* ``paramedian_sagittal.png``: sagittal, 15-20 mm off the midline over the laminae
  of the level and the next one down (the "sawtooth" of consecutive laminae), where
  the skin lets the face couple best.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from envs.core import labels as lab
from envs.core.io import atomic_path
from envs.world.anatomy import sample_spine
from envs.world.phantom import Phantom
from envs.world.ultrasound import CurvilinearProbe, probe_pose_looking_down, simulate_bmode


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
    return {
        "transverse_spinous": probe_pose_looking_down(skin_point(phantom, tip[0], tip[1])),
        "transverse_interspace": probe_pose_looking_down(
            skin_point(phantom, lamina[0], window_y)),
        "paramedian_sagittal": best_coupled_pose(phantom, np.stack([
            probe_pose_looking_down(skin_point(phantom, side_x, y), np.pi / 2)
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


def main(argv: list[str] | None = None) -> list[Path]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, required=True, help="folder for the PNGs")
    p.add_argument("--seed", type=int, default=0, help="spine and speckle seed")
    p.add_argument("--kind", choices=("patient", "phantom"), default="patient")
    p.add_argument("--level", default="L3", help="vertebra of the views (L1..L4)")
    args = p.parse_args(argv)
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
