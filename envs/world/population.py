"""Named patient populations: how backs and operators vary beyond the base anatomy draw.

:func:`envs.world.anatomy.sample_spine` draws every spine from the base model (sizes,
lordosis, sacral slope: FACTS.md section 4). A :class:`Population` adds, from a random
stream of its own (so a seed keeps its base sizes in every population), what makes a
fixed scan plan fail some of the time (FACTS.md section 8):

- **Scoliosis**: a single lumbar curve (end vertebrae L1 and L5, apex L2, L3 or L4)
  of Cobb angle ``cobb_deg`` in a fraction ``scoliosis_fraction`` of the patients,
  with the vertebrae rotated axially toward the convexity in proportion to their
  lateral deviation (Stokes 1989, J Orthop Res 7:702: vertebral rotation correlates
  most closely with lateral deviation), the apex by ``rotation_per_cobb`` times the
  Cobb angle (Aaro & Dahlborn 1981, Spine 6:567 report apical rotation growing with
  the Cobb angle; the ratio is this model's choice).
- **Body habitus**: the skin-to-lamina depth (log-normal, clipped), which with the
  spinous processes sets the skin-to-flavum depth (FACTS.md sections 4 and 8: 4-5 cm
  on average, 3-8 cm, growing with body-mass index).
- **The operator**: the placement error of the start / end points and the chance
  that the start is palpated one interspace off (Broadbent et al. 2000, Anaesthesia
  55:1122: the marked interspace was correct in 29 % of cases and higher than assumed
  in 51 %).

``"typical"`` is the base model as it was before populations existed (no curve, the
soft-tissue model's own depth draw, 3 mm operator error, the right interspace):
its spines, phantoms and start points are bit-identical to the unnamed ones.
Lordosis (lying, 37 +- 13 deg) and sacral slope (24-55 deg) come from the base draw
in every population.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

import numpy as np

from envs.core.labels import LUMBAR

#: Stream tag of the population draws: np.random.default_rng([seed, STREAM, part]).
STREAM = 24


@dataclass(frozen=True)
class Population:
    """How one population varies (degrees, metres, probabilities).

    Attributes:
        name: the population's name (:data:`POPULATIONS`).
        scoliosis_fraction: fraction of patients with a lumbar curve, in [0, 1].
        cobb_deg: (low, high) of the uniform Cobb angle of a curve (deg).
        apex_levels: the levels the apex is drawn from (uniformly).
        rotation_per_cobb: apical axial rotation per degree of Cobb angle.
        skin_to_lamina_m: None (the soft-tissue model's own draw) or (median, log SD,
            low, high) of the log-normal skin-to-lamina depth (m).
        operator_error_m: std (m) of the operator's placement error per axis.
        interspace_p: probabilities that the start point is palpated one interspace
            caudal, right, one interspace cranial of the intended one (sum 1).
    """

    name: str
    scoliosis_fraction: float = 0.0
    cobb_deg: tuple[float, float] = (10.0, 30.0)
    apex_levels: tuple[str, ...] = ("L2", "L3", "L4")
    rotation_per_cobb: float = 0.3
    skin_to_lamina_m: tuple[float, float, float, float] | None = None
    operator_error_m: float = 0.003
    interspace_p: tuple[float, float, float] = (0.0, 1.0, 0.0)

    def __post_init__(self) -> None:
        if not 0.0 <= self.scoliosis_fraction <= 1.0:
            raise ValueError(f"scoliosis_fraction must be in [0, 1], got "
                             f"{self.scoliosis_fraction}")
        lo, hi = self.cobb_deg
        if not 0.0 <= lo <= hi <= 60.0:
            raise ValueError(f"cobb_deg must be 0 <= low <= high <= 60, got {self.cobb_deg}")
        if not self.apex_levels or not set(self.apex_levels) <= {"L2", "L3", "L4"}:
            raise ValueError(f"apex_levels must be among L2, L3, L4, got {self.apex_levels}")
        if not 0.0 <= self.rotation_per_cobb <= 1.0:
            raise ValueError(f"rotation_per_cobb must be in [0, 1], got "
                             f"{self.rotation_per_cobb}")
        if self.skin_to_lamina_m is not None:
            med, sig, lo_m, hi_m = self.skin_to_lamina_m
            if not (0.0 < lo_m <= med <= hi_m <= 0.12 and 0.0 <= sig <= 1.0):
                raise ValueError(f"skin_to_lamina_m must be (median, log SD, low, high) "
                                 f"with 0 < low <= median <= high <= 0.12 m, got "
                                 f"{self.skin_to_lamina_m}")
        if not (np.isfinite(self.operator_error_m) and 0.0 <= self.operator_error_m <= 0.03):
            raise ValueError(f"operator_error_m must be in [0, 0.03] m, got "
                             f"{self.operator_error_m}")
        p = np.asarray(self.interspace_p, dtype=np.float64)
        if p.shape != (3,) or np.any(p < 0) or abs(p.sum() - 1.0) > 1e-9:
            raise ValueError(f"interspace_p must be 3 probabilities summing to 1, got "
                             f"{self.interspace_p}")

    def rng(self, seed: int, part: int) -> np.random.Generator:
        """The population's own random stream ``part`` for anatomy seed ``seed``."""
        return np.random.default_rng([int(seed), STREAM, int(part)])


POPULATIONS: dict[str, Population] = {
    "typical": Population("typical"),
    # Enriched for what a fixed plan does not survive: a third with a lumbar curve
    # (degenerative lumbar scoliosis reaches tens of percent after 60, FACTS.md
    # section 8; idiopathic 1-3 % of adolescents), the whole 3-8 cm habitus range
    # (median 45 mm to the lamina, about 5.5 cm to the flavum), hand error of 6 mm
    # and Broadbent's palpation error (caudal 20 %, right 29 %, cranial 51 %).
    "varied": Population("varied", scoliosis_fraction=1.0 / 3.0, cobb_deg=(10.0, 30.0),
                         skin_to_lamina_m=(0.045, 0.25, 0.028, 0.085),
                         operator_error_m=0.006, interspace_p=(0.20, 0.29, 0.51)),
}


def get_population(name) -> Population:
    """The :class:`Population` named ``name`` (a Population is returned as is)."""
    if isinstance(name, Population):
        return name
    if name not in POPULATIONS:
        raise ValueError(f"population must be one of {sorted(POPULATIONS)}, got {name!r}")
    return POPULATIONS[name]


def scoliosis_draw(pop: Population, seed: int) -> dict | None:
    """The lumbar curve of anatomy seed ``seed`` in ``pop``, or None (no curve).

    Returns ``{"cobb_deg", "apex", "convex"}`` with ``convex`` ``"left"`` or
    ``"right"`` (the patient's side), or None for a straight spine."""
    if pop.scoliosis_fraction <= 0.0:
        return None
    rng = pop.rng(seed, 0)
    if rng.random() >= pop.scoliosis_fraction:
        return None
    return {"cobb_deg": float(rng.uniform(*pop.cobb_deg)),
            "apex": str(pop.apex_levels[int(rng.integers(len(pop.apex_levels)))]),
            "convex": "left" if rng.random() < 0.5 else "right"}


def scoliosis_segments(curve: dict, rotation_per_cobb: float, spacing_mm: float = 35.0
                       ) -> dict[str, tuple[float, float]]:
    """Segmental (lateral bend, axial rotation) in degrees that ``curve`` adds to each
    lumbar level, relative to the level below it (L5: to the sacrum), in the sign
    convention of :func:`envs.world.anatomy.sample_spine` (a positive bend tilts the
    level's cranial axis toward the patient's left; a positive axial rotation turns
    its posterior side to the right, its body to the left).

    The coronal tilt of the levels runs linearly from +Cobb/2 at L5 through 0 at the
    apex to -Cobb/2 at L1 (for a curve convex to the left), so the end vertebrae L1
    and L5 are tilted by the Cobb angle against each other. Each level's axial
    rotation is proportional to its lateral deviation from the sacral vertical (levels
    ``spacing_mm`` apart), the apex's ``rotation_per_cobb`` x Cobb, toward the
    convexity."""
    cobb = float(curve["cobb_deg"])
    sign = 1.0 if curve["convex"] == "left" else -1.0
    a = LUMBAR.index(curve["apex"])
    idx = np.arange(5, dtype=np.float64)  # 0 = L1 .. 4 = L5
    # absolute tilt (deg): -C/2 at L1, 0 at the apex, +C/2 at L5, linear in between
    tilt = np.where(idx <= a, -0.5 * cobb * (a - idx) / max(a, 1),
                    0.5 * cobb * (idx - a) / max(4 - a, 1))
    # lateral deviation (mm, + = left) from the sacral vertical, integrated upward from
    # the sacrum along the tilted column: largest at the apex, where the tilt is 0
    dev = np.zeros(5)
    below = 0.0
    for k in range(4, -1, -1):
        below += spacing_mm * np.sin(np.deg2rad(0.5 * (tilt[k] + (tilt[k + 1] if k < 4
                                                                  else 0.0))))
        dev[k] = below
    peak = float(np.max(np.abs(dev)))
    rot = rotation_per_cobb * cobb * (np.abs(dev) / peak if peak > 0 else np.zeros(5))
    out = {}
    for k, name in enumerate(LUMBAR):
        below_tilt = 0.0 if k == 4 else tilt[k + 1]
        below_rot = 0.0 if k == 4 else rot[k + 1]
        out[name] = (sign * float(tilt[k] - below_tilt), sign * float(rot[k] - below_rot))
    return out


def habitus_skin_to_lamina_m(pop: Population, seed) -> float | None:
    """The skin-to-lamina depth (m) ``pop`` draws for soft-tissue seed ``seed``, or
    None where the soft-tissue model's own draw stands (``"typical"``, no seed)."""
    if pop.skin_to_lamina_m is None or seed is None:
        return None
    med, sig, lo, hi = pop.skin_to_lamina_m
    return float(np.clip(med * np.exp(sig * pop.rng(seed, 1).standard_normal()), lo, hi))


def interspace_offset(pop: Population, rng: np.random.Generator, key: str | None = None
                      ) -> int:
    """Interspaces (-1 caudal, 0, +1 cranial) by which the operator's palpated start
    point is off; draws nothing from ``rng`` when ``pop`` always palpates right.

    With a patient ``key`` the draw is the patient's as much as the episode's: one
    integer from ``rng`` and the key seed it, so that patients scanned with one reset
    seed are not all palpated the same way."""
    if pop.interspace_p[1] >= 1.0:
        return 0
    if key is not None:
        rng = np.random.default_rng([zlib.crc32(key.encode()), int(rng.integers(2 ** 32))])
    return int(rng.choice([-1, 0, 1], p=np.asarray(pop.interspace_p)))
