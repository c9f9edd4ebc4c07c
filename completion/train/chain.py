"""Partial clouds made by the simulated imaging chain, for realistic evaluation.

phantom -> probe poses on the skin along a sweep -> ``simulate_bmode`` bone masks ->
``Compounder`` -> ``extract_surface_points`` -> vertebra levels -> ``level_crops`` with
neighbour context, all by :class:`envs.pipeline.ScanPipeline`. The masks are the
simulator's true bone masks (the oracle segmentation) and the levels those of the
nearest bone mesh (oracle levels) unless a segmenter / level classifier is passed in,
so this measures the completion on what the chain's geometry lets the probe see.

World frame, metres: x to the patient's right, y cranial, z posterior (up).
"""

from __future__ import annotations

import numpy as np
import trimesh

from completion.dataset import DATA_SPACING_M, pairs_from_partials, spine_for_seed
from completion.partial import RaySweep
from envs.core.labels import LUMBAR
from envs.pipeline import PipelineConfig, ScanPipeline
from envs.world.level_truth import LevelOracle
from envs.world.phantom import Phantom
from envs.world.ultrasound import probe_pose_looking_down

#: The paper's Linear scan: one midline pass, a frame every 2 mm.
LINEAR_SWEEP = RaySweep(step_m=0.002)


def sweep_poses(phantom, sweep: RaySweep = LINEAR_SWEEP) -> np.ndarray:
    """(N, 4, 4) T_world_probe of a transverse probe on the skin along ``sweep``.

    The probe face sits where a vertical line at (x, y) meets the phantom's back
    surface; ``sweep.roll_rad`` tilts it about world y.
    """
    if phantom.back_surface is None:
        raise ValueError("the phantom has no back_surface to place the probe on")
    meshes = phantom.spine.meshes if phantom.spine is not None else None
    if sweep.y_range_m is not None:
        y0, y1 = sweep.y_range_m
    elif meshes:
        lv = [m for k, m in meshes.items() if k in LUMBAR] or list(meshes.values())
        y0 = max(m.bounds[1][1] for m in lv)
        y1 = min(m.bounds[0][1] for m in lv)
    else:
        raise ValueError("sweep.y_range_m is needed for a phantom without a spine")
    ys = np.arange(y0, y1, -sweep.step_m) if y0 > y1 else np.arange(y0, y1, sweep.step_m)
    rolls = sweep.roll_rad * (len(sweep.lateral_offsets_m) // len(sweep.roll_rad))
    top = phantom.extent_m[1, 2] + 0.05
    poses = []
    for x0, roll in zip(sweep.lateral_offsets_m, rolls, strict=True):
        o = np.column_stack([np.full(len(ys), x0), ys, np.full(len(ys), top)])
        loc, idx, _ = phantom.back_surface.ray.intersects_location(
            o, np.tile([0.0, 0.0, -1.0], (len(o), 1)), multiple_hits=False)
        R = trimesh.transformations.rotation_matrix(roll, [0, 1, 0])
        for p in loc[np.argsort(idx)]:
            T = probe_pose_looking_down(p)
            T[:3, :3] = R[:3, :3] @ T[:3, :3]
            poses.append(T)
    if not poses:
        raise ValueError("no probe pose meets the back surface")
    return np.asarray(poses)


def chain_partials(phantom, sweep: RaySweep = LINEAR_SWEEP, n_points: int = 4096,
                   margin_m: float = 0.005, segmenter=None, level_classifier=None,
                   device: str = "cpu", seed: int = 0) -> dict[str, np.ndarray]:
    """Per-level partial clouds (world metres, with neighbour context) from the chain.

    The probe poses of ``sweep`` go through the one scan pipeline
    (:class:`envs.pipeline.ScanPipeline`, its default compounding), without completion.

    Args:
        phantom: :class:`envs.world.phantom.Phantom` with a back surface (and a spine for
            the true levels).
        sweep: the passes of the probe (transverse, along y).
        n_points: surface points drawn from the compounded volume (FPS).
        margin_m: growth of each level's crop box (metres).
        segmenter: object with ``predict(images) -> masks``; None uses the true masks.
        level_classifier: object with ``predict(points) -> 1..5 / 0``; None uses the
            true levels of ``phantom.spine``'s meshes.
        device: torch device of the simulator.
        seed: speckle seed of the simulator.
    """
    if level_classifier is None and phantom.spine is None:
        raise ValueError("true levels need phantom.spine; pass a level_classifier")
    config = PipelineConfig(slice_thickness_m=max(sweep.step_m, 5e-4), n_surface_points=n_points,
                            crop_margin_m=margin_m, speckle_seed=int(seed), device=device)
    pipe = ScanPipeline(phantom, config, segmenter=segmenter, level_classifier=level_classifier,
                        oracle=None if level_classifier is not None
                        else LevelOracle(phantom.spine.meshes))
    pipe.add_frames(sweep_poses(phantom, sweep))
    est = pipe.update()
    return {name: est.points_m[crop.indices] for name, crop in est.crops.items()}


def chain_pairs(seed: int, sweeps: tuple[RaySweep, ...] = (LINEAR_SWEEP,), n_in: int = 2048,
                n_truth: int = 4096, source: str = "auto") -> dict[str, np.ndarray]:
    """Pairs (as :func:`completion.dataset.pairs_from_partials`) of spine ``seed`` whose
    partials come from the chain, one set per sweep."""
    spine = spine_for_seed(seed, source)
    phantom = Phantom.from_spine(spine, spacing_m=DATA_SPACING_M)
    partials = [chain_partials(phantom, sw, seed=int(seed)) for sw in sweeps]
    return pairs_from_partials(partials, spine.meshes, spine.landmarks,
                               np.random.default_rng([int(seed), 5]), n_in, n_truth)
