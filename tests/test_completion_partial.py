"""Ray-cast partials: first hits over all meshes, shadowing, incidence filter, sampling."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from completion import partial as P
from completion.refine import meshes_from_labels, patient_geometry
from completion.synthetic import toy_spine
from completion.train.chain import chain_partials, sweep_poses
from envs.core.geometry import sample_complete
from envs.core.labels import L3, MUSCLE
from envs.world.level_truth import LevelOracle
from envs.world.phantom import Phantom


def _slab(z_top: float, size=0.04, thick=0.004, x=0.0) -> trimesh.Trimesh:
    m = trimesh.creation.box(extents=(size, size, thick))
    m.apply_translation((x, 0.0, z_top - thick / 2))
    return m


def _down_rays(n=400, z=0.2, half=0.015):
    g = np.linspace(-half, half, int(np.sqrt(n)))
    xx, yy = np.meshgrid(g, g)
    o = np.column_stack([xx.ravel(), yy.ravel(), np.full(xx.size, z)])
    return o, np.tile([0.0, 0.0, -1.0], (len(o), 1))


def test_first_hits_shadow_deeper_mesh():
    meshes = {"L1": _slab(0.15), "L2": _slab(0.10)}
    o, d = _down_rays()
    hits = P.first_hits(meshes, o, d)
    assert len(hits.of_level("L1")) == len(o)
    assert len(hits.of_level("L2")) == 0  # fully shadowed by L1
    assert np.allclose(hits.of_level("L1")[:, 2], 0.15)
    # With L1 moved aside, L2 is seen.
    hits2 = P.first_hits({"L1": _slab(0.15, x=0.2), "L2": _slab(0.10)}, o, d)
    assert len(hits2.of_level("L2")) == len(o)


def test_incidence_filter_drops_oblique_surfaces():
    slab = _slab(0.1, size=0.2)
    slab.apply_transform(trimesh.transformations.rotation_matrix(np.deg2rad(60), [0, 1, 0],
                                                                 point=(0, 0, 0.1)))
    o, d = _down_rays()
    assert len(P.first_hits({"L1": slab}, o, d, np.deg2rad(70)).points_m) == len(o)
    # A 60-degree surface returns no echo under a 45-degree limit, and shadows anyway.
    below = {"L1": slab, "L2": _slab(0.0, size=0.2)}
    hits = P.first_hits(below, o, d, np.deg2rad(45))
    assert len(hits.points_m) == 0


def test_max_range_drops_deep_hits():
    o, d = _down_rays()
    hits = P.first_hits({"L1": _slab(0.05)}, o, d, max_range_m=0.1)
    assert len(hits.points_m) == 0


def test_sweep_rays_geometry():
    meshes = {"L1": _slab(0.1)}
    probe = P.FanProbe(n_lines=16, elevation_m=0.0)
    o, d = P.sweep_rays(meshes, P.RaySweep(step_m=0.01, skin_gap_m=0.02), probe,
                        rng=np.random.default_rng(0))
    assert np.allclose(np.linalg.norm(d, axis=1), 1)
    assert np.all(d[:, 2] < 0)  # every beam points into the patient
    angles = np.arctan2(d[:, 0], -d[:, 2])
    assert angles.max() == pytest.approx(probe.fov_rad / 2)
    # The transducer arc: origins lie radius_m from the virtual apex above the face.
    face_z = 0.1 + 0.02
    apex = np.column_stack([np.zeros(len(o)), o[:, 1], np.full(len(o), face_z + 0.04)])
    assert np.allclose(np.linalg.norm(o - apex, axis=1), probe.radius_m)


def test_toy_spine_partial_sees_arch_not_body():
    spine = toy_spine(0)
    rng = np.random.default_rng(0)
    parts = P.raycast_partials(spine.meshes, ["L3"], rng, sweep=P.RaySweep(), noise_m=0.0,
                               context_margin_m=0.0)
    p = parts["L3"]
    assert len(p) > 200
    body_z = spine.landmarks["L3/body_center"][2]
    lamina_z = spine.landmarks["L3/lamina_center"][2]
    # Almost everything seen lies on the posterior half; the body is mostly shadowed.
    assert np.mean(p[:, 2] > 0.5 * (body_z + lamina_z)) > 0.8
    # Each point lies on a bone surface.
    d = np.min([np.abs(trimesh.proximity.signed_distance(m, p[:200])) for m in
                spine.meshes.values()], axis=0)
    assert d.max() < 1e-5


def test_context_crop_holds_neighbour_points():
    spine = toy_spine(1)
    rng = np.random.default_rng(1)
    o, d = P.sweep_rays(spine.meshes, P.RaySweep(), rng=rng)
    hits = P.first_hits(spine.meshes, o, d)
    crop = P.crop_with_context(hits, "L3", margin_m=0.005)
    own = hits.of_level("L3")
    assert len(crop) > len(own)


def test_sample_complete_even_and_on_surface():
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=0.02)
    pts = sample_complete(mesh, 500, seed=0)
    assert pts.shape == (500, 3)
    assert np.allclose(np.linalg.norm(pts, axis=1), 0.02, atol=5e-4)
    nn = cKDTree(pts).query(pts, k=2)[0][:, 1]
    assert nn.min() > 0.2 * nn.mean()  # blue-noise: no clumps


def test_resample_and_noise():
    rng = np.random.default_rng(0)
    pts = rng.random((50, 3))
    with pytest.warns(UserWarning, match="fewer"):
        out = P.resample(pts, 80, rng, warn=True)
    assert out.shape == (80, 3)
    assert P.resample(pts, 20).shape == (20, 3)
    with pytest.raises(ValueError, match="empty"):
        P.resample(np.zeros((0, 3)), 10)
    noisy = P.add_noise(np.zeros((2000, 3)), 0.001, rng)
    assert noisy.std() == pytest.approx(0.001, rel=0.1)
    dropped = P.add_noise(rng.random((2000, 3)) * 0.05, 0.0, rng, dropout_frac=0.2)
    assert 0 < len(dropped) <= 1600


def test_bad_inputs():
    with pytest.raises(ValueError):
        P.FanProbe(radius_m=-1)
    with pytest.raises(ValueError):
        P.RaySweep(step_m=0)
    with pytest.raises(ValueError):
        P.first_hits({}, np.zeros((1, 3)), np.zeros((1, 3)))
    with pytest.raises(ValueError, match="L9"):
        P.raycast_partials({"L1": _slab(0.1)}, ["L9"], np.random.default_rng(0))



@pytest.mark.slow
def test_chain_partials_lie_on_the_seen_bone(toy_phantom):
    phantom, spine = toy_phantom, toy_phantom.spine
    sweep = P.RaySweep(step_m=0.004, y_range_m=(0.02, -0.02))
    poses = sweep_poses(phantom, sweep)
    assert poses.shape == (10, 4, 4)
    assert np.allclose(poses[:, :3, 2], [0, 0, -1])  # beams point down into the back
    parts = chain_partials(phantom, sweep, n_points=1024)
    assert "L3" in parts and len(parts["L3"]) > 100
    labels = LevelOracle(spine.meshes).predict(parts["L3"])
    assert np.mean(labels == 3) > 0.6  # mostly L3, the rest neighbour context
    # The chain sees the back of the arch, as the ray caster does.
    lamina_z = spine.landmarks["L3/lamina_center"][2]
    assert np.median(parts["L3"][:, 2]) > lamina_z - 0.01


def test_meshes_from_label_volume():
    n, h = 40, 1e-3
    ijk = np.indices((n, n, n)).transpose(1, 2, 3, 0)
    labels = np.full((n, n, n), MUSCLE, np.uint8)
    labels[np.linalg.norm(ijk - 20, axis=-1) < 10] = L3
    ph = Phantom(labels, h, origin_m=(-0.02, -0.02, 0.08))
    meshes = meshes_from_labels(ph)
    assert set(meshes) == {"L3"} and meshes["L3"].is_watertight
    r = np.linalg.norm(meshes["L3"].vertices - [0.0, 0.0, 0.1], axis=1)
    assert abs(r.mean() - 0.0095) < 0.001  # radius ~10 voxels
    got, landmarks, back = patient_geometry(ph)
    assert "L3" in got and landmarks == {} and back is None
    with pytest.raises(ValueError, match="lumbar"):
        patient_geometry(Phantom(np.full((4, 4, 4), MUSCLE, np.uint8), h, origin_m=(0, 0, 0)))
