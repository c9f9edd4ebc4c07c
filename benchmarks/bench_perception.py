"""Speed (and, with --quality, accuracy) of the perception stages.

    python -m benchmarks.bench_perception [--out results/bench] [--repeats 5] [--quality]

Figures:
- segmentation_fps_batch32[_1thread]: U-Net frames/s on 256x256 frames, batches of 32.
- compounding_fps: Compounder.add frames/s on a 400-frame sweep of 256x256 masks
  (bone lines of ~700 px per frame, 0.5 mm pixels and grid).
- surface_ms: extract_surface_points (marching-cubes vertices + FPS of 4096) on it.
- pointnet_ms_4096_1thread: LevelClassifier.predict on 4096 points, one core.
- load_avg_1min_before/after: the machine's load, since timings on a shared CPU
  depend on it.
- with --quality and the anatomy and simulator present: true masks of a Linear sweep
  over sample_spine(100000) compounded -> surface points; median / 90th percentile
  distance (mm) to the true bone meshes.
"""

from __future__ import annotations

import os
import sys

import numpy as np
import torch

from benchmarks._common import median_time, parse_args, write_report
from envs.world.ultrasound import CurvilinearProbe, simulate_bmode
from perception.compounding import Compounder
from perception.levels import LevelClassifier
from perception.segmentation import BoneSegmenter
from perception.surface import extract_surface_points
from perception.train import data
from perception.unet import UNet


def synthetic_sweep(n: int = 400, h: int = 256, w: int = 256, px: float = 5e-4):
    """Masks and T_world_image of a transverse sweep over a wavy bone surface."""
    rows, cols = np.arange(h)[:, None], np.arange(w)[None, :]
    masks = np.zeros((n, h, w), bool)
    T = np.tile(np.eye(4), (n, 1, 1))
    for i in range(n):
        depth = 80 + 30 * np.sin(cols / 20.0 + i / 15.0)
        masks[i] = (rows >= depth) & (rows < depth + 4) & ((cols % 90) < 60)
        T[i, :3, 0] = [px, 0, 0]
        T[i, :3, 1] = [0, 0, -px]
        T[i, :3, 3] = [-w / 2 * px, -0.1 + i * 5e-4, 0.2]
    return masks, T


def bench_speed(repeats: int) -> dict[str, float]:
    # Timings on a shared machine depend on what else runs: record the load.
    fig: dict[str, float] = {"load_avg_1min_before": os.getloadavg()[0]}
    frames = np.random.default_rng(0).integers(0, 256, (32, 256, 256), dtype=np.uint8)
    seg = BoneSegmenter(UNet(), device="cpu")
    n_threads = torch.get_num_threads()
    fig["segmentation_fps_batch32"] = 32 / median_time(lambda: seg.predict(frames), repeats)
    torch.set_num_threads(1)
    fig["segmentation_fps_batch32_1thread"] = 32 / median_time(lambda: seg.predict(frames),
                                                               repeats)
    pts = np.random.default_rng(1).normal(0, 0.03, (4096, 3))
    clf = LevelClassifier(device="cpu")
    fig["pointnet_ms_4096_1thread"] = 1e3 * median_time(lambda: clf.predict(pts), repeats)
    torch.set_num_threads(n_threads)

    masks, T = synthetic_sweep()

    def compound() -> Compounder:
        c = Compounder()
        for s in range(0, len(masks), 32):
            c.add(masks[s:s + 32], T[s:s + 32])
        return c

    fig["compounding_fps"] = len(masks) / median_time(compound, repeats)
    comp = compound()
    vol = comp.volume()
    fig["compounded_blocks"] = comp.n_blocks
    fig["compounded_mib"] = comp.nbytes / 2**20
    fig["surface_ms"] = 1e3 * median_time(lambda: extract_surface_points(vol, 4096), repeats)
    fig["surface_ms_incl_volume"] = 1e3 * median_time(
        lambda: extract_surface_points(comp, 4096), repeats)
    return fig


def bench_quality() -> dict[str, float]:
    """Compound true masks of a Linear sweep; distance of the points to the meshes."""
    import trimesh

    phantom = data.make_phantom(100_000, kind="patient")
    probe = CurvilinearProbe()
    T_world_probe = data.sweep_poses(phantom, "linear", np.random.default_rng(0))
    res = simulate_bmode(phantom, T_world_probe, probe)
    keep = res.in_contact
    comp = Compounder(slice_thickness_m=1e-3)
    comp.add(res.bone_masks[keep], res.T_world_image[keep])
    pts = extract_surface_points(comp, 4096)
    bones = trimesh.util.concatenate(list(phantom.spine.meshes.values()))
    _, dist, _ = trimesh.proximity.closest_point(bones, pts)
    return {"linear_true_masks_frames": int(keep.sum()), "linear_points": len(pts),
            "linear_median_dist_mm": float(np.median(dist) * 1e3),
            "linear_p90_dist_mm": float(np.percentile(dist, 90) * 1e3)}


def main() -> None:
    quality = "--quality" in sys.argv
    if quality:
        sys.argv.remove("--quality")
    args = parse_args(__doc__.splitlines()[0])
    figures = bench_speed(args.repeats)
    figures["load_avg_1min_after"] = os.getloadavg()[0]
    if quality:
        figures.update(bench_quality())
    path = write_report("perception", figures, args.out)
    for k, v in figures.items():
        print(f"{k:36s} {v:10.2f}")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
