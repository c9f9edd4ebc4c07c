"""The display mesh of a completed point cloud (envs.render.cloud_mesh)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from envs.core.geometry import sample_complete
from envs.render.cloud_mesh import mesh_cloud
from envs.world.anatomy import sample_spine


def _noisy(mesh: trimesh.Trimesh, n: int, noise_m: float, seed: int = 0) -> np.ndarray:
    """``n`` evenly spread surface points of ``mesh`` plus Gaussian noise (m)."""
    pts = sample_complete(mesh, n, seed=seed)
    return pts + np.random.default_rng(seed).normal(0.0, noise_m, pts.shape)


def _dist_to(mesh: trimesh.Trimesh, points: np.ndarray) -> np.ndarray:
    """Distances (m) from ``points`` to the surface of ``mesh``."""
    return trimesh.proximity.closest_point(mesh, points)[1]


@pytest.fixture(scope="module")
def vertebrae() -> dict[str, trimesh.Trimesh]:
    """Two true lumbar meshes of one procedural spine (world metres, about 1.5 s)."""
    spine = sample_spine(0, spacing_m=1e-3)
    return {lv: spine.meshes[lv] for lv in ("L1", "L4")}


def test_sphere_volume_and_surface():
    radius = 0.02
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=radius)
    mesh = mesh_cloud(_noisy(sphere, 2048, 0.5e-3) + [0.1, -0.2, 0.3])
    assert mesh.is_watertight and len(mesh.split(only_watertight=False)) == 1
    true_volume = 4.0 / 3.0 * np.pi * radius ** 3
    assert mesh.volume > 0
    assert abs(mesh.volume / true_volume - 1.0) < 0.10
    off = np.abs(np.linalg.norm(mesh.vertices - [0.1, -0.2, 0.3], axis=1) - radius)
    assert off.max() < 1e-3, off.max()


def test_torus_keeps_its_hole():
    """A 10 mm thick ring around an 18 mm hole: the hole stays open (genus 1)."""
    torus = trimesh.creation.torus(major_radius=0.014, minor_radius=0.005)
    mesh = mesh_cloud(_noisy(torus, 2048, 0.5e-3, seed=1))
    assert mesh.is_watertight and mesh.euler_number == 0
    assert abs(mesh.volume / torus.volume - 1.0) < 0.10
    assert _dist_to(torus, mesh.vertices[::5]).max() < 1e-3
    assert _dist_to(mesh, torus.sample(2000, seed=1)).max() < 1e-3


@pytest.mark.parametrize("level", ["L1", "L4"])
def test_vertebra_close_to_truth(vertebrae, level):
    truth = vertebrae[level]
    mesh = mesh_cloud(_noisy(truth, 4096, 1e-3))
    assert mesh.is_watertight
    assert len(mesh.split(only_watertight=False)) <= 2
    d_mesh = _dist_to(truth, mesh.vertices[::5])
    assert np.median(d_mesh) < 1.0e-3, np.median(d_mesh)
    d_truth = _dist_to(mesh, truth.sample(3000, seed=2))
    assert np.mean(d_truth < 2e-3) > 0.93, np.mean(d_truth < 2e-3)
    assert abs(mesh.volume / truth.volume - 1.0) < 0.15


def test_deterministic(vertebrae):
    cloud = _noisy(vertebrae["L1"], 2048, 1e-3)
    a, b = mesh_cloud(cloud), mesh_cloud(cloud.copy())
    assert np.array_equal(a.faces, b.faces) and np.array_equal(a.vertices, b.vertices)


def _ball(n: int = 200) -> np.ndarray:
    return _noisy(trimesh.creation.icosphere(subdivisions=3, radius=0.02), n, 0.0)


@pytest.mark.parametrize("points, match", [
    (np.zeros((100, 2)), r"\(N, 3\).*\(100, 2\)"),
    (np.zeros((4, 100, 3)), r"\(N, 3\).*\(4, 100, 3\)"),
    (np.zeros(300), r"\(N, 3\).*\(300,\)"),
    (_ball(49), "at least 50 points, got 49"),
    (np.full((100, 3), "a"), "real numbers, got dtype <U1"),
    (np.ones((100, 3), dtype=bool), "real numbers, got dtype bool"),
])
def test_bad_points_raise(points, match):
    with pytest.raises(ValueError, match=match):
        mesh_cloud(points)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_points_raise(bad):
    pts = _ball()
    pts[17, 1] = bad
    with pytest.raises(ValueError, match=rf"finite: 1 rows.*row 17 = \[.*{bad}"):
        mesh_cloud(pts)


@pytest.mark.parametrize("kwargs, match", [
    (dict(voxel_m=0.0), "voxel_m .* got 0.0"),
    (dict(voxel_m=np.nan), "voxel_m .* got nan"),
    (dict(alpha_m=1e-3), "alpha_m .* got 0.001"),
    (dict(denoise_k=2), "denoise_k .* got 2"),
    (dict(denoise_k=3.5), "denoise_k .* got 3.5"),
    (dict(field_smooth_m=-1e-3), "field_smooth_m .* got -0.001"),
    (dict(smooth_iterations=-1), "smooth_iterations .* got -1"),
    (dict(min_part=2.0), "min_part .* got 2.0"),
    (dict(voxel_m=1e-5, alpha_m=1e-3), "exceeds 64000000 voxels"),
])
def test_bad_parameters_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        mesh_cloud(_ball(), **kwargs)
