"""Navigation: target names, atlas landmarks, the contact point and the force-controlled move."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from agents.demo import navigation_table
from agents.navigation import (
    DEFAULT_TARGETS,
    centre_line_offset,
    contact_for_target,
    navigate,
    similarity_icp,
    target_point,
    transfer_landmarks,
)
from envs.world.heightmap import HeightMap, grid_surface_mesh

LANDMARKS = {
    "L3/lamina_center": np.array([0.0, 0.0, 0.14]),
    "L4/lamina_center": np.array([0.002, -0.036, 0.142]),
    "L4/facet_right": np.array([0.02, -0.048, 0.135]),
    "S/crest": np.array([0.0, -0.12, 0.15]),
}


def back(x, y):
    """A smooth, tilted back: 0.18 m high, rising 10 % to the right (+x) and curving along y."""
    return 0.18 + 0.1 * x + 0.15 * y**2


@pytest.fixture(scope="module")
def sim(robot_over):
    """A robot over the tilted ``back``."""
    return robot_over(back)


def test_target_names():
    assert np.allclose(target_point("L3-L4 interlaminar", LANDMARKS),
                       [0.001, -0.018, 0.141])
    assert np.allclose(target_point("l4 FACET_RIGHT", LANDMARKS), LANDMARKS["L4/facet_right"])
    assert np.allclose(target_point("L4/facet_right", LANDMARKS), LANDMARKS["L4/facet_right"])
    assert np.allclose(target_point("L4-S interlaminar", LANDMARKS),
                       0.5 * (LANDMARKS["L4/lamina_center"] + LANDMARKS["S/crest"]))
    assert np.allclose(target_point([0.01, 0.02, 0.1], LANDMARKS), [0.01, 0.02, 0.1])
    assert len(DEFAULT_TARGETS) == 10
    for bad, msg in (("L4 facet_middle", "no landmark"), ("L1-L2 interlaminar", "missing"),
                     ("the spine", "neither"), ([0.0, np.nan, 0.1], "finite")):
        with pytest.raises(ValueError, match=msg):
            target_point(bad, LANDMARKS)


def _similarity(scale, angle, t):
    c, s = np.cos(angle), np.sin(angle)
    T = np.eye(4)
    T[:3, :3] = scale * np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    T[:3, 3] = t
    return T


def test_similarity_icp_recovers_a_known_transform():
    mesh = trimesh.creation.box([0.04, 0.02, 0.012])
    src = trimesh.sample.sample_surface(mesh, 3000, seed=0)[0]
    T = _similarity(1.08, 0.08, [0.004, -0.003, 0.002])
    dst = src @ T[:3, :3].T + T[:3, 3]
    est = similarity_icp(src, dst, trim=1.0)
    assert np.abs(est - T).max() < 5e-4


def test_transfer_landmarks_follows_the_shape():
    mesh = trimesh.creation.box([0.04, 0.02, 0.012])
    atlas_pts = {"L3": trimesh.sample.sample_surface(mesh, 3000, seed=1)[0]}
    atlas_lm = {"L3/spinous_tip": np.array([0.0, 0.01, 0.006]), "L4/facet_left": np.zeros(3)}
    T = _similarity(0.95, -0.05, [0.002, 0.001, -0.001])
    shape = {"L3": atlas_pts["L3"] @ T[:3, :3].T + T[:3, 3]}
    lm = transfer_landmarks(shape, [(atlas_pts, atlas_lm)])
    assert set(lm) == {"L3/spinous_tip"}  # L4 is not in the shapes
    want = T[:3, :3] @ atlas_lm["L3/spinous_tip"] + T[:3, 3]
    assert np.linalg.norm(lm["L3/spinous_tip"] - want) < 5e-4
    with pytest.raises(ValueError, match="atlas"):
        transfer_landmarks(shape, [])


def test_observed_points_correct_a_misplaced_completion():
    """A completion 3 mm off the true bone misplaces the landmarks by 3 mm; the seen
    (posterior) surface pulls the atlas back onto the truth."""
    parts = [trimesh.creation.box([0.04, 0.02, 0.012]),
             trimesh.creation.box([0.008, 0.012, 0.01]).apply_translation([0.012, 0.004, 0.01])]
    atlas = np.concatenate([trimesh.sample.sample_surface(m, 3000, seed=i)[0]
                            for i, m in enumerate(parts)])
    tip = np.array([0.012, 0.004, 0.015])
    T = _similarity(1.0, 0.04, [0.003, -0.002, 0.001])
    truth = atlas @ T[:3, :3].T + T[:3, 3]
    want = T[:3, :3] @ tip + T[:3, 3]
    completion = {"L3": truth + [0.0, 0.003, -0.001]}
    seen = {"L3": truth[truth[:, 2] > np.quantile(truth[:, 2], 0.6)]}
    atlases = [({"L3": atlas}, {"L3/spinous_tip": tip})]
    off = transfer_landmarks(completion, atlases)["L3/spinous_tip"]
    fixed = transfer_landmarks(completion, atlases, observed=seen)["L3/spinous_tip"]
    assert np.linalg.norm(off - want) > 2.5e-3
    assert np.linalg.norm(fixed - want) < 0.7e-3
    # Too few seen points: the completion alone decides.
    few = transfer_landmarks(completion, atlases, observed={"L3": seen["L3"][:10]})
    np.testing.assert_allclose(few["L3/spinous_tip"], off, atol=1e-9)


def test_each_landmark_comes_from_the_atlas_that_fits_the_seen_bone_around_it():
    """Two atlases differ in the length of a process; the patient has the long one.
    Local atlas selection takes the tip from the long-process atlas, the median of the
    two would sit halfway."""
    body = trimesh.creation.box([0.04, 0.02, 0.012])

    def spine(length):
        proc = trimesh.creation.box([0.006, length, 0.008]).apply_translation(
            [0.0, -0.01 - length / 2, 0.01])
        pts = np.concatenate([trimesh.sample.sample_surface(m, 3000, seed=i)[0]
                              for i, m in enumerate((body, proc))])
        return {"L3": pts}, {"L3/spinous_tip": np.array([0.0, -0.01 - length, 0.01])}

    short, long_ = spine(0.01), spine(0.02)
    patient_pts, patient_lm = spine(0.02)
    seen = {"L3": patient_pts["L3"][patient_pts["L3"][:, 2] > 0.004]}
    want = patient_lm["L3/spinous_tip"]
    picked = transfer_landmarks(patient_pts, [short, long_], observed=seen,
                                local_radius_m=None)["L3/spinous_tip"]
    median = transfer_landmarks(patient_pts, [short, long_], observed=seen,
                                local_radius_m=None, select_radius_m=None)["L3/spinous_tip"]
    assert np.linalg.norm(picked - want) < 1e-3
    assert np.linalg.norm(median - want) > 3e-3


def test_a_barely_seen_level_takes_the_pose_of_its_well_seen_neighbour():
    box = trimesh.creation.box([0.04, 0.02, 0.012])
    l2 = trimesh.sample.sample_surface(box, 3000, seed=0)[0]
    l1 = l2 + [0.0, 0.035, 0.0]
    tip = np.array([0.0, 0.035, 0.006])
    T = _similarity(1.0, 0.03, [0.002, -0.003, 0.001])
    move = lambda p: p @ T[:3, :3].T + T[:3, 3]  # noqa: E731
    truth1, truth2 = move(l1), move(l2)
    shapes = {"L1": truth1 + [0.0, 0.006, 0.0], "L2": truth2}  # L1's completion is off
    seen = {"L1": truth1[truth1[:, 1] < np.quantile(truth1[:, 1], 0.02)],  # a sliver
            "L2": truth2[truth2[:, 2] > np.quantile(truth2[:, 2], 0.6)]}
    atlases = [({"L1": l1, "L2": l2}, {"L1/spinous_tip": tip})]
    want = move(tip[None])[0]
    alone = transfer_landmarks(shapes, atlases, observed=seen, weak_fraction=0.0)
    borrowed = transfer_landmarks(shapes, atlases, observed=seen)
    assert np.linalg.norm(alone["L1/spinous_tip"] - want) > 4e-3
    assert np.linalg.norm(borrowed["L1/spinous_tip"] - want) < 1e-3


def test_contact_point_puts_the_target_on_the_normal_line():
    hm = HeightMap.from_mesh(grid_surface_mesh(back, 0.2, 0.3, 0.005), spacing_m=0.003)
    target = np.array([0.03, 0.05, 0.12])
    skin, depth = contact_for_target(hm, target)
    n = hm.normal(skin[None, :2])[0]
    assert abs(skin[2] - hm.height(skin[None, :2])[0]) < 1e-9
    assert np.linalg.norm(np.cross(skin - target, n)) < 1e-5  # target on the probe axis
    assert depth == pytest.approx(np.linalg.norm(skin - target))
    assert skin[0] < target[0]  # the skin rises to the right, so its normal leans left
    with pytest.raises(ValueError, match="below the skin"):
        contact_for_target(hm, [0.0, 0.0, 0.3])
    with pytest.raises(ValueError, match="not under"):
        contact_for_target(hm, [0.5, 0.0, 0.1])


def test_centre_line_offset():
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = [0.0, 0.0, 0.2]
    assert np.allclose(centre_line_offset(T, [0.003, 0.004, 0.15]), [0.003, -0.004, 0.05])
    with pytest.raises(ValueError, match="T_world_probe"):
        centre_line_offset(np.eye(3), [0, 0, 0])


def test_navigate_brings_the_target_onto_the_centre_line(sim):
    target = np.array([0.02, -0.03, 0.13])
    truth = target + [0.001, 0.0, 0.0]
    r = navigate(sim, target, [-0.01, 0.02, 0.0], true_target_m=truth, name="t1")
    assert r.stopped_reason is None
    assert r.planned_error_m < 3e-4  # closed loop on the tracked pose
    assert r.true_error_m == pytest.approx(1e-3, abs=3e-4)
    assert abs(r.force_n - 5.0) < 1.0
    assert 0.03 < r.planned_offset_m[2] < 0.08  # depth below the face
    row = r.row()
    assert row["target"] == "t1" and row["planned_error_mm"] < 1.0
    # Already above the target: still a real (short) move.
    r2 = navigate(sim, target, r.T_world_probe[:3, 3], orientation="sagittal")
    assert r2.planned_error_m < 1e-3 and r2.true_error_m is None
    with pytest.raises(ValueError, match="not under"):
        navigate(sim, [0.9, 0.0, 0.1], [0.0, 0.0, 0.0])
    table = navigation_table([r, r2], "test")
    assert table.count("\n| ") == 4 and "| t1 |" in table and "n/a" in table
    with pytest.raises(ValueError, match="corrections"):
        navigate(sim, target, [0.0, 0.0, 0.0], corrections=-1)
