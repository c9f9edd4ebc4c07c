"""The scripted protocols: segment counts, directions, spans, operator points."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from agents.scripted import PROTOCOLS, linear, make, operator_points, u_shape, zigzag
from envs.world.anatomy import Spine, sample_spine

START, END = np.array([-0.035, 0.08, 0.12]), np.array([0.045, -0.07, 0.13])


def directions(traj) -> list[str]:
    """'long' for a segment along y, 'trans' along x; anything else fails."""
    out = []
    for dx, dy in traj.segment_vectors_m:
        if abs(dx) < 1e-12 and abs(dy) > 0:
            out.append("long")
        elif abs(dy) < 1e-12 and abs(dx) > 0:
            out.append("trans")
        else:
            raise AssertionError(f"diagonal segment {dx, dy}")
    return out


def test_segment_counts_and_directions():
    assert directions(linear(START, [START[0], END[1], 0.0])) == ["long"]
    assert directions(u_shape(START, END)) == ["long", "trans", "long"]
    assert directions(zigzag(START, END)) == ["long", "trans", "long", "trans", "long"]
    for traj in (u_shape(START, END), zigzag(START, END)):
        assert set(traj.orientations) == {"transverse"}


def test_spans_and_end_points():
    u = u_shape(START, END)
    np.testing.assert_allclose(u.points_m[0], START)
    np.testing.assert_allclose(u.points_m[2], END)  # the corner diagonally opposite
    z = zigzag(START, END)
    np.testing.assert_allclose(z.points_m[0], START)
    np.testing.assert_allclose(z.points_m[-1], END)
    for traj in (u, z):
        lo, hi = traj.points_m[:, :2].min(0), traj.points_m[:, :2].max(0)
        np.testing.assert_allclose(lo, np.minimum(START, END)[:2])
        np.testing.assert_allclose(hi, np.maximum(START, END)[:2])
    # Zig-Zag's three longitudinal passes: start side, midline between, end side.
    xs = sorted({round(float(x), 9) for x in z.points_m[:, 0]})
    np.testing.assert_allclose(xs, [START[0], 0.5 * (START[0] + END[0]), END[0]])
    assert z.length_m == pytest.approx(3 * 0.15 + 0.08, abs=1e-9)
    lin = linear(START, END)
    assert lin.n_segments == 1 and lin.length_m == pytest.approx(np.hypot(0.08, 0.15))


def test_orientation_per_segment_and_make():
    traj = u_shape(START, END, orientation=("transverse", "sagittal", "transverse"))
    assert traj.orientations == ("transverse", "sagittal", "transverse")
    assert make("zigzag", START, END).protocol == "zigzag"
    with pytest.raises(ValueError, match="protocol"):
        make("spiral", START, END)
    with pytest.raises(ValueError, match="orientations"):
        zigzag(START, END, orientation=("transverse",))
    with pytest.raises(ValueError, match="orientation"):
        linear(START, END, orientation="diagonal")


def test_bad_points_are_rejected():
    with pytest.raises(ValueError, match="start must be 3 finite"):
        linear([np.nan, 0.0, 0.0], END)
    with pytest.raises(ValueError, match="end must be 3 finite"):
        zigzag(START, [0.0, 0.1])
    with pytest.raises(ValueError, match="along the spine"):
        linear(START, START + [0.01, 0.001, 0.0])
    with pytest.raises(ValueError, match="opposite sides"):
        u_shape(START, [START[0], END[1], 0.0])


def hand_made_spine(rng: np.random.Generator, with_t12: bool) -> Spine:
    """Landmarks of a plausible lumbar spine (L3 body at x = y = 0), randomised."""
    levels = (["T12"] if with_t12 else []) + ["L1", "L2", "L3", "L4", "L5"]
    pitch = rng.uniform(0.034, 0.042)  # level-to-level spacing along y (m)
    marks = {}
    for k, name in enumerate(levels):
        y = (2 - (k - (1 if with_t12 else 0))) * pitch + rng.normal(0, 0.002)
        half_tp = rng.uniform(0.035, 0.05)
        marks[f"{name}/spinous_tip"] = np.array([rng.normal(0, 0.002), y - 0.005, 0.17])
        marks[f"{name}/tp_right"] = np.array([half_tp, y + 0.01, 0.125])
        marks[f"{name}/tp_left"] = np.array([-half_tp, y + 0.01, 0.125])
    y_s = marks["L5/spinous_tip"][1] - pitch
    marks["S/crest"] = np.array([0.0, y_s, 0.165])
    box = trimesh.creation.box((0.03, 0.03, 0.03))
    return Spine(meshes={n: box for n in levels}, landmarks=marks, seed=None)


@pytest.mark.parametrize("seed", range(5))
def test_operator_points_follow_the_anatomy(seed):
    rng = np.random.default_rng(seed)
    spine = hand_made_spine(rng, with_t12=bool(seed % 2))
    lm = spine.landmarks
    s, e = operator_points(spine, "linear", rng=seed, error_m=0.0)
    if "T12/spinous_tip" in lm:
        np.testing.assert_allclose(s, 0.5 * (lm["T12/spinous_tip"] + lm["L1/spinous_tip"]))
    else:
        assert lm["L1/spinous_tip"][1] < s[1] < lm["L1/spinous_tip"][1] + 0.03
    np.testing.assert_allclose(e, lm["S/crest"])
    lin = linear(s, e)
    assert lin.points_m[0, 1] > lm["L1/spinous_tip"][1] > lm["L5/spinous_tip"][1] > \
        lin.points_m[1, 1]  # covers L1..L5 from the interspace to the sacrum
    for protocol in ("u_shape", "zigzag"):
        s, e = operator_points(spine, protocol, rng=seed, error_m=0.0)
        np.testing.assert_allclose(s, lm["L1/tp_left"])  # the robot's side, x < 0
        np.testing.assert_allclose(e, lm["L5/tp_right"])
        traj = make(protocol, s, e)
        lo, hi = traj.points_m[:, :2].min(0), traj.points_m[:, :2].max(0)
        assert lo[0] < 0 < hi[0]  # both sides of the midline
        assert lo[1] <= lm["L5/tp_right"][1] and hi[1] >= lm["L1/tp_left"][1]
    s, e = operator_points(spine, "zigzag", error_m=0.0, start_side="right")
    assert s[0] > 0 > e[0]


def test_operator_error_is_a_few_millimetres_and_seeded():
    spine = hand_made_spine(np.random.default_rng(0), with_t12=False)
    exact = operator_points(spine, "zigzag", error_m=0.0)[0]
    draws = np.array([operator_points(spine, "zigzag", rng=i)[0] for i in range(300)])
    err = draws - exact
    assert np.all(err[:, 2] == 0.0)
    assert np.std(err[:, :2]) == pytest.approx(0.003, rel=0.15)
    np.testing.assert_array_equal(operator_points(spine, "linear", rng=7)[0],
                                  operator_points(spine, "linear", rng=7)[0])


def test_operator_points_bad_input():
    spine = hand_made_spine(np.random.default_rng(0), with_t12=False)
    with pytest.raises(ValueError, match="protocol"):
        operator_points(spine, "spiral")
    with pytest.raises(ValueError, match="error_m"):
        operator_points(spine, "linear", error_m=-0.001)
    with pytest.raises(ValueError, match="start_side"):
        operator_points(spine, "zigzag", start_side="up")
    del spine.landmarks["S/crest"]
    with pytest.raises(ValueError, match="S/crest"):
        operator_points(spine, "linear")
    assert set(PROTOCOLS) == {"linear", "u_shape", "zigzag"}


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 7, 123])
def test_operator_points_on_a_sampled_spine(seed):
    """Over procedural anatomy: the protocols span L1..L5 on both sides of the midline."""
    spine = sample_spine(seed, spacing_m=0.002)
    lm = spine.landmarks
    for protocol in PROTOCOLS:
        s, e = operator_points(spine, protocol, rng=seed)
        traj = make(protocol, s, e)
        assert traj.n_segments == {"linear": 1, "u_shape": 3, "zigzag": 5}[protocol]
        lo, hi = traj.points_m[:, :2].min(0), traj.points_m[:, :2].max(0)
        assert hi[1] > lm["L1/lamina_center"][1] - 0.01
        assert lo[1] < lm["L5/lamina_center"][1] + 0.01
        if protocol != "linear":
            assert lo[0] < -0.025 and hi[0] > 0.025
