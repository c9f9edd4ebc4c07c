"""Overlay: plane cuts of meshes and clouds in image pixels, drawing, echo distances."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from envs.render.overlay import (
    LEVEL_COLORS,
    Overlay,
    PlaneSlicer,
    cloud_section,
    contour_points,
    densify,
    echo_distances_m,
    echo_pixels,
    to_image,
)
from envs.world.ultrasound import CurvilinearProbe, probe_pose_looking_down

PROBE = CurvilinearProbe()


def sphere(centre, radius_m=0.01) -> trimesh.Trimesh:
    m = trimesh.creation.icosphere(subdivisions=4, radius=radius_m)
    m.apply_translation(centre)
    return m


def image_pose(point=(0.0, 0.0, 0.15), yaw=0.0) -> np.ndarray:
    return probe_pose_looking_down(np.asarray(point), yaw) @ PROBE.T_probe_image


def test_to_image_round_trip():
    T = image_pose((0.01, -0.02, 0.15), yaw=0.4)
    cols, rows = np.array([3.0, 100.5, 200.0]), np.array([10.0, 50.0, 250.0])
    world = (T @ np.stack([cols, rows, np.zeros(3), np.ones(3)]))[:3].T
    c = to_image(T, world)
    assert np.allclose(c[:, 0], cols) and np.allclose(c[:, 1], rows)
    assert np.allclose(c[:, 2], 0.0, atol=1e-12)


def test_sphere_cut_is_a_circle_of_the_right_radius():
    T = image_pose()
    # A sphere 5 cm deep on the centre line, 3 mm off the plane along its normal.
    centre_px = np.array([127.5, 80.0])
    centre = (T @ np.array([*centre_px, 0.0, 1.0]))[:3]
    normal = np.cross(T[:3, 0], T[:3, 1])
    normal /= np.linalg.norm(normal)
    r, off = 0.01, 0.003
    seg = PlaneSlicer(sphere(centre + off * normal, r)).cut(T)
    assert seg.shape[1:] == (2, 2) and len(seg) > 50
    rad_px = np.linalg.norm(densify(seg) - centre_px, axis=1)
    expected = np.sqrt(r**2 - off**2) / PROBE.pixel_size_m
    # icosphere chords sit slightly inside the true sphere
    assert np.all(np.abs(rad_px - expected) < 0.02 * expected)


def test_slicer_matches_trimesh_section():
    mesh = trimesh.creation.torus(0.02, 0.006)
    mesh.apply_translation([0.0, 0.0, 0.10])
    T = image_pose((0.002, 0.004, 0.15), yaw=0.3)
    origin = T[:3, 3]
    normal = np.cross(T[:3, 0], T[:3, 1])
    normal /= np.linalg.norm(normal)
    ours = PlaneSlicer(mesh, cell_m=0.005).cut_world(origin, normal)
    ref = trimesh.intersections.mesh_plane(mesh, normal, origin)
    assert len(ours) == len(ref)
    a = np.sort(np.round(ours.reshape(-1, 3), 9), axis=0)
    b = np.sort(np.round(ref.reshape(-1, 3), 9), axis=0)
    assert np.allclose(a, b, atol=1e-8)


def test_plane_missing_the_mesh_gives_no_segments():
    seg = PlaneSlicer(sphere([0.0, 0.05, 0.1])).cut(image_pose())
    assert seg.shape == (0, 2, 2)


def test_cloud_section_keeps_points_near_the_plane():
    T = image_pose()
    normal = np.cross(T[:3, 0], T[:3, 1])
    normal /= np.linalg.norm(normal)
    base = (T @ np.array([100.0, 60.0, 0.0, 1.0]))[:3]
    pts = np.stack([base, base + 0.0005 * normal, base + 0.003 * normal])
    sec = cloud_section(pts, T, tolerance_m=1e-3)
    assert len(sec) == 2 and np.allclose(sec, [100.0, 60.0], atol=1e-6)
    with pytest.raises(ValueError, match="tolerance_m"):
        cloud_section(pts, T, tolerance_m=0.0)


def test_overlay_draws_level_colours_inside_the_fan():
    T = image_pose()
    centre = (T @ np.array([127.5, 120.0, 0.0, 1.0]))[:3]
    ov = Overlay({"L3": sphere(centre, 0.012),
                  "L4": np.asarray(sphere(centre, 0.02).vertices)},
                 fan_mask=PROBE.fan_mask)
    img = np.full(PROBE.image_shape, 30, np.uint8)
    fo = ov.draw(img, T)
    assert set(fo.contours) == {"L3", "L4"}
    l3 = np.all(fo.rgb == LEVEL_COLORS["L3"], axis=2)
    l4 = np.all(fo.rgb == LEVEL_COLORS["L4"], axis=2)
    assert l3.sum() > 100 and l4.sum() > 10
    assert not (fo.rgb[~PROBE.fan_mask] != 30).any()  # nothing outside the fan
    assert fo.rgb.dtype == np.uint8 and fo.rgb.shape == (*PROBE.image_shape, 3)


def test_overlay_bad_input():
    with pytest.raises(ValueError, match="shapes"):
        Overlay({})
    with pytest.raises(ValueError, match="L3"):
        Overlay({"L3": np.zeros((5, 2))})
    ov = Overlay({"L3": sphere([0, 0, 0.1])})
    bad = image_pose()
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="T_world_image"):
        ov.draw(np.zeros((256, 256), np.uint8), bad)
    with pytest.raises(ValueError, match="image"):
        ov.draw(np.zeros((4, 256, 256)), image_pose())
    with pytest.raises(ValueError, match="faces"):
        PlaneSlicer(trimesh.Trimesh())


def test_echo_pixels_and_distances():
    depth = np.full(PROBE.n_lines, np.nan)
    mid = PROBE.n_lines // 2
    depth[mid] = 0.05
    px = echo_pixels(depth, PROBE)
    assert px.shape == (1, 2)
    # On the centre line at 5 cm below the face: back through T_probe_image.
    p = PROBE.T_probe_image @ np.array([px[0, 0], px[0, 1], 0.0, 1.0])
    line_angle = PROBE.line_angles_rad[mid]
    r = PROBE.radius_m + 0.05
    assert np.allclose(p[[0, 2]], [r * np.sin(line_angle), r * np.cos(line_angle)
                                   - PROBE.radius_m], atol=1e-9)
    seg = np.array([[[px[0, 0] - 10, px[0, 1] + 4], [px[0, 0] + 10, px[0, 1] + 4]]])
    d = echo_distances_m({"L3": seg}, depth, PROBE)
    assert np.allclose(d, 4 * PROBE.pixel_size_m, atol=0.3 * PROBE.pixel_size_m)
    assert np.isinf(echo_distances_m({}, depth, PROBE)).all()
    assert len(echo_distances_m({"L3": seg}, np.full(PROBE.n_lines, np.nan), PROBE)) == 0
    assert len(contour_points({"L3": seg})) > 70
    with pytest.raises(ValueError, match="bone_depth_m"):
        echo_pixels(np.zeros(3), PROBE)

