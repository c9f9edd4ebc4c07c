"""Bring the probe to a clinician-defined target: the target on the image's centre line.

A target is a vertebra landmark (``"L4 facet_left"``, ``"L4/facet_left"``), an
interlaminar space (``"L3-L4 interlaminar"``: the midpoint of the two laminae's
posterior midline points, where the ligamentum flavum is) or a 3D world point, e.g.
one picked on the completed shape. The image centre line is the probe's z axis (the
beam through the middle column of the image).

Landmarks on a completed shape (a point cloud, no labels) come from an atlas: each
level of a spine with known landmarks is aligned to the completed level by a scaled
rigid ICP, and its landmarks are carried over (:func:`transfer_landmarks`).

The move (:func:`navigate`): the skin point whose inward normal (the probe axis the
robot holds there, :class:`envs.world.heightmap.HeightMap` normals) passes through the
target is found by a fixed-point search (:func:`contact_for_target`); the
force-controlled robot (:class:`envs.world.robot.RobotSim`) slides there from its current
point along the skin, then makes up to ``corrections`` short corrective moves, closed
loop on the tracked probe pose (under 5 N the probe settles a little off the commanded
pose on a sloped back). The result reports the planned and the true target's distance
from the final centre line.

World frame (DESIGN.md), metres: x to the patient's right, y cranial, z up (posterior).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from envs.core.geometry import apply_transform, similarity_icp
from envs.world.robot import Trajectory

#: Vertebra order (cranial to caudal) for neighbour lookups.
LEVEL_ORDER = ("T12", "L1", "L2", "L3", "L4", "L5", "L6", "S")
LANDMARK_KINDS = ("body_center", "spinous_tip", "lamina_center", "tp_left", "tp_right",
                  "facet_left", "facet_right")
_INTERLAMINAR = re.compile(r"^\s*(L[1-5]|T12)\s*-\s*(L[1-6]|S)\s+interlaminar\s*$", re.I)
_LANDMARK = re.compile(r"^\s*(L[1-6]|T12|S)\s*[/ ]\s*([a-z_]+)\s*$", re.I)


def _finite3(p, name: str) -> np.ndarray:
    a = np.asarray(p, dtype=np.float64).reshape(-1)
    if a.shape != (3,) or not np.isfinite(a).all():
        raise ValueError(f"{name} must be 3 finite world coordinates (m), got {p!r}")
    return a


def target_point(spec, landmarks: dict[str, np.ndarray]) -> np.ndarray:
    """(3,) world metres of a target given by name, or the point itself.

    Args:
        spec: ``"Lk-Lm interlaminar"`` (midpoint of ``Lk/lamina_center`` and
            ``Lm/lamina_center``; ``"L5-S"`` uses ``S/crest``), ``"Lk landmark"`` or
            ``"Lk/landmark"`` (a name of ``Spine.landmarks``), or (3,) world metres.
        landmarks: name -> (3,) world metres.
    """
    if not isinstance(spec, str):
        return _finite3(spec, "target")
    m = _INTERLAMINAR.match(spec)
    if m:
        up, low = m.group(1).upper(), m.group(2).upper()
        a = f"{up}/lamina_center"
        b = "S/crest" if low == "S" else f"{low}/lamina_center"
        for k in (a, b):
            if k not in landmarks:
                raise ValueError(f"target {spec!r} needs landmark {k!r}, which is missing")
        return 0.5 * (_finite3(landmarks[a], a) + _finite3(landmarks[b], b))
    m = _LANDMARK.match(spec)
    if m:
        key = f"{m.group(1).upper()}/{m.group(2).lower()}"
        if key not in landmarks:
            raise ValueError(f"target {spec!r}: no landmark {key!r} (have e.g. "
                             f"{sorted(landmarks)[:8]})")
        return _finite3(landmarks[key], key)
    raise ValueError(f"target {spec!r} is neither 'Lk-Lm interlaminar', 'Lk landmark' nor "
                     "a 3D point")


# ----------------------------------------------------------------- atlas landmarks
def _observed_fit(observed: np.ndarray, atlas_moved: np.ndarray) -> np.ndarray | None:
    """(4, 4) rigid correction of an atlas already fitted to a completion, from the
    observed bone points: they lie on the true surface, so each is matched to the
    nearest atlas point (observed -> atlas, one-sided: the atlas has more surface
    than was seen) and the inverse of that fit moves the atlas. None with too few
    points."""
    if len(observed) < 32:
        return None
    U = similarity_icp(observed, atlas_moved, init="identity", scale=False, trim=0.8)
    return np.linalg.inv(U)


def transfer_landmarks(shapes: dict[str, np.ndarray],
                       atlases: list[tuple[dict[str, np.ndarray], dict[str, np.ndarray]]],
                       max_points: int = 3000, local_radius_m: float | None = 0.015,
                       observed: dict[str, np.ndarray] | None = None,
                       weak_fraction: float = 0.5,
                       observed_local: dict[str, np.ndarray] | None = None,
                       select_radius_m: float | None = 0.02
                       ) -> dict[str, np.ndarray]:
    """Landmarks of completed shapes, carried over from one or more atlas spines.

    Each atlas level is aligned to the shape by :func:`similarity_icp` and its
    landmarks are mapped along. With several atlases, each landmark is taken from the
    atlas whose aligned surface fits the seen bone around it best (local atlas
    selection, as in multi-atlas segmentation: the mean distance of the observed
    points within ``select_radius_m`` of its estimate to that atlas's surface), so a
    patient's long spinous process is matched by an atlas with a long one; without
    observed points there, the coordinate-wise median over the atlases.

    Args:
        shapes: level -> (N, 3) world metres (completed clouds, or mesh vertices).
        atlases: ``(points, landmarks)`` pairs: level -> (M, 3) world metres of the
            atlas surface, and ``"Lk/name"`` -> (3,) world metres on it.
        max_points: atlas points used per level (an even subsample), for speed.
        local_radius_m: after the whole-level fit, each landmark is refined by a
            second fit of only the atlas points within this radius of it (local shape
            differences, e.g. of a facet, then move it too); None skips it.
        observed: level -> (K, 3) world metres of the bone surface actually seen
            (the partial cloud). When given, the fits use it after the completion:
            the atlas fitted to the completed shape is corrected by a rigid fit of the
            observed points onto it (whole level, then within ``local_radius_m`` of
            each landmark), since the seen surface is more exact than the completion.
        weak_fraction: with ``observed``, a level with fewer observed points than this
            share of the median over the levels takes the whole-level pose of the
            nearest well-seen level instead of its own (the local refinement by its
            observed points still applies).
        observed_local: level -> seen points for the local refinements only (e.g. the
            level's crop with its neighbours' points near the joints); default
            ``observed``.
        select_radius_m: radius of the local atlas selection (None: always the median).

    Returns:
        ``"Lk/name"`` -> (3,) world metres for every level in ``shapes`` and an atlas.
    """
    if not atlases:
        raise ValueError("need at least one atlas (points, landmarks)")
    obs_of = {} if observed is None else _clouds(observed)
    local_of = obs_of if observed is None or observed_local is None else _clouds(observed_local)
    counts = {lv: len(obs_of.get(lv, ())) for lv in shapes}
    typical = float(np.median(list(counts.values()))) if counts else 0.0
    select = select_radius_m if len(atlases) > 1 else None  # one atlas: nothing to select
    votes: dict[str, list[np.ndarray]] = {}
    fit_of: dict[str, list[float]] = {}  # per landmark and atlas: local fit residual (m)
    for atlas_points, atlas_landmarks in atlases:
        fits = _fit_levels(shapes, atlas_points, obs_of, max_points)
        borrowed = (set() if observed is None
                    else _borrow_weak_poses(fits, counts, weak_fraction * typical))
        for name, q, residual in _atlas_votes(fits, atlas_landmarks, local_of, borrowed,
                                              local_radius_m, select):
            votes.setdefault(name, []).append(q)
            fit_of.setdefault(name, []).append(residual)
    return {name: _pick(v, fit_of[name]) for name, v in votes.items()}


def _clouds(clouds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """level -> (N, 3) float64 world metres."""
    return {lv: np.asarray(p, dtype=np.float64).reshape(-1, 3) for lv, p in clouds.items()}


def _fit_levels(shapes: dict[str, np.ndarray], atlas_points: dict[str, np.ndarray],
                obs_of: dict[str, np.ndarray], max_points: int
                ) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """level -> ``(src, pts, T)``: the atlas level's points (subsampled to about
    ``max_points``), the shape's points and the (4, 4) fit of the atlas to the shape,
    corrected by the level's observed points when there are any."""
    fits: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
    for level, pts in shapes.items():
        if level not in atlas_points:
            continue
        src = np.asarray(atlas_points[level], dtype=np.float64)
        src = src[:: max(1, len(src) // max_points)]
        pts = np.asarray(pts, dtype=np.float64)
        T = similarity_icp(src, pts)
        obs = obs_of.get(level)
        if obs is not None:
            C = _observed_fit(obs, apply_transform(T, src))
            T = T if C is None else C @ T
        fits[level] = (src, pts, T)
    return fits


def _borrow_weak_poses(fits: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]],
                       counts: dict[str, int], min_count: float) -> set[str]:
    """Give each level seen by fewer than ``min_count`` points (e.g. half of L1 outside
    the sweep: a doubtful completion) the atlas pose of the nearest well-seen level
    (adjacent vertebrae move together), in ``fits``; returns the levels changed."""
    strong = [lv for lv in fits if counts[lv] >= min_count]
    borrowed: set[str] = set()
    for level in fits:
        if level in strong or not strong or level not in LEVEL_ORDER:
            continue
        near = min((lv for lv in strong if lv in LEVEL_ORDER),
                   key=lambda lv: abs(LEVEL_ORDER.index(lv) - LEVEL_ORDER.index(level)),
                   default=None)
        if near is not None:
            src, pts, _ = fits[level]
            fits[level] = (src, pts, fits[near][2])
            borrowed.add(level)
    return borrowed


def _atlas_votes(fits: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]],
                 atlas_landmarks: dict[str, np.ndarray], local_of: dict[str, np.ndarray],
                 borrowed: set[str], local_radius_m: float | None,
                 select_radius_m: float | None):
    """``(name, estimate (3,), local residual)`` of every landmark of one atlas on the
    fitted levels (refined locally within ``local_radius_m``; the residual is NaN
    without ``select_radius_m``)."""
    for level, (src, pts, T) in fits.items():
        obs = local_of.get(level, np.zeros((0, 3)))
        moved = apply_transform(T, src)
        surface = cKDTree(moved) if select_radius_m is not None else None
        for name, p in atlas_landmarks.items():
            if name.split("/", 1)[0] != level:
                continue
            p = np.asarray(p, dtype=np.float64)
            q = apply_transform(T, p)
            if local_radius_m is not None:
                q = _refine_locally(q, p, obs, src, moved, pts, local_radius_m,
                                    level not in borrowed)
            yield name, q, _local_residual(obs, q, surface, select_radius_m)


def _refine_locally(q: np.ndarray, p: np.ndarray, obs: np.ndarray, src: np.ndarray,
                    moved: np.ndarray, shape: np.ndarray, radius_m: float,
                    use_shape: bool) -> np.ndarray:
    """Landmark ``q`` (atlas landmark ``p`` moved with the level) refined by a rigid fit
    of the seen points within ``radius_m`` onto the moved atlas ``moved`` (atlas
    points ``src``); where too little was seen, and ``use_shape``, by a fit of the
    atlas patch onto the completed ``shape``."""
    near_obs = obs[np.linalg.norm(obs - q, axis=1) <= radius_m]
    near_src = moved[np.linalg.norm(moved - q, axis=1) <= 1.5 * radius_m]
    if len(near_obs) >= 32 and len(near_src) >= 32:
        return apply_transform(_observed_fit(near_obs, near_src), q)
    if use_shape:  # nothing seen here: the completion decides
        near = np.linalg.norm(src - p, axis=1) <= radius_m
        if near.sum() >= 32:
            return apply_transform(similarity_icp(moved[near], shape, init="identity"), q)
    return q


def _pick(estimates: list[np.ndarray], residuals: list[float]) -> np.ndarray:
    """The estimate with the lowest finite local residual, or the coordinate-wise
    median of all of them when none has one."""
    res = np.asarray(residuals, dtype=np.float64)
    if not np.isfinite(res).any():
        return np.median(np.stack(estimates), axis=0)
    return estimates[int(np.nanargmin(res))]


def _local_residual(obs: np.ndarray, q: np.ndarray, surface: cKDTree | None,
                    radius_m: float | None, min_points: int = 20) -> float:
    """Mean distance (m) of the observed points within ``radius_m`` of ``q`` to an
    aligned atlas surface; NaN without a surface or with too few points."""
    if surface is None or radius_m is None or not len(obs):
        return float("nan")
    near = obs[np.linalg.norm(obs - q, axis=1) < radius_m]
    if len(near) < min_points:
        return float("nan")
    return float(surface.query(near)[0].mean())


def atlas_from_spine(spine) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """``(points, landmarks)`` of a :class:`envs.world.anatomy.Spine` for
    :func:`transfer_landmarks` (mesh vertices per level, world metres)."""
    pts = {k: np.asarray(m.vertices, dtype=np.float64) for k, m in spine.meshes.items()}
    return pts, {k: np.asarray(v, dtype=np.float64) for k, v in spine.landmarks.items()}


# ----------------------------------------------------------------- the probe move
def centre_line_offset(T_world_probe, point_m) -> np.ndarray:
    """(3,) ``point_m`` in the probe frame: lateral x, elevation y, depth z (m).

    The distance from the image centre line (the probe z axis) is ``hypot(x, y)``."""
    T = np.asarray(T_world_probe, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise ValueError(f"T_world_probe must be a finite (4, 4) transform, got {T.shape}")
    p = _finite3(point_m, "point_m")
    return T[:3, :3].T @ (p - T[:3, 3])


def contact_for_target(heightmap, target_m, iters: int = 30, tol_m: float = 1e-5
                       ) -> tuple[np.ndarray, float]:
    """Skin point (3,) whose inward normal passes through ``target_m``; its depth (m).

    The robot holds the probe axis along the inward skin normal of the height map,
    so the target lies on the centre line when the probe sits at the skin point
    where the outward normal line from the target leaves the skin. Fixed point:
    cast a line from the target along the normal found at the last skin point and
    intersect it with the skin; normals vary slowly, so it converges in a few steps.

    Raises:
        ValueError: the target is above the skin or the line leaves the body.
    """
    t = _finite3(target_m, "target_m")
    if not heightmap.contains(t[None, :2])[0]:
        raise ValueError(f"target at x={t[0]:.4f}, y={t[1]:.4f} m is not under the back surface")
    s = heightmap.project(t[None])[0]
    if s[2] <= t[2]:
        raise ValueError(f"target z={t[2]:.4f} m is not below the skin (z={s[2]:.4f} m)")
    for _ in range(int(iters)):
        n = heightmap.normal(s[None, :2])[0]
        lam = s[2] - t[2]
        for _ in range(20):  # z(t + lam n) = t_z + lam n_z, Newton-free secant refinement
            p = t + lam * n
            if not heightmap.contains(p[None, :2])[0]:
                raise ValueError(f"the probe axis through the target leaves the body at "
                                 f"x={p[0]:.4f}, y={p[1]:.4f} m")
            gap = heightmap.height(p[None, :2])[0] - p[2]
            lam += gap / max(n[2], 0.2)
            if abs(gap) < 1e-7:
                break
        s_new = heightmap.project((t + lam * n)[None])[0]
        if np.linalg.norm(s_new - s) < tol_m:
            s = s_new
            break
        s = s_new
    return s, float(np.linalg.norm(s - t))


@dataclass
class NavigationResult:
    """The outcome of one move to a target.

    Attributes:
        name: the target's name (or ``"point"``).
        planned_m: (3,) target the move aimed at (world m, e.g. on the completed shape).
        true_m: (3,) true target (world m) or None when unknown.
        skin_point_m: (3,) planned probe contact point (world m).
        T_world_probe: (4, 4) tracked probe pose at the end of the move.
        planned_offset_m, true_offset_m: (3,) target in the final probe frame
            (lateral, elevation, depth; m); ``true_offset_m`` None without ``true_m``.
        planned_error_m, true_error_m: distance (m) from the image centre line.
        force_n: measured axial force at the end (N).
        stopped_reason: the sweep's (None: completed).
        sweep: the :class:`envs.world.robot.Sweep` of the move.
    """

    name: str
    planned_m: np.ndarray
    true_m: np.ndarray | None
    skin_point_m: np.ndarray
    T_world_probe: np.ndarray
    planned_offset_m: np.ndarray
    true_offset_m: np.ndarray | None
    planned_error_m: float
    true_error_m: float | None
    force_n: float
    stopped_reason: str | None
    sweep: object = field(repr=False, default=None)

    def row(self) -> dict:
        """A table row (mm)."""
        return {"target": self.name, "planned_error_mm": 1e3 * self.planned_error_m,
                "true_error_mm": None if self.true_error_m is None else 1e3 * self.true_error_m,
                "depth_mm": 1e3 * float(self.planned_offset_m[2]),
                "force_n": self.force_n, "stopped": self.stopped_reason}


def navigate(sim, target_m, start_m, *, true_target_m=None, name: str = "point",
             orientation: str = "transverse", speed_m_s: float = 0.02, force_n: float = 5.0,
             frame_rate_hz: float = 100.0, corrections: int = 8,
             tolerance_m: float = 2e-4) -> NavigationResult:
    """Slide the probe under force control from ``start_m`` to put ``target_m`` on the
    image centre line, and measure where the (true) target ends up.

    Args:
        sim: :class:`envs.world.robot.RobotSim` over the patient.
        target_m: (3,) world metres of the planned target (below the skin).
        start_m: (3,) world metres where the probe starts (only x, y are used).
        true_target_m: (3,) world metres of the true target, when known.
        name: label of the target in tables.
        orientation: ``"transverse"`` or ``"sagittal"`` image plane.
        speed_m_s, force_n: probe speed along the skin and contact force.
        frame_rate_hz: pose recording rate; the final pose is the last one recorded.
        corrections: at most this many corrective moves when the planned target
            misses the tracked centre line by more than ``tolerance_m`` (the skin
            under 5 N and the controller's settling leave residuals; the aim point is
            shifted to cancel the measured miss through a Broyden secant model of miss
            against shift, closed-loop on the tracked pose only).
        tolerance_m: centre-line miss (m) accepted without a correction.

    Raises:
        ValueError: bad inputs, a target not reachable from the skin, or a move the
            robot cannot make (off the body, out of reach).
    """
    t = _finite3(target_m, "target_m")
    start = _finite3(start_m, "start_m")
    truth = None if true_target_m is None else _finite3(true_target_m, "true_target_m")
    if int(corrections) < 0 or not (np.isfinite(tolerance_m) and tolerance_m > 0):
        raise ValueError(f"corrections must be >= 0 and tolerance_m > 0, got {corrections}, "
                         f"{tolerance_m}")
    aim = t.copy()
    heading = None
    B, last = np.eye(2), None  # secant model: miss change per aim shift (probe x, y)
    for attempt in range(int(corrections) + 1):
        skin, _ = contact_for_target(sim.heightmap, aim)
        if heading is None:
            d = skin[:2] - start[:2]
            heading = d / np.linalg.norm(d) if np.linalg.norm(d) >= 2e-3 else np.array([0.0, 1.0])
        if attempt > 0 or np.linalg.norm(skin[:2] - start[:2]) < 2e-3:
            # Friction and the controller's lag leave the probe short of the end point
            # along the direction it came from: every corrective move (and a move too
            # short for a segment) comes in the same way, so the miss it corrects
            # stays the same.
            start = skin.copy()
            start[:2] -= APPROACH_M * heading
        sweep = _move(sim, start, skin, name, orientation=orientation, speed_m_s=speed_m_s,
                      frame_rate_hz=frame_rate_hz, force_n=force_n)
        T = sweep.T_world_probe[-1]
        off = centre_line_offset(T, t)
        if np.hypot(*off[:2]) <= tolerance_m or attempt == int(corrections):
            break
        miss = np.asarray(off[:2], dtype=np.float64)
        step, B = _secant_step(B, last, miss)
        aim = aim + T[:3, :2] @ step
        last = (step, miss)
    toff = None if truth is None else centre_line_offset(T, truth)
    return NavigationResult(
        name=name, planned_m=t, true_m=truth, skin_point_m=skin, T_world_probe=T,
        planned_offset_m=off, true_offset_m=toff, planned_error_m=float(np.hypot(*off[:2])),
        true_error_m=None if toff is None else float(np.hypot(*toff[:2])),
        force_n=float(sweep.forces[-1]), stopped_reason=sweep.stopped_reason, sweep=sweep)


def _move(sim, start: np.ndarray, end: np.ndarray, name: str, orientation: str, **follow):
    """The force-controlled slide from ``start`` to ``end`` (one straight segment;
    ``follow``: :meth:`envs.world.robot.RobotSim.follow` settings); ValueError when it
    records no pose."""
    traj = Trajectory(np.stack([start, end]), (orientation,), "navigate")
    sweep = sim.follow(traj, **follow)
    if sweep.n_frames == 0:
        raise ValueError(f"the move to {name!r} recorded no pose (stopped: "
                         f"{sweep.stopped_reason})")
    return sweep


def _secant_step(B: np.ndarray, last, miss: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(step, B)``: the aim shift across the beam (probe x, y) that cancels ``miss``,
    and the updated model.

    Under sloping skin a shift moves the centre line at depth by more than itself (the
    probe tilts with the skin normal), so the step comes from a Broyden secant model
    ``B`` of miss change per shift, started at the identity (a full step) and updated
    from the last move's ``(step, miss)`` (``last``; None before the first)."""
    if last is not None:
        step_prev, miss_prev = last
        B = B + np.outer((miss_prev - miss) - B @ step_prev, step_prev) / float(
            step_prev @ step_prev)
    try:
        step = np.linalg.solve(B, miss)
    except np.linalg.LinAlgError:
        step = miss
    if np.linalg.norm(step) > 2.0 * np.linalg.norm(miss):  # a doubtful model: full step
        step, B = miss, np.eye(2)
    return step, B


#: Length (m) of the straight approach of a corrective move.
APPROACH_M = 5e-3

#: Ten clinical targets of the demo's navigation table.
DEFAULT_TARGETS = ("L1-L2 interlaminar", "L2-L3 interlaminar", "L3-L4 interlaminar",
                   "L4-L5 interlaminar", "L3 facet_left", "L3 facet_right", "L4 facet_left",
                   "L4 facet_right", "L2 spinous_tip", "L5 lamina_center")
