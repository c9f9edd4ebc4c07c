"""Compounder: geometry of planar frames, max on overlap, sparsity, bad input."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from perception.compounding import Compounder, Volume
from perception.surface import extract_surface_points

SP = 5e-4


def _pose(R: np.ndarray, t, px: float) -> np.ndarray:
    """T_world_image with pixel size ``px`` (m), image columns/rows along R's x/z."""
    T = np.eye(4)
    T[:3, 0] = R[:, 0] * px
    T[:3, 1] = R[:, 2] * px
    T[:3, 2] = R[:, 1]  # unused by (col, row, 0, 1) but keeps T invertible
    T[:3, 3] = t
    return T


def _dense(vol: Volume) -> dict[tuple[int, int, int], int]:
    """Voxel (world lattice index) -> value for the non-zero voxels of ``vol``."""
    base = np.rint(vol.origin_m / vol.spacing_m).astype(int)
    return {tuple((base + ijk).tolist()): int(vol.values[tuple(ijk)])
            for ijk in np.argwhere(vol.values)}


def test_max_on_overlap_matches_brute_force():
    rng = np.random.default_rng(0)
    masks = rng.integers(0, 256, size=(4, 9, 11)).astype(np.uint8)
    masks[rng.random(masks.shape) < 0.3] = 0
    # All frames over the same small region, rotated: many voxels receive several pixels.
    Ts = np.stack([_pose(Rotation.from_euler("xyz", rng.normal(0, 0.3, 3)).as_matrix(),
                         rng.normal(0, 3e-4, 3) + [0.01, -0.02, 0.1], 0.9 * SP)
                   for _ in range(4)])
    # Pixels under a voxel and a thin slice: one sample per pixel, as in the reference.
    comp = Compounder(spacing_m=SP, slice_thickness_m=1e-6)
    comp.add(masks[:2], Ts[:2])
    comp.add(masks[2:], Ts[2:])  # incremental adds line up with the one-shot grid
    ref: dict[tuple[int, int, int], int] = {}
    for f in range(4):
        for r in range(masks.shape[1]):
            for c in range(masks.shape[2]):
                v = int(masks[f, r, c])
                if v == 0:
                    continue
                p = (Ts[f] @ [c, r, 0, 1])[:3]
                key = tuple(np.floor(p / SP + 0.5).astype(int).tolist())
                ref[key] = max(ref.get(key, 0), v)
    got = _dense(comp.volume())
    assert got == ref
    assert len(ref) < masks.astype(bool).sum()  # the case really has overlaps


def test_planar_frame_lands_on_its_plane_without_holes():
    # Pixels twice the voxel size: the supersampling must still fill the plane.
    R = Rotation.from_euler("z", 0.0).as_matrix()
    T = _pose(R, [0.0, 0.03, 0.05], 2 * SP)
    mask = np.ones((20, 30), dtype=bool)
    comp = Compounder(spacing_m=SP, slice_thickness_m=SP)
    comp.add(mask, T)
    vol = comp.volume()
    ijk = np.argwhere(vol.values)
    world = vol.index_to_world(ijk)
    # Image rows run along world z, columns along x; the plane is y = 0.03.
    assert np.allclose(world[:, 1], 0.03, atol=SP / 2 + 1e-12)
    nx, ny, nz = vol.values.shape
    assert ny == 1 and nx in (60, 61) and nz in (40, 41)  # 30 x 20 pixels of 1 mm
    assert vol.values.all()


def test_sweep_allocates_only_near_the_masks():
    comp = Compounder(spacing_m=SP, slice_thickness_m=1e-3)
    n = 200
    masks = np.zeros((n, 256, 256), dtype=bool)
    masks[:, 120:123, 100:156] = True  # a short bone line at one depth
    Ts = np.stack([_pose(np.eye(3), [-0.064, -0.1 + 1e-3 * i, 0.2], 5e-4) for i in range(n)])
    comp.add(masks, Ts)
    vol = comp.volume()
    dense_bytes = 256 * 256 * n * 2  # what a dense grid around the sweep would need
    assert comp.nbytes < dense_bytes / 20
    # 1 mm frame spacing and 1 mm slice thickness: no gaps along the sweep.
    assert vol.values.any(axis=(0, 2)).all()


def test_empty_masks_give_empty_volume_and_points():
    comp = Compounder()
    comp.add(np.zeros((3, 16, 16), dtype=np.uint8), np.stack([np.eye(4)] * 3))
    vol = comp.volume()
    assert vol.is_empty and vol.values.size == 0
    pts = extract_surface_points(comp)
    assert pts.shape == (0, 3)
    assert extract_surface_points(Compounder()).shape == (0, 3)


def test_reset_and_frame_count():
    comp = Compounder()
    comp.add(np.ones((2, 4, 4), bool), np.stack([_pose(np.eye(3), [0, 0, 0.1], SP)] * 2))
    assert comp.n_frames == 2 and comp.n_blocks > 0
    comp.reset()
    assert comp.n_frames == 0 and comp.volume().is_empty


@pytest.mark.parametrize(
    ("masks", "T", "match"),
    [
        (np.ones((2, 4, 4), bool), np.stack([np.eye(4)] * 3), "N = 2"),
        (np.ones((1, 4, 4), np.float32), np.eye(4)[None], "dtype"),
        (np.ones((1, 1, 4, 4), bool), np.eye(4)[None], "shape"),
        (np.ones((1, 4, 4), bool), np.full((1, 4, 4), np.nan), "non-finite"),
        (np.ones((1, 4, 4), bool), np.zeros((1, 4, 4)), "homogeneous"),
    ],
)
def test_bad_input_raises(masks, T, match):
    with pytest.raises(ValueError, match=match):
        Compounder().add(masks, T)


def test_bad_settings_and_memory_bound():
    with pytest.raises(ValueError, match="spacing_m"):
        Compounder(spacing_m=0.0)
    with pytest.raises(ValueError, match="slice_thickness_m"):
        Compounder(slice_thickness_m=-1.0)
    comp = Compounder(max_bytes=4096 * 70)
    masks = np.ones((1, 256, 256), bool)
    with pytest.raises(MemoryError, match="max_bytes"):
        comp.add(masks, _pose(np.eye(3), [0, 0, 0.1], 5e-4)[None])
    # The refused frame left the grid as it was, still usable.
    assert comp.n_blocks == 0 and comp.n_frames == 0
    comp.add(masks[:, :8, :8], _pose(np.eye(3), [0, 0, 0.1], 5e-4)[None])
    assert comp.n_frames == 1 and not comp.volume().is_empty
