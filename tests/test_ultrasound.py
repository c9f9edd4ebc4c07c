"""B-mode simulator: probe geometry, physics checks on synthetic label volumes, input checks."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from envs.core import labels as lab
from envs.world import ultrasound as us
from envs.world import us_gallery
from envs.world.acoustics import TISSUES
from envs.world.anatomy import Spine
from envs.world.phantom import Phantom
from envs.world.ultrasound import (
    CurvilinearProbe,
    line_points_world,
    probe_pose_looking_down,
    simulate_bmode,
)
from envs.world.us_gallery import gallery_views, side_by_side, skin_point

SPACING = 0.5e-3
SKIN_Z = 0.14  # world z of the skin (metres)


def layered_phantom(bone_depth_m: float | None = 0.045, bone_half_width_m: float = 0.02,
                    fat_m: float = 0.010, second_bone_depth_m: float | None = None,
                    tilt_deg: float = 0.0, width_m: float = 0.24,
                    length_m: float = 0.04) -> Phantom:
    """Skin (2 mm), fat, muscle below a flat skin at z = SKIN_Z; optionally a 10 mm
    bone plate whose top lies ``bone_depth_m`` under the skin (tilted about y)."""
    nx, ny, nz = (int(round(v / SPACING)) for v in (width_m, length_m, SKIN_Z + 0.01))
    origin = np.array([-(nx - 1) / 2 * SPACING, -(ny - 1) / 2 * SPACING, 0.0])
    x = origin[0] + SPACING * np.arange(nx)
    z = SPACING * np.arange(nz)
    X, Z = np.meshgrid(x, z, indexing="ij")
    depth = SKIN_Z - Z
    sl = np.full(X.shape, lab.AIR, np.uint8)
    sl[depth > 0] = lab.MUSCLE
    sl[(depth > 0) & (depth <= 0.002 + fat_m)] = lab.FAT
    sl[(depth > 0) & (depth <= 0.002)] = lab.SKIN
    for d in (bone_depth_m, second_bone_depth_m):
        if d is None:
            continue
        t = np.tan(np.radians(tilt_deg))
        top = d + t * X
        sl[(np.abs(X) < bone_half_width_m) & (depth >= top) & (depth < top + 0.01)] = lab.L3
    vol = np.repeat(sl[:, None, :], ny, axis=1)
    return Phantom(vol, SPACING, origin)


@pytest.fixture(scope="module")
def plate():
    return layered_phantom()


@pytest.fixture(scope="module")
def muscle():
    return layered_phantom(bone_depth_m=None, fat_m=0.0)


def down(x=0.0, y=0.0, yaw=0.0, lift=0.0):
    return probe_pose_looking_down([x, y, SKIN_Z + lift], yaw)


# --- geometry ---------------------------------------------------------------------------
def test_T_probe_image_matches_pixel_to_probe_and_polar_geometry():
    probe = CurvilinearProbe()
    T = probe.T_probe_image
    assert T.shape == (4, 4) and T.dtype == np.float64
    assert np.linalg.det(T[:3, :3]) > 0
    rows, cols = np.meshgrid(np.arange(0, 256, 7), np.arange(0, 256, 5), indexing="ij")
    hom = np.stack([cols, rows, np.zeros_like(rows), np.ones_like(rows)], -1).astype(float)
    np.testing.assert_allclose((hom @ T.T)[..., :3], probe.pixel_to_probe(rows, cols),
                               atol=1e-12)
    assert np.allclose(probe.pixel_to_probe(rows, cols)[..., 1], 0.0)
    line, sample = probe.probe_to_polar(probe.pixel_to_probe(rows, cols))
    np.testing.assert_allclose(probe.polar_to_probe(line, sample),
                               probe.pixel_to_probe(rows, cols), atol=1e-12)
    # Default geometry: 70 degree fan, 13 cm deep, just fits 256 columns.
    assert probe.pixel_size_m == pytest.approx(2 * 0.17 * np.sin(np.radians(35)) / 255)
    # Row 0 is at the depth of the outermost elements; the arc top is ~9 rows lower.
    assert probe.fan_mask[12, 128] and not probe.fan_mask[0, 128] and not probe.fan_mask[-1, 128]


def test_pixel_world_position_matches_ray_marched_point():
    """T_world_image of a pixel vs the simulator's own sample points along the line."""
    probe = CurvilinearProbe()
    c, s = np.cos(0.3), np.sin(0.3)
    T = probe_pose_looking_down([0.01, -0.02, 0.15], 0.7)
    T[:3, :3] = T[:3, :3] @ np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])  # tilt
    pts = line_points_world(T, probe)[0]  # (L, S, 3)
    rng = np.random.default_rng(0)
    fan = np.argwhere(probe.fan_mask)
    rc = fan[rng.choice(len(fan), 200, replace=False)]
    T_world_image = T @ probe.T_probe_image
    hom = np.stack([rc[:, 1], rc[:, 0], 0 * rc[:, 0], 1 + 0 * rc[:, 0]], 1).astype(float)
    world = (hom @ T_world_image.T)[:, :3]
    line, sample = probe.probe_to_polar(probe.pixel_to_probe(rc[:, 0], rc[:, 1]))
    l0 = np.clip(np.floor(line).astype(int), 0, probe.n_lines - 2)
    s0 = np.clip(np.floor(sample).astype(int), 0, probe.n_samples - 2)
    fl, fs = (line - l0)[:, None], (sample - s0)[:, None]
    marched = ((1 - fl) * (1 - fs) * pts[l0, s0] + fl * (1 - fs) * pts[l0 + 1, s0]
               + (1 - fl) * fs * pts[l0, s0 + 1] + fl * fs * pts[l0 + 1, s0 + 1])
    err = np.linalg.norm(world - marched, axis=1)
    assert err.max() < 0.5 * probe.pixel_size_m


def test_probe_pose_looking_down():
    T = probe_pose_looking_down([0.0, 0.01, 0.12])
    np.testing.assert_allclose(T[:3, :3], [[1, 0, 0], [0, -1, 0], [0, 0, -1]], atol=1e-12)
    assert T[2, 3] == 0.12
    T = probe_pose_looking_down([0.0, 0.0, 0.12], np.pi / 2)
    np.testing.assert_allclose(T[:3, 0], [0, 1, 0], atol=1e-12)  # array along y: sagittal
    np.testing.assert_allclose(T[:3, 2], [0, 0, -1], atol=1e-12)


def test_brightest_echo_at_true_bone_depth(plate):
    probe = CurvilinearProbe()
    res = simulate_bmode(plate, down(), probe, return_envelope=True)
    centre = probe.n_lines // 2
    env = res.envelope_lines[0, centre]
    true_depth = 0.045  # flat plate, central line is vertical (within half a line)
    peak = probe.sample_depths_m[np.argmax(env)]
    assert abs(peak - true_depth) < 1e-3
    assert abs(res.bone_depth_m[0, centre] - true_depth) < 1e-3
    # Same in the image: brightest pixel in the centre column, mapped to world.
    col = 128
    row = int(np.argmax(res.images[0, :, col]))
    world = res.T_world_image[0] @ np.array([col, row, 0.0, 1.0])
    assert abs(world[2] - (SKIN_Z - true_depth)) < 1e-3


def test_bone_mask_is_first_hit_thin_band(plate):
    probe = CurvilinearProbe()
    ph = layered_phantom(second_bone_depth_m=0.08)  # a second plate in the shadow
    res = simulate_bmode(ph, down(), probe)
    mask = res.bone_masks[0]
    rows, cols = np.nonzero(mask)
    assert mask.any()
    world = (res.T_world_image[0] @ np.stack([cols, rows, 0 * rows, 1 + 0 * rows]))[:3]
    depth = SKIN_Z - world[2]
    assert depth.min() > 0.045 - 1e-3 and depth.max() < 0.045 + 2.5e-3  # 1.5 mm band
    assert np.all(np.abs(world[0]) < 0.02 + 1.5e-3)  # only over the plate
    thick = mask.sum(0)[mask.any(0)]
    assert 1 <= np.median(thick) <= 3  # pixels of 0.76 mm


def test_mask_pixels_land_on_the_bone_surface_for_a_tilted_probe(plate):
    """Mask pixels through T_world_image of a yawed, tilted probe lie on the plate top."""
    c, s = np.cos(0.15), np.sin(0.15)
    T = down(0.003, 0.002, 0.5)
    T[:3, :3] = T[:3, :3] @ np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    res = simulate_bmode(plate, T)
    rows, cols = np.nonzero(res.bone_masks[0])
    assert res.in_contact[0] and len(rows) > 50
    world = (res.T_world_image[0] @ np.stack([cols, rows, 0 * rows, 1 + 0 * rows]))[:3]
    depth = SKIN_Z - world[2]
    assert depth.min() > 0.045 - 1e-3 and depth.max() < 0.045 + 2.5e-3


def test_tissue_table_override_changes_the_image(plate):
    quiet = {**TISSUES, lab.MUSCLE: replace(TISSUES[lab.MUSCLE], backscatter=0.0)}
    base = simulate_bmode(plate, down(), clutter_db=None).images[0]
    dark = simulate_bmode(plate, down(), tissues=quiet, clutter_db=None).images[0]
    probe = CurvilinearProbe()
    muscle_px = probe.fan_mask.copy()
    muscle_px[:60] = False  # below skin and fat, above the plate
    muscle_px[100:] = False
    assert dark[muscle_px].mean() < 0.2 * base[muscle_px].mean()


# --- physics ----------------------------------------------------------------------------
def test_bone_casts_a_shadow(plate):
    probe = CurvilinearProbe()
    img = simulate_bmode(plate, down(), probe).images[0].astype(float)
    pts = probe.pixel_to_probe(*np.meshgrid(np.arange(256), np.arange(256), indexing="ij"))
    x, depth = pts[..., 0], pts[..., 2]
    fan = probe.fan_mask
    under = fan & (np.abs(x) < 0.01) & (depth > 0.050) & (depth < 0.09)
    above = fan & (np.abs(x) < 0.01) & (depth > 0.016) & (depth < 0.040)
    assert under.sum() > 500 and above.sum() > 500
    assert img[under].mean() < 0.25 * img[above].mean()


def test_muscle_envelope_is_rayleigh(muscle):
    probe = CurvilinearProbe()
    env = simulate_bmode(muscle, down(), probe, return_envelope=True).envelope_lines[0]
    d = probe.sample_depths_m
    roi = env[34:94][:, (d > 0.03) & (d < 0.045)]
    snr = roi.mean() / roi.std()
    assert abs(snr - 1.91) < 0.25, snr


def _speckle_corr(ph, poses):
    res = simulate_bmode(ph, poses, return_envelope=True)
    roi = res.envelope_lines[:, 40:88, 60:200]
    # Speckle only: divide out the deterministic depth profile (attenuation, TGC, beam).
    roi = (roi / roi.mean(axis=(0, 1), keepdims=True)).reshape(len(poses), -1)
    return [float(np.corrcoef(roi[0], roi[k])[0, 1]) for k in range(1, len(poses))]


@pytest.mark.parametrize("yaw", [0.0, np.pi / 2])
def test_speckle_decorrelates_with_elevation_distance(muscle, yaw):
    e = np.array([-np.sin(yaw), np.cos(yaw)])  # the probe's elevation axis is -y_world at yaw 0
    poses = [down(0.0, 0.0, yaw)] + [down(*(d * e), yaw) for d in (1e-3, 10e-3)]
    if yaw:
        big = layered_phantom(bone_depth_m=None, fat_m=0.0, width_m=0.04, length_m=0.24)
        near, far = _speckle_corr(big, np.stack(poses))
    else:
        near, far = _speckle_corr(muscle, np.stack(poses))
    assert near > 0.5 and far < 0.2, (near, far)


def test_fat_muscle_interface_much_dimmer_than_bone(plate):
    probe = CurvilinearProbe()
    env = simulate_bmode(plate, down(), probe, return_envelope=True).envelope_lines[0]
    d = probe.sample_depths_m
    centre = env[probe.n_lines // 2 - 5: probe.n_lines // 2 + 5]
    fascia = centre[:, (d > 0.010) & (d < 0.014)].max(1).mean()  # fat-muscle at 12 mm
    bone = centre[:, (d > 0.043) & (d < 0.047)].max(1).mean()
    assert fascia < 0.3 * bone


def test_oblique_bone_is_dimmer_than_normal_incidence():
    probe = CurvilinearProbe()
    flat = simulate_bmode(layered_phantom(), down(), probe, return_envelope=True)
    tilt = simulate_bmode(layered_phantom(tilt_deg=45.0), down(), probe, return_envelope=True)
    c = probe.n_lines // 2
    peak = lambda r: r.envelope_lines[0, c - 3:c + 4].max(1).mean()
    assert peak(tilt) < 0.7 * peak(flat)


# --- contact, batching, determinism -------------------------------------------------------
def test_off_skin_frames_are_dark_and_flagged(plate):
    res = simulate_bmode(plate, np.stack([down(), down(lift=0.01)]))
    assert res.in_contact.tolist() == [True, False]
    assert res.images[1].max() == 0 and not res.bone_masks[1].any()
    assert res.images[0].mean() > 10


def test_batch_matches_single_frames_and_is_deterministic(plate):
    poses = np.stack([down(0.0), down(0.004, 0.002, 0.2), down(-0.01, -0.003, -0.1)])
    batch = simulate_bmode(plate, poses, seed=3, chunk_frames=2)
    for k in range(3):
        one = simulate_bmode(plate, poses[k], seed=3)
        np.testing.assert_array_equal(batch.images[k], one.images[0])
        np.testing.assert_array_equal(batch.bone_masks[k], one.bone_masks[0])
    other = simulate_bmode(plate, poses[0], seed=4)
    assert not np.array_equal(other.images[0], batch.images[0])
    probe = CurvilinearProbe()
    assert batch.images.shape == (3, 256, 256) and batch.images.dtype == np.uint8
    assert batch.bone_masks.dtype == bool and batch.in_contact.shape == (3,)
    assert np.all(batch.images[:, ~probe.fan_mask] == 0)
    np.testing.assert_allclose(batch.T_world_image, poses @ probe.T_probe_image)
    assert simulate_bmode(plate, np.zeros((0, 4, 4))).images.shape == (0, 256, 256)


def test_masks_without_pixels_are_the_same_masks(plate):
    """pixels=False (oracle perception's path) skips the image but not the geometry."""
    poses = np.stack([down(0.0), down(0.004, 0.002, 0.2), down(lift=0.01)])
    full = simulate_bmode(plate, poses, seed=3)
    fast = simulate_bmode(plate, poses, seed=3, pixels=False)
    np.testing.assert_array_equal(fast.bone_masks, full.bone_masks)
    np.testing.assert_array_equal(fast.in_contact, full.in_contact)
    np.testing.assert_array_equal(fast.bone_depth_m, full.bone_depth_m)
    assert fast.bone_masks[0].any() and fast.images.shape == full.images.shape
    assert fast.images.max() == 0
    with pytest.raises(ValueError, match="pixels"):
        simulate_bmode(plate, poses, pixels=False, return_envelope=True)


# --- bad input --------------------------------------------------------------------------
@pytest.mark.parametrize("kwargs, name", [({"depth_m": 0.0}, "depth_m"),
                                          ({"depth_m": -0.1}, "depth_m"),
                                          ({"fov_deg": 180.0}, "fov_deg"),
                                          ({"fov_deg": 0.0}, "fov_deg"),
                                          ({"radius_m": float("nan")}, "radius_m"),
                                          ({"n_lines": 1}, "n_lines"),
                                          ({"image_shape": (256,)}, "image_shape")])
def test_invalid_probe_parameters(kwargs, name):
    with pytest.raises(ValueError, match=name):
        CurvilinearProbe(**kwargs)


def test_invalid_poses(plate):
    T = down()
    T[0, 3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        simulate_bmode(plate, T)
    with pytest.raises(ValueError, match="shape"):
        simulate_bmode(plate, np.eye(3))
    with pytest.raises(ValueError, match="rotation"):
        simulate_bmode(plate, np.diag([2.0, 1.0, 1.0, 1.0]))
    with pytest.raises(ValueError, match="phantom"):
        simulate_bmode(np.zeros((4, 4, 4)), down())


# --- gallery helpers ----------------------------------------------------------------------
def test_gallery_views_on_synthetic_landmarks(plate):
    np.testing.assert_allclose(skin_point(plate, 0.0, 0.0)[2], SKIN_Z, atol=SPACING)
    marks = {}
    for k, y in (("L3", 0.005), ("L4", -0.005)):
        marks.update({f"{k}/spinous_tip": np.array([0.0, y, SKIN_Z - 0.02]),
                      f"{k}/lamina_center": np.array([0.0, y, SKIN_Z - 0.045]),
                      f"{k}/facet_right": np.array([0.015, y, SKIN_Z - 0.045]),
                      f"{k}/facet_left": np.array([-0.015, y, SKIN_Z - 0.045])})
    ph = Phantom(plate.labels, plate.spacing_m, plate.origin_m,
                 spine=Spine(meshes={}, landmarks=marks))
    views = gallery_views(ph, "L3")
    assert set(views) == {"transverse_spinous", "transverse_interspace", "paramedian_sagittal"}
    for name, T in views.items():
        assert abs(T[2, 3] - SKIN_Z) < SPACING
        if name == "paramedian_sagittal":  # tilted towards the midline (x = 0)
            assert np.isclose(T[2, 2], -np.cos(us_gallery.PSO_TILT_RAD))
            assert T[0, 3] > 0 and T[0, 2] < 0
        else:
            assert T[2, 2] == -1.0
    res = simulate_bmode(ph, np.stack(list(views.values())))
    assert res.in_contact.all()
    rgb = side_by_side(res.images[0], res.bone_masks[0])
    assert rgb.shape == (256, 516, 3) and rgb.dtype == np.uint8
    with pytest.raises(ValueError, match="outside"):
        skin_point(plate, 1.0, 0.0)


# --- the masks' line work against a plain line-by-line reference ------------------------
def _random_line_labels(rng, B, L, S, gap):
    """(B, L, S) uint8 piecewise-constant lines: an air gap of up to the face's
    allowance ``gap`` (L,) plus one sample, then runs of tissue, bone and (rarely) air."""
    choices = np.array([lab.SKIN, lab.FAT, lab.MUSCLE, lab.L3, lab.L4, lab.AIR])
    out = np.empty((B, L, S), np.uint8)
    for b in range(B):
        for ln in range(L):
            line = np.full(S, lab.AIR, np.uint8)
            s = int(rng.integers(0, gap[ln] + 2))
            while s < S:
                n = int(rng.integers(1, 30))
                line[s:s + n] = rng.choice(choices, p=[0.2, 0.2, 0.25, 0.15, 0.1, 0.1])
                s += n
            out[b, ln] = line
    out[0, 0] = lab.L3  # a line that starts in bone
    out[0, 1] = lab.AIR  # one that never leaves the air
    return out


def test_line_hits_and_masks_match_a_line_by_line_reference():
    probe = us._resolve_probe(CurvilinearProbe(), "patient")
    tab = us._tables(probe, None, torch.device("cpu"))
    L, S, nthick, min_coupled = probe.n_lines, probe.n_samples, 2, 0.5
    gap = tab.max_gap_np
    labels = _random_line_labels(np.random.default_rng(0), 4, L, S, gap)
    labels[3, :, :40] = lab.AIR  # a frame out of contact
    coupled, fb, fa = us._line_hits(tab, labels)
    in_contact = us._in_contact(torch.from_numpy(coupled).view(4, L), min_coupled).numpy()
    visible = np.random.default_rng(1).random(4 * L) < 0.8  # the echo-visibility gate
    masks, depth = us._bone_masks(tab, probe, (coupled, fb, fa), in_contact, nthick, visible)

    ref_mask = np.zeros((4, L * S + 1), bool)
    ref_depth = np.full((4, L), np.nan, np.float32)
    ref_contact = np.zeros(4, bool)
    for b in range(4):
        n_coupled = 0
        for ln in range(L):
            lv = labels[b, ln].tolist()
            first = next((s for s in range(S) if lv[s] != lab.AIR), S)
            bone = next((s for s in range(S) if tab.is_bone_np[lv[s]]), S)
            air = next((s for s in range(first + 1, S) if lv[s] == lab.AIR), S)
            ok = first < S and first <= gap[ln]
            assert (coupled[b * L + ln], fb[b * L + ln], fa[b * L + ln]) == (ok, bone, air)
            n_coupled += ok
            if bone < S and ok and bone < air:
                ref_depth[b, ln] = tab.depths_np[bone]
                if not visible[b * L + ln]:
                    continue
                for s in range(bone, bone + nthick):
                    ref_mask[b, ln * S + min(s, S - 1)] = True
        ref_contact[b] = np.float32(n_coupled / L) >= min_coupled
        ref_mask[b] &= ref_contact[b]
    np.testing.assert_array_equal(in_contact, ref_contact)
    assert ref_contact[:3].all() and not ref_contact[3]
    np.testing.assert_array_equal(depth, ref_depth)
    np.testing.assert_array_equal(masks.reshape(4, -1), ref_mask[:, tab.nearest_np])
    assert masks[:3].any()
    # The interface list of the pixel stages agrees on the coupling and the contact.
    t = torch.from_numpy(labels)
    ifc = us._find_interfaces(us._Lines(None, None, None, None, None, t, t.int(), None),
                              tab, min_coupled)
    np.testing.assert_array_equal(ifc.coupled.numpy(), coupled)
    np.testing.assert_array_equal(ifc.in_contact.numpy(), in_contact)
