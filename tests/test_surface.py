"""extract_surface_points: marching-cubes vertices, FPS, accuracy on known surfaces."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.distance import pdist
from skimage.measure import marching_cubes

from perception.compounding import Compounder, Volume
from perception.surface import (
    _inside,
    _surface_edges,
    extract_surface_points,
    farthest_points,
    marching_cubes_vertices,
)


def test_vertices_equal_scikit_image_marching_cubes():
    rng = np.random.default_rng(1)
    binary = rng.random((14, 12, 10)) < 0.35
    ours = marching_cubes_vertices(binary)
    ref = marching_cubes(np.pad(binary, 1).astype(np.float32), level=0.5)[0] - 1.0
    twice = np.round(ref * 2).astype(int)
    on_edge = (twice % 2 == 1).sum(axis=1) == 1  # exactly one half-integer coordinate
    # Lewiner's cube-centre vertices of ambiguous cases are the only others.
    assert np.all((twice[~on_edge] % 2 == 1).all(axis=1))
    assert (~on_edge).sum() < 0.05 * len(ref)
    key = lambda v: np.unique(np.round(v * 2).astype(int), axis=0)
    np.testing.assert_array_equal(key(ours), key(ref[on_edge]))
    assert len(ours) == on_edge.sum()


def test_ball_surface_points_lie_on_the_sphere():
    sp, radius = 5e-4, 0.01
    g = np.arange(-25, 26) * sp
    x, y, z = np.meshgrid(g, g, g, indexing="ij")
    centre = np.array([0.02, -0.01, 0.12])
    inside = (x**2 + y**2 + z**2) <= radius**2
    vol = Volume(inside.astype(np.uint8), sp, centre + g[0])
    pts = extract_surface_points(vol, n=256, facing=None)
    assert pts.shape == (256, 3)
    r = np.linalg.norm(pts - centre, axis=1)
    assert np.all(np.abs(r - radius) < sp)
    assert pts[:, 2].min() < centre[2] - 0.9 * radius  # both hemispheres
    # FPS spreads the sample: no two points much closer than the even spacing.
    even = np.sqrt(4 * np.pi * radius**2 / 256)
    assert pdist(pts).min() > 0.3 * even
    # Facing the probe above (+z): only the upper side of the ball.
    up = extract_surface_points(vol, n=256)
    assert np.all(np.abs(np.linalg.norm(up - centre, axis=1) - radius) < sp)
    assert up[:, 2].min() > centre[2] - 0.1 * radius and up[:, 2].max() > centre[2] + 0.9 * radius
    side = extract_surface_points(vol, n=256, facing=(1.0, 0.0, 0.0))
    assert side[:, 0].min() > centre[0] - 0.1 * radius


def test_linear_sweep_of_a_known_surface_is_within_1mm():
    """Compound true masks of a transverse sweep over z = f(x, y); points within 1 mm."""
    px, h, w = 5e-4, 200, 200
    f = lambda x, y: 0.11 + 0.008 * np.sin(60 * x) * np.cos(25 * y)
    cols = np.arange(w)
    comp = Compounder(spacing_m=5e-4, slice_thickness_m=1e-3)
    masks, Ts = [], []
    z_top = 0.16  # probe face; rows go down (-z) into tissue
    for y in np.arange(-0.04, 0.04, 7e-4):
        x = (cols - w / 2) * px
        depth_rows = (z_top - f(x, y)) / px
        rows = np.arange(h)[:, None]
        masks.append((rows >= depth_rows) & (rows < depth_rows + 3))  # the bright line
        T = np.eye(4)
        T[:3, 0] = [px, 0, 0]
        T[:3, 1] = [0, 0, -px]
        T[:3, 3] = [-w / 2 * px, y, z_top]
        Ts.append(T)
    comp.add(np.array(masks), np.array(Ts))
    pts = extract_surface_points(comp, n=4096)
    assert pts.shape == (4096, 3)
    # The line is 3 px (1.5 mm) thick; only its upper face, the bone surface, is kept.
    err = np.abs(pts[:, 2] - f(pts[:, 0], pts[:, 1]))
    assert np.median(err) < 0.5e-3 and np.percentile(err, 95) < 1e-3
    both = extract_surface_points(comp, n=4096, facing=None)
    err_both = both[:, 2] - f(both[:, 0], both[:, 1])
    assert np.mean(err_both < -1e-3) > 0.3  # the band's far face, 1.5 mm down


def test_farthest_points_small_and_bad_input():
    pts = np.random.default_rng(0).random((10, 3))
    assert np.array_equal(farthest_points(pts, 20), np.arange(10))
    idx = farthest_points(pts, 4)
    assert len(set(idx.tolist())) == 4
    with pytest.raises(ValueError, match="n must"):
        farthest_points(pts, 0)
    with pytest.raises(ValueError, match=r"\(P, 3\)"):
        farthest_points(pts[:, :2], 2)


def test_bad_arguments():
    vol = Volume(np.ones((3, 3, 3), np.uint8), 5e-4, np.zeros(3))
    with pytest.raises(ValueError, match="volume must"):
        extract_surface_points(np.ones((3, 3, 3)))
    with pytest.raises(ValueError, match="n must"):
        extract_surface_points(vol, n=0)
    with pytest.raises(ValueError, match="facing"):
        extract_surface_points(vol, facing=(0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="level"):
        extract_surface_points(vol, level=float("nan"))
    assert extract_surface_points(vol, level=2).shape == (0, 3)
    assert extract_surface_points(Compounder()).shape == (0, 3)


def test_surface_edges_in_order_match_a_voxel_loop():
    """Edges come direction by direction (+x, +y, +z, -x, -y, -z), each in flat voxel
    order, as a plain loop over the zero-padded volume finds them."""
    rng = np.random.default_rng(3)
    binary = rng.random((9, 7, 8)) < 0.4
    padded = np.pad(binary, 1)
    dirs = np.concatenate([np.eye(3, dtype=np.int64), -np.eye(3, dtype=np.int64)])
    for facing in (None, np.array([0, 0, 1]), np.array([-1, 0, 0])):
        want_ijk, want_steps = [], []
        for d in dirs:
            for ijk in np.argwhere(binary):
                p = ijk + 1
                if facing is not None and padded[tuple(p + facing)]:
                    continue
                if not padded[tuple(p + d)]:
                    want_ijk.append(ijk)
                    want_steps.append(d)
        ijk, steps = _surface_edges(binary, facing)
        assert ijk.dtype == np.int64 and steps.dtype == np.int64
        np.testing.assert_array_equal(ijk, np.array(want_ijk).reshape(-1, 3))
        np.testing.assert_array_equal(steps, np.array(want_steps).reshape(-1, 3))


@pytest.mark.parametrize("dtype", [np.uint8, np.int16, np.float32])
def test_inside_mask_is_the_plain_comparison(dtype):
    rng = np.random.default_rng(4)
    values = rng.integers(-5 if dtype is np.int16 else 0, 256, (6, 5, 4)).astype(dtype)
    huge = () if dtype is np.float32 else (-1e300, 1e300)  # beyond float32: a cast warning
    for level in (0.5, 1, 1.0001, 127.5, 128, -3.0, 0.0, 255, 255.5, 300.0, *huge):
        np.testing.assert_array_equal(_inside(values, level), values >= level)
