"""Procedural spine: geometry contracts, morphometry, determinism, bad input."""

from __future__ import annotations

import manifold3d as m3
import numpy as np
import pytest

from envs.core.labels import LUMBAR
from envs.world.anatomy import main, sample_spine
from envs.world.morphometry import (
    MEASURES,
    REFERENCE,
    check_against_reference,
    disc_gaps_mm,
    measure_spine,
)

LANDMARKS = ("body_center", "spinous_tip", "lamina_center", "tp_right", "tp_left",
             "facet_right", "facet_left")


@pytest.fixture(scope="module")
def spine0():
    return sample_spine(0)


def _components(mesh) -> int:
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    f = np.asarray(mesh.faces)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]]])
    n = len(mesh.vertices)
    return connected_components(coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n)),
                                directed=False)[0]


def _manifold(mesh):
    return m3.Manifold(m3.Mesh(vert_properties=np.asarray(mesh.vertices, np.float32),
                               tri_verts=np.asarray(mesh.faces, np.uint32)))


def test_levels_landmarks_and_placement(spine0):
    assert spine0.levels == [*LUMBAR, "S"]
    for lev in LUMBAR:
        for name in LANDMARKS:
            p = spine0.landmarks[f"{lev}/{name}"]
            assert p.shape == (3,) and np.all(np.isfinite(p))
        # the patient's right is +x (right-handed world), the tip is the most
        # posterior landmark of the level
        lm = spine0.landmarks
        assert lm[f"{lev}/tp_right"][0] > 0 > lm[f"{lev}/tp_left"][0]
        assert lm[f"{lev}/facet_right"][0] > 0 > lm[f"{lev}/facet_left"][0]
        assert spine0.landmarks[f"{lev}/spinous_tip"][2] > spine0.landmarks[f"{lev}/body_center"][2]
    assert {"S/top", "S/crest"} <= set(spine0.landmarks)
    np.testing.assert_allclose(spine0.landmarks["L3/body_center"][:2], 0.0, atol=1e-9)
    anterior = min(spine0.meshes[n].bounds[0, 2] for n in LUMBAR)
    assert 0.06 <= anterior <= 0.10
    ys = [spine0.landmarks[f"{n}/body_center"][1] for n in LUMBAR]
    assert np.all(np.diff(ys) < 0), "levels must run caudally from L1 to L5"


def test_meshes_watertight_single_component(spine0):
    for name, mesh in spine0.meshes.items():
        assert mesh.is_watertight, name
        assert mesh.is_winding_consistent, name
        assert mesh.volume > 0, name
        assert _components(mesh) == 1, name
        # the vertebral foramen is a real hole: genus >= 1 (Euler characteristic <= 0)
        assert mesh.euler_number <= 0, name


@pytest.mark.slow
def test_no_two_bones_intersect(spine0):
    names = spine0.levels
    mans = {n: _manifold(spine0.meshes[n]) for n in names}
    for a, b in zip(names[:-1], names[1:], strict=True):
        assert mans[a].status() == m3.Error.NoError
        assert (mans[a] ^ mans[b]).volume() == 0.0, (a, b)
        # the carve leaves ~1 mm between neighbours (facet joints 1.5 mm)
        assert mans[a].min_gap(mans[b], 1e-3) > 0.5e-3, (a, b)


def test_disc_gaps_positive(spine0):
    gaps = disc_gaps_mm(spine0)
    assert len(gaps) == 5
    for k, g in gaps.items():
        assert np.isfinite(g) and g > 4.0, (k, g)


@pytest.mark.slow
def test_morphometry_in_published_range(spine0):
    spines = [spine0, sample_spine(1, spacing_m=1e-3), sample_spine(2, spacing_m=1e-3)]
    values = [measure_spine(s) for s in spines]
    for v in values:
        assert check_against_reference(v) == []
    for i, lev in enumerate(LUMBAR):
        for m in MEASURES:
            mean = np.mean([v[lev][m] for v in values])
            ref = REFERENCE[m][0][i]
            assert abs(mean - ref) <= 0.15 * ref, (lev, m, mean, ref)


def test_per_level_trends(spine0):
    v = measure_spine(spine0)
    # transverse processes longest at L3-L5, L1 shortest; L5 wedged (anterior taller)
    assert v["L1"]["tp_span"] < min(v[n]["tp_span"] for n in ("L3", "L4", "L5"))
    p = spine0.params["levels"]["L5"]
    assert p["Ha"] > p["Hp"]
    facets = spine0.params["facet_angle_deg"]
    assert np.mean(facets[0]) < np.mean(facets[3])
    assert 12.0 <= spine0.params["lordosis_deg"] <= 65.0


def test_same_seed_bit_identical_and_seeds_differ():
    a = sample_spine(3, spacing_m=1.5e-3)
    b = sample_spine(3, spacing_m=1.5e-3)
    c = sample_spine(4, spacing_m=1.5e-3)
    for n in a.meshes:
        assert np.array_equal(a.meshes[n].vertices, b.meshes[n].vertices)
        assert np.array_equal(a.meshes[n].faces, b.meshes[n].faces)
        assert a.meshes[n].vertices.tobytes() == b.meshes[n].vertices.tobytes()
    assert not np.allclose(a.landmarks["L3/spinous_tip"], c.landmarks["L3/spinous_tip"])


@pytest.mark.parametrize("kwargs", [{"seed": -1}, {"seed": 1.5}, {"seed": "0"}, {"seed": True},
                                    {"seed": 0, "spacing_m": 0.0},
                                    {"seed": 0, "spacing_m": float("nan")},
                                    {"seed": 0, "spacing_m": 0.01}])
def test_bad_input(kwargs):
    with pytest.raises(ValueError, match="seed|spacing_m"):
        sample_spine(**kwargs)


def test_cli_writes_meshes_and_views(tmp_path, capsys):
    assert main(["--seed", "5", "--out", str(tmp_path), "--spacing-mm", "1.5"]) == 0
    for n in (*LUMBAR, "S"):
        assert (tmp_path / f"{n}.ply").stat().st_size > 1000
    png = tmp_path / "spine_seed5.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "watertight=True" in capsys.readouterr().out
