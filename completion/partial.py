"""Ultrasound-aware ray-cast partial clouds of vertebrae, and complete-surface samples.

A curvilinear probe is swept over the back (from +z, beams pointing down into the
patient). Each scan line is a ray from the transducer arc; only its *first* hit over
*all* bone meshes counts, so the arch shadows the body and neighbours shadow each
other. Hits whose incidence angle (between the beam and the surface normal) is too
oblique return no specular echo and are dropped, as are hits beyond the imaging depth.
Gaussian noise then stands in for segmentation and tracking error.

World frame, metres: x to the patient's right, y cranial, z posterior (up).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
import trimesh

from envs.core.geometry import farthest_points


@dataclass(frozen=True)
class FanProbe:
    """Geometry of a 5C1-like curvilinear probe (FACTS.md section 5).

    Attributes:
        radius_m: radius of curvature of the array (metres).
        fov_rad: full fan angle (radians).
        n_lines: scan lines per frame.
        depth_m: imaging depth from the transducer face (metres).
        elevation_m: slice thickness (metres); each line is jittered across it.
    """

    radius_m: float = 0.04
    fov_rad: float = float(np.deg2rad(70.0))
    n_lines: int = 128
    depth_m: float = 0.13
    elevation_m: float = 0.002

    def __post_init__(self) -> None:
        for name in ("radius_m", "fov_rad", "depth_m"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be positive, got {v}")
        if self.n_lines < 2:
            raise ValueError(f"n_lines must be >= 2, got {self.n_lines}")
        if not (np.isfinite(self.elevation_m) and self.elevation_m >= 0):
            raise ValueError(f"elevation_m must be >= 0, got {self.elevation_m}")


@dataclass(frozen=True)
class RaySweep:
    """A set of parallel longitudinal passes of a transversely held probe.

    Attributes:
        lateral_offsets_m: world x of each pass (metres); (0,) is the Linear scan,
            several offsets mimic the U-shape and Zig-Zag scans.
        y_range_m: (start, end) world y of the passes (metres); None spans the meshes.
        step_m: probe advance between frames (metres).
        roll_rad: probe tilt about the sweep direction (world y), per pass or one value.
        skin_gap_m: height of the transducer face above the highest bone point
            when no back surface is given (metres).
    """

    lateral_offsets_m: tuple[float, ...] = (0.0,)
    y_range_m: tuple[float, float] | None = None
    step_m: float = 0.0015
    roll_rad: tuple[float, ...] = (0.0,)
    skin_gap_m: float = 0.02

    def __post_init__(self) -> None:
        if not self.lateral_offsets_m:
            raise ValueError("lateral_offsets_m is empty")
        if not (np.isfinite(self.step_m) and self.step_m > 0):
            raise ValueError(f"step_m must be positive, got {self.step_m}")
        if len(self.roll_rad) not in (1, len(self.lateral_offsets_m)):
            raise ValueError(f"roll_rad needs 1 or {len(self.lateral_offsets_m)} values, "
                             f"got {len(self.roll_rad)}")


def _combined(meshes: dict[str, trimesh.Trimesh]):
    if not meshes:
        raise ValueError("meshes is empty")
    names = list(meshes)
    for name in names:
        if not isinstance(meshes[name], trimesh.Trimesh) or len(meshes[name].faces) == 0:
            raise ValueError(f"mesh {name!r} is not a non-empty trimesh.Trimesh")
    combined = trimesh.util.concatenate([meshes[n] for n in names])
    face_level = np.repeat(np.arange(len(names)), [len(meshes[n].faces) for n in names])
    return names, combined, face_level


def sweep_rays(meshes: dict[str, trimesh.Trimesh], sweep: RaySweep = RaySweep(),
               probe: FanProbe = FanProbe(), back_surface: trimesh.Trimesh | None = None,
               rng: np.random.Generator | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Scan-line rays of a sweep: origins (R, 3) on the transducer arc, unit dirs (R, 3).

    The probe is held transversely (array along world x) and advanced along y. With a
    ``back_surface`` the face rides on the skin; otherwise it sits ``skin_gap_m`` above
    the highest bone point.
    """
    rng = np.random.default_rng() if rng is None else rng
    lo = np.min([m.bounds[0] for m in meshes.values()], axis=0)
    hi = np.max([m.bounds[1] for m in meshes.values()], axis=0)
    y0, y1 = sweep.y_range_m if sweep.y_range_m is not None else (hi[1], lo[1])
    n_frames = max(2, int(abs(y1 - y0) / sweep.step_m) + 1)
    ys = np.linspace(y0, y1, n_frames)
    theta = np.linspace(-probe.fov_rad / 2, probe.fov_rad / 2, probe.n_lines)
    origins, dirs = [], []
    rolls = sweep.roll_rad * (len(sweep.lateral_offsets_m) // len(sweep.roll_rad))
    for x0, roll in zip(sweep.lateral_offsets_m, rolls, strict=True):
        face = np.column_stack([np.full(n_frames, x0), ys, np.full(n_frames, hi[2])])
        if back_surface is not None:
            up = face + [0, 0, 1.0]
            loc, idx, _ = back_surface.ray.intersects_location(
                up, np.tile([0, 0, -1.0], (n_frames, 1)), multiple_hits=False)
            face[:, 2] = hi[2] + sweep.skin_gap_m
            face[idx, 2] = loc[:, 2]
        else:
            face[:, 2] = hi[2] + sweep.skin_gap_m
        # Beam directions in the probe's x-z plane, rolled about world y.
        d = np.column_stack([np.sin(theta + roll), np.zeros_like(theta), -np.cos(theta + roll)])
        apex = face[:, None, :] - probe.radius_m * np.array(
            [np.sin(roll), 0.0, -np.cos(roll)])
        o = apex + probe.radius_m * d[None]
        o = o + np.array([0.0, 1.0, 0.0]) * rng.uniform(
            -probe.elevation_m / 2, probe.elevation_m / 2, size=o.shape[:2] + (1,))
        origins.append(o.reshape(-1, 3))
        dirs.append(np.broadcast_to(d, o.shape).reshape(-1, 3))
    return np.concatenate(origins), np.concatenate(dirs)


@dataclass
class RayHits:
    """First bone hits of a sweep.

    Attributes:
        points_m: (M, 3) world metres.
        level: (M,) index into ``names``.
        names: level names, in the order of the ``meshes`` dict.
        cos_incidence: (M,) cosine of the angle between the beam and the surface normal.
    """

    points_m: np.ndarray
    level: np.ndarray
    names: list[str]
    cos_incidence: np.ndarray

    def of_level(self, name: str) -> np.ndarray:
        if name not in self.names:
            raise ValueError(f"level {name!r} not among {self.names}")
        return self.points_m[self.level == self.names.index(name)]


def first_hits(meshes: dict[str, trimesh.Trimesh], origins: np.ndarray, dirs: np.ndarray,
               max_incidence_rad: float = float(np.deg2rad(70.0)),
               max_range_m: float = np.inf) -> RayHits:
    """First hits of rays over all meshes, dropping oblique and too-deep echoes.

    A ray stopped by an oblique surface still casts its shadow: it yields no point and
    nothing behind it is seen.
    """
    if not 0 < max_incidence_rad <= np.pi / 2:
        raise ValueError(f"max_incidence_rad must be in (0, pi/2], got {max_incidence_rad}")
    origins = np.asarray(origins, dtype=np.float64)
    dirs = np.asarray(dirs, dtype=np.float64)
    if origins.shape != dirs.shape or origins.ndim != 2 or origins.shape[1] != 3:
        raise ValueError(f"origins {origins.shape} and dirs {dirs.shape} must both be (R, 3)")
    names, combined, face_level = _combined(meshes)
    loc, ray_idx, tri_idx = combined.ray.intersects_location(origins, dirs, multiple_hits=False)
    if len(loc) == 0:
        return RayHits(np.zeros((0, 3)), np.zeros(0, int), names, np.zeros(0))
    cos_inc = -(combined.face_normals[tri_idx] * dirs[ray_idx]).sum(axis=1)
    rng_m = np.linalg.norm(loc - origins[ray_idx], axis=1)
    keep = (cos_inc >= np.cos(max_incidence_rad)) & (rng_m <= max_range_m)
    return RayHits(loc[keep], face_level[tri_idx[keep]], names, cos_inc[keep])


def crop_with_context(hits: RayHits, level: str, margin_m: float = 0.005) -> np.ndarray:
    """All hit points (any level) inside the target level's hit bounding box + margin.

    This is the paper's crop: the target vertebra with parts of its neighbours.
    Returns (K, 3) world metres; empty when the level was not seen.
    """
    own = hits.of_level(level)
    if len(own) == 0:
        return own
    lo, hi = own.min(0) - margin_m, own.max(0) + margin_m
    inside = np.all((hits.points_m >= lo) & (hits.points_m <= hi), axis=1)
    return hits.points_m[inside]


def resample(points: np.ndarray, n: int, rng: np.random.Generator | None = None,
             warn: bool = False) -> np.ndarray:
    """Exactly ``n`` points: FPS when there are more, repeats (jittered 0) when fewer.

    Raises ValueError on an empty cloud; warns (when ``warn``) when points are repeated.
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got shape {pts.shape}")
    if len(pts) == 0:
        raise ValueError("the point cloud is empty")
    if len(pts) >= n:
        return pts[farthest_points(pts, n)]
    if warn:
        warnings.warn(f"partial has {len(pts)} points, fewer than the {n} the network takes; "
                      "resampling with repeats", stacklevel=3)
    rng = np.random.default_rng(0) if rng is None else rng
    extra = rng.choice(len(pts), n - len(pts), replace=True)
    return np.concatenate([pts, pts[extra]])


def add_noise(points: np.ndarray, sigma_m: float, rng: np.random.Generator,
              dropout_frac: float = 0.0, outlier_frac: float = 0.0) -> np.ndarray:
    """Isotropic Gaussian noise, random patch dropout and uniform outliers in the box.

    Args:
        points: (N, 3) metres.
        sigma_m: noise standard deviation (metres).
        dropout_frac: share of points removed as a few spherical patches (missed
            segmentation); at least one point always remains.
        outlier_frac: share of extra points drawn uniformly in the bounding box.
    """
    pts = np.asarray(points, dtype=np.float64)
    if sigma_m < 0 or not 0 <= dropout_frac < 1 or outlier_frac < 0:
        raise ValueError(f"bad noise settings sigma_m={sigma_m}, dropout_frac={dropout_frac}, "
                         f"outlier_frac={outlier_frac}")
    if len(pts) == 0:
        return pts
    out = pts + rng.normal(0.0, sigma_m, pts.shape)
    if dropout_frac > 0 and len(out) > 10:
        keep = np.ones(len(out), bool)
        target = int(dropout_frac * len(out))
        while (~keep).sum() < target:
            c = out[rng.integers(len(out))]
            keep &= np.linalg.norm(out - c, axis=1) > rng.uniform(0.003, 0.008)
        out = out[keep] if keep.any() else out[:1]
    n_out = int(outlier_frac * len(out))
    if n_out:
        lo, hi = out.min(0), out.max(0)
        out = np.concatenate([out, rng.uniform(lo, hi, (n_out, 3))])
    return out


def random_sweep(rng: np.random.Generator) -> RaySweep:
    """One of the paper's scan families with random offsets and probe roll."""
    kind = rng.integers(3)
    if kind == 0:  # Linear: one pass on the midline
        offsets = (rng.normal(0, 0.004),)
    elif kind == 1:  # U-shape-like: two paramedian passes
        d = rng.uniform(0.02, 0.04)
        offsets = (-d, d)
    else:  # Zig-Zag-like: three passes
        d = rng.uniform(0.025, 0.045)
        offsets = (-d, 0.0, d)
    rolls = tuple(float(np.clip(rng.normal(-np.sign(x) * 0.15, 0.1), -0.4, 0.4))
                  for x in offsets)
    return RaySweep(lateral_offsets_m=offsets, roll_rad=rolls, step_m=rng.uniform(0.0012, 0.002),
                 skin_gap_m=rng.uniform(0.015, 0.03))


def raycast_partials(meshes: dict[str, trimesh.Trimesh], levels: tuple[str, ...] | list[str],
                     rng: np.random.Generator, sweep: RaySweep | None = None,
                     probe: FanProbe = FanProbe(), back_surface: trimesh.Trimesh | None = None,
                     max_incidence_rad: float = float(np.deg2rad(70.0)),
                     noise_m: float = 0.0005, context_margin_m: float = 0.005,
                     dropout_frac: float = 0.0) -> dict[str, np.ndarray]:
    """Noisy ray-cast partial (world metres, with neighbour context) of each level.

    One sweep (``random_sweep`` when None) over all ``meshes``; a level left unseen
    maps to an empty (0, 3) array.
    """
    for lv in levels:
        if lv not in meshes:
            raise ValueError(f"level {lv!r} not among the meshes {list(meshes)}")
    sweep = random_sweep(rng) if sweep is None else sweep
    o, d = sweep_rays(meshes, sweep, probe, back_surface, rng)
    hits = first_hits(meshes, o, d, max_incidence_rad, probe.depth_m + probe.radius_m)
    out = {}
    for lv in levels:
        crop = crop_with_context(hits, lv, context_margin_m)
        out[lv] = add_noise(crop, noise_m, rng, dropout_frac) if len(crop) else crop
    return out
