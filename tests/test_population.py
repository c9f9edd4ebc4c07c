"""Named patient populations (envs.world.population): curves, habitus, the operator."""

import numpy as np
import pytest

from envs.core.labels import LUMBAR
from envs.world.anatomy import sample_spine
from envs.world.phantom import Phantom
from envs.world.population import (
    POPULATIONS,
    Population,
    get_population,
    habitus_skin_to_lamina_m,
    interspace_offset,
    scoliosis_draw,
    scoliosis_segments,
)
from envs.world.protocols import operator_points

VARIED = POPULATIONS["varied"]


def _coronal_tilt_deg(spine, name: str) -> float:
    """Tilt (deg) of a level's cranial axis in the coronal plane, + toward the left."""
    y = spine.params["frames"][name][:3, 1]
    return float(np.degrees(np.arctan2(-y[0], y[1])))


def _curved_seed(convex: str | None = None) -> int:
    for s in range(200):
        c = scoliosis_draw(VARIED, s)
        if c is not None and c["cobb_deg"] > 18 and (convex is None or c["convex"] == convex):
            return s
    raise AssertionError("no curved seed")


def test_segments_add_up_to_the_cobb_angle():
    """Brute force: the absolute tilt of each level is the sum of the segmental bends
    below it; L5 and L1 differ by the Cobb angle, the apex is untilted, and the
    rotation is largest at the apex, toward the convexity (+ for a left curve)."""
    for apex in ("L2", "L3", "L4"):
        for convex, sign in (("left", 1.0), ("right", -1.0)):
            seg = scoliosis_segments({"cobb_deg": 24.0, "apex": apex, "convex": convex}, 0.3)
            tilt, rot, t, r = {}, {}, 0.0, 0.0
            for name in reversed(LUMBAR):
                t += seg[name][0]
                r += seg[name][1]
                tilt[name], rot[name] = t, r
            assert tilt["L5"] - tilt["L1"] == pytest.approx(sign * 24.0)
            assert tilt[apex] == pytest.approx(0.0, abs=1e-9)
            assert max(LUMBAR, key=lambda n: abs(rot[n])) == apex
            assert rot[apex] == pytest.approx(sign * 0.3 * 24.0)


def test_typical_population_is_the_base_model():
    base, typ = sample_spine(3, spacing_m=2e-3), sample_spine(3, spacing_m=2e-3,
                                                            population="typical")
    for n in base.meshes:
        assert np.array_equal(base.meshes[n].vertices, typ.meshes[n].vertices)
    assert scoliosis_draw(POPULATIONS["typical"], 3) is None
    assert habitus_skin_to_lamina_m(POPULATIONS["typical"], 3) is None
    rng = np.random.default_rng(0)
    state = rng.bit_generator.state
    assert interspace_offset(POPULATIONS["typical"], rng) == 0
    assert rng.bit_generator.state == state  # draws nothing


def test_straight_seed_keeps_its_bones_and_curved_seed_bends():
    straight = next(s for s in range(50) if scoliosis_draw(VARIED, s) is None)
    a = sample_spine(straight, spacing_m=2e-3)
    b = sample_spine(straight, spacing_m=2e-3, population="varied")
    assert "scoliosis" not in b.params
    assert np.array_equal(a.meshes["L3"].vertices, b.meshes["L3"].vertices)
    s = _curved_seed("left")
    curve = scoliosis_draw(VARIED, s)
    typ = sample_spine(s, spacing_m=2e-3)
    cur = sample_spine(s, spacing_m=2e-3, population="varied")
    assert cur.params["scoliosis"] == curve
    # measured on the built frames: the end vertebrae tilt by about the Cobb angle
    cobb = (_coronal_tilt_deg(cur, "L5") - _coronal_tilt_deg(cur, "L1")) \
        - (_coronal_tilt_deg(typ, "L5") - _coronal_tilt_deg(typ, "L1"))
    assert abs(cobb - curve["cobb_deg"]) < 4.0, (cobb, curve)
    # convex to the left: the apex body lies left (world -x) of the L1-L5 line, and
    # its spinous tip turns toward the concavity (right, +x) relative to the body
    apex = curve["apex"]
    c = {n: cur.landmarks[f"{n}/body_center"] for n in LUMBAR}
    line_x = 0.5 * (c["L1"][0] + c["L5"][0])
    assert c[apex][0] < line_x - 3e-3

    def tip_offset(sp):
        return sp.landmarks[f"{apex}/spinous_tip"][0] - sp.landmarks[f"{apex}/body_center"][0]

    assert tip_offset(cur) > tip_offset(typ) + 3e-3


def test_habitus_sets_the_skin_depth():
    seeds = [0, 1, 2, 3]
    depths = []
    for s in seeds:
        ph = Phantom.from_spine(sample_spine(s, spacing_m=2e-3, population="varied"),
                                kind="patient", spacing_m=2e-3)
        drawn = habitus_skin_to_lamina_m(VARIED, s)
        assert drawn == ph.meta["tissue"]["skin_to_lamina_m"]
        # the skin lies the drawn depth behind the lamina, or deeper over a long process
        assert ph.skin_to_lamina_m("L3") >= drawn - 3e-3
        depths.append(drawn)
    draws = np.array([habitus_skin_to_lamina_m(VARIED, s) for s in range(400)])
    assert 0.028 <= draws.min() and draws.max() <= 0.085
    assert 0.040 < np.median(draws) < 0.050
    assert (draws > 0.06).mean() > 0.05  # a deep tail (obese backs)


def test_operator_palpates_an_interspace_off():
    sp = sample_spine(0, spacing_m=2e-3)
    s0, _ = operator_points(sp, "linear", rng=0, error_m=0.0)
    up, _ = operator_points(sp, "linear", rng=0, error_m=0.0, interspace_offset=1)
    down, _ = operator_points(sp, "linear", rng=0, error_m=0.0, interspace_offset=-1)
    step = sp.landmarks["L1/spinous_tip"] - sp.landmarks["L2/spinous_tip"]
    assert np.allclose(up - s0, step) and np.allclose(s0 - down, step)
    assert up[1] > s0[1] > down[1]
    t0, _ = operator_points(sp, "zigzag", rng=0, error_m=0.0)
    t1, _ = operator_points(sp, "zigzag", rng=0, error_m=0.0, interspace_offset=-1)
    assert np.allclose(t1, sp.landmarks["L2/tp_left"])
    rng = np.random.default_rng(1)
    k = np.array([interspace_offset(VARIED, rng) for _ in range(4000)])
    for v, p in zip((-1, 0, 1), VARIED.interspace_p, strict=True):
        assert abs((k == v).mean() - p) < 0.03
    with pytest.raises(ValueError, match="interspace_offset"):
        operator_points(sp, "linear", interspace_offset=2)


def test_bad_population_values_are_named():
    with pytest.raises(ValueError, match="population must be one of"):
        get_population("obese")
    with pytest.raises(ValueError, match="scoliosis_fraction"):
        Population("x", scoliosis_fraction=1.5)
    with pytest.raises(ValueError, match="cobb_deg"):
        Population("x", cobb_deg=(30.0, 10.0))
    with pytest.raises(ValueError, match="interspace_p"):
        Population("x", interspace_p=(0.5, 0.6, 0.0))
    with pytest.raises(ValueError, match="skin_to_lamina_m"):
        Population("x", skin_to_lamina_m=(0.02, 0.2, 0.03, 0.08))
    with pytest.raises(ValueError, match="population must be one of"):
        sample_spine(0, population="nope")


def test_env_places_the_start_from_the_population(tiny_env_kwargs):
    """The env draws the palpation offset of the patient's population at reset and
    reports it (``info["start_offset"]``); the start moves by about a level."""
    from envs.sweep.env import LumbarSweepEnv
    from envs.world.patients import SyntheticPatients, make_source

    assert make_source("varied").keys()[0] == "varied-0"
    assert make_source("typical").keys()[0] == "seed-0"
    src = SyntheticPatients([0], spacing_m=2e-3, mesh_spacing_m=2e-3, population="varied")
    assert src.keys() == ["varied-0"]
    env = LumbarSweepEnv(**{**tiny_env_kwargs("oracle"), "patients": src})
    try:
        starts = {}
        for seed in range(12):
            _, info = env.reset(seed=seed)
            k = int(info["start_offset"])
            assert k in (-1, 0, 1) and str(info["patient"]) == "varied-0"
            starts.setdefault(k, []).append(env.start_xy[1])
        assert len(starts) >= 2, starts
        sp = env.patient.spine
        level = sp.landmarks["L1/spinous_tip"][1] - sp.landmarks["L2/spinous_tip"][1]
        ks = sorted(starts)
        dy = np.median(starts[ks[-1]]) - np.median(starts[ks[0]])
        assert abs(dy - (ks[-1] - ks[0]) * level) < 0.02, (dy, level, ks)
    finally:
        env.close()
