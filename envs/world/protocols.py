"""The paper's scan protocols (Linear, U-shape, Zig-Zag) from two operator-set points.

World frame (DESIGN.md), metres: x to the patient's right, y cranial, z up. Each protocol
turns a start and an end point into a :class:`envs.world.robot.Trajectory`; only their x, y
matter (the robot projects every segment straight down onto the skin). "Longitudinal"
segments run along y (the spine), "transverse" ones along x.

The two points span a rectangle on the back; the protocols walk its sides:

- ``linear``: start -> end, one longitudinal segment (T12/L1 interspace to the sacrum).
- ``u_shape``: down the start's side to the end's level, across to the end (the corner
  diagonally opposite the start), back up the other side to the start's level: three
  segments, longitudinal, transverse, longitudinal.
- ``zigzag``: start's side, centre line and end's side in turn, joined by two transverse
  segments, finishing on the end point: five segments, three longitudinal.

The probe is held transverse (array across the body, as the operator placed it) on every
segment unless ``orientation`` says otherwise.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from envs.world.robot import ORIENTATIONS, Trajectory

PROTOCOLS = ("linear", "u_shape", "zigzag")
#: Smallest x and y extent (m) of the rectangle spanned by the two points.
MIN_SPAN_M = 0.005


def _points(start, end, need_lateral: bool) -> tuple[np.ndarray, np.ndarray]:
    s = np.asarray(start, dtype=np.float64).reshape(-1)
    e = np.asarray(end, dtype=np.float64).reshape(-1)
    for name, p in (("start", s), ("end", e)):
        if p.shape != (3,) or not np.isfinite(p).all():
            raise ValueError(f"{name} must be 3 finite world coordinates (m), got {p.tolist()}")
    if abs(e[1] - s[1]) < MIN_SPAN_M:
        raise ValueError(f"start and end must differ along the spine (y) by >= {MIN_SPAN_M} m, "
                         f"got {s[1]:.4f} and {e[1]:.4f}")
    if need_lateral and abs(e[0] - s[0]) < MIN_SPAN_M:
        raise ValueError(f"start and end must lie on opposite sides (x apart by >= "
                         f"{MIN_SPAN_M} m), got x {s[0]:.4f} and {e[0]:.4f}")
    return s, e


def _orientations(orientation: str | Sequence[str], n: int) -> tuple[str, ...]:
    ori = (orientation,) * n if isinstance(orientation, str) else tuple(orientation)
    if len(ori) != n:
        raise ValueError(f"need {n} orientations, got {len(ori)}")
    for o in ori:
        if o not in ORIENTATIONS:
            raise ValueError(f"orientation must be one of {sorted(ORIENTATIONS)}, got {o!r}")
    return ori


def linear(start, end, orientation: str | Sequence[str] = "transverse") -> Trajectory:
    """One longitudinal segment from ``start`` to ``end`` ((3,) world m each)."""
    s, e = _points(start, end, need_lateral=False)
    return Trajectory(np.stack([s, e]), _orientations(orientation, 1), "linear")


def u_shape(start, end, orientation: str | Sequence[str] = "transverse") -> Trajectory:
    """Three segments (longitudinal, transverse, longitudinal) around the rectangle.

    ``start`` is one corner (e.g. over the L1 transverse process), ``end`` the corner
    diagonally opposite (e.g. the L5 transverse process on the other side); the path
    ends on the other side at the start's level.
    """
    s, e = _points(start, end, need_lateral=True)
    pts = np.array([s, [s[0], e[1], s[2]], e, [e[0], s[1], e[2]]])
    return Trajectory(pts, _orientations(orientation, 3), "u_shape")


def zigzag(start, end, orientation: str | Sequence[str] = "transverse") -> Trajectory:
    """Five segments: three longitudinal (start side, centre, end side), two transverse."""
    s, e = _points(start, end, need_lateral=True)
    xm = 0.5 * (s[0] + e[0])
    zm = 0.5 * (s[2] + e[2])
    pts = np.array([s, [s[0], e[1], s[2]], [xm, e[1], zm], [xm, s[1], zm],
                    [e[0], s[1], e[2]], e])
    return Trajectory(pts, _orientations(orientation, 5), "zigzag")


def make(protocol: str, start, end, orientation: str | Sequence[str] = "transverse"
         ) -> Trajectory:
    """The trajectory of ``protocol`` (one of :data:`PROTOCOLS`)."""
    if protocol not in PROTOCOLS:
        raise ValueError(f"protocol must be one of {PROTOCOLS}, got {protocol!r}")
    return {"linear": linear, "u_shape": u_shape, "zigzag": zigzag}[protocol](
        start, end, orientation)


def _landmark(spine, name: str) -> np.ndarray:
    try:
        p = np.asarray(spine.landmarks[name], dtype=np.float64).reshape(3)
    except KeyError:
        raise ValueError(f"spine has no landmark {name!r} (has: "
                         f"{sorted(spine.landmarks)[:12]}...)") from None
    if not np.isfinite(p).all():
        raise ValueError(f"landmark {name!r} is not finite: {p.tolist()}")
    return p


def operator_points(spine, protocol: str, rng: np.random.Generator | int | None = None,
                    error_m: float = 0.003, start_side: str = "left",
                    interspace_offset: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Emulate the operator's two manually set points from the spine's landmarks.

    - ``linear``: start over the T12/L1 interspace on the midline (between the T12 and
      L1 spinous tips; without T12, half the L1-L2 spacing above L1), end over the
      sacrum (``S/crest``).
    - ``u_shape`` / ``zigzag``: start over the L1 transverse-process tip of
      ``start_side`` (``"left"``: the patient's left, world x < 0, the side the robot
      stands on by default; ``"right"``: x > 0), end over the L5 tip on the other side.

    ``interspace_offset`` moves the start one interspace cranial (+1) or caudal (-1)
    of the intended one (the operator palpated the wrong level; see
    :func:`envs.world.population.interspace_offset`): by the spacing of the first two
    levels' spinous tips (linear) or transverse-process tips (u_shape / zigzag).
    Each point gets isotropic Gaussian x-y error of std ``error_m`` (the operator's
    hand); z is the landmark's (the robot projects the points onto the skin).

    Args:
        spine: an :class:`envs.world.anatomy.Spine` with the landmarks named above.
        protocol: one of :data:`PROTOCOLS`.
        rng: generator or seed of the human error.
        error_m: std (m) of the placement error, >= 0.
        start_side: ``"left"`` (x < 0) or ``"right"`` (x > 0), the patient's side.
        interspace_offset: -1, 0 or +1 (interspaces; + cranial).

    Returns:
        ``(start, end)``, two (3,) world points (m).
    """
    if protocol not in PROTOCOLS:
        raise ValueError(f"protocol must be one of {PROTOCOLS}, got {protocol!r}")
    if not (np.isfinite(error_m) and error_m >= 0):
        raise ValueError(f"error_m must be >= 0, got {error_m}")
    if start_side not in ("right", "left"):
        raise ValueError(f"start_side must be 'right' or 'left', got {start_side!r}")
    if interspace_offset not in (-1, 0, 1):
        raise ValueError(f"interspace_offset must be -1, 0 or 1, got {interspace_offset!r}")
    gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    if protocol == "linear":
        l1 = _landmark(spine, "L1/spinous_tip")
        step = l1 - _landmark(spine, "L2/spinous_tip")  # one level, caudal to cranial
        if "T12/spinous_tip" in spine.landmarks:
            start = 0.5 * (l1 + _landmark(spine, "T12/spinous_tip"))
        else:
            start = l1 + 0.5 * step
        end = _landmark(spine, "S/crest")
    else:
        other = "left" if start_side == "right" else "right"
        start = _landmark(spine, f"L1/tp_{start_side}")
        step = start - _landmark(spine, f"L2/tp_{start_side}")
        end = _landmark(spine, f"L5/tp_{other}")
    start, end = start + interspace_offset * step, end.copy()
    start[:2] += gen.normal(0.0, error_m, 2)
    end[:2] += gen.normal(0.0, error_m, 2)
    return start, end
