"""Acoustic properties of the phantom labels (FACTS.md section 5) as lookup tables.

Impedances are in MRayl (10^6 kg m^-2 s^-1), attenuation in dB/cm/MHz (one way), as
the literature quotes them; :func:`property_tables` turns them into per-label arrays
indexed by the uint8 label, which the simulator gathers with one lookup per sample.

Backscatter amplitudes are relative to a perfect reflector (amplitude reflection
coefficient 1). They set how bright each tissue's speckle is next to specular echoes:
a soft tissue-bone interface reflects with amplitude ~0.6, muscle speckle sits about
35-40 dB below it on a clinical display.

Speeds of sound (m/s, 37 C) follow Duck, *Physical Properties of Tissue* (1990),
tables 4.1-4.6, and Mast, ARLO 1 (2000) 37-42: skin 1615, fat 1450-1470 (1460 here),
skeletal muscle 1580 (1547-1592), tendon / ligament 1650 (1630 here, flavum is less
dense), intervertebral disc 1570 (annulus fibrosus, Duck's cartilage 1665 is hyaline),
cerebrospinal fluid 1515, cortical bone 3500 (2800-4000); coupling and phantom gel
1520 (gelatin / agar, Culjat et al., UMB 36 (2010) 861-873). The scanner forms its
image assuming 1540 m/s (:data:`envs.world.us_probe.SPEED_OF_SOUND_M_S`), so slow fat
puts what lies under it deeper than it is.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from envs.core import labels

#: Half-amplitude angle (deg) of the specular lobe of soft-tissue interfaces (fascia,
#: dura, ligament, fat / muscle boundaries). Smooth, planar collagenous sheets are
#: strongly anisotropic reflectors: tendon and ligament echoes fade with a few degrees
#: of beam tilt (the anisotropy artefact of musculoskeletal ultrasound; ex vivo, tendon
#: falls to muscle's echogenicity 2-7 deg off perpendicular: Crass et al., Radiology 167
#: (1988) 499-501), and the walls of the thecal sac, parallel to the beam in a
#: transverse view, do not show on clinical images (only the posterior and anterior
#: complexes do). 20 deg is a modelling choice between that and bone's rough surface.
SOFT_SPECULAR_HALF_ANGLE_DEG = 20.0
#: Bone's cortex is rough at the wavelength: its echo keeps the cos^2 law (-6 dB at 45
#: deg) the simulator had for every interface.
BONE_SPECULAR_HALF_ANGLE_DEG = 45.0


@dataclass(frozen=True)
class Tissue:
    """Acoustic parameters of one tissue class.

    Attributes:
        impedance_mrayl: characteristic acoustic impedance Z (MRayl).
        attenuation_db_cm_mhz: one-way attenuation slope (dB / cm / MHz).
        backscatter: mean scatterer amplitude relative to a perfect reflector.
        scatterer_density: fraction (0, 1] of texture cells that hold a scatterer;
            1 gives fully developed (Rayleigh) speckle, lower values a sparser,
            spottier texture.
        is_bone: True for vertebrae and sacrum (first-hit bone masks).
        speed_m_s: speed of sound (m/s); sets the time of flight through the tissue.
        specular_half_angle_deg: incidence angle (deg) at which the echo amplitude of
            an interface with this tissue falls to half (-6 dB) of its normal-incidence
            value; the echo goes as |cos|^n with n = ln(1/2) / ln(cos of it). 45 (n =
            2, the echo as cos^2) for rough surfaces such as bone; smooth collagenous
            sheets reflect in a narrow lobe (see :data:`SOFT_SPECULAR_HALF_ANGLE_DEG`).
            At an interface the rougher side (the wider lobe) sets the lobe.
    """

    impedance_mrayl: float
    attenuation_db_cm_mhz: float
    backscatter: float
    scatterer_density: float = 1.0
    is_bone: bool = False
    speed_m_s: float = 1540.0
    specular_half_angle_deg: float = SOFT_SPECULAR_HALF_ANGLE_DEG

    def __post_init__(self) -> None:
        if not self.impedance_mrayl > 0:
            raise ValueError(f"impedance_mrayl must be positive, got {self.impedance_mrayl}")
        if not self.attenuation_db_cm_mhz >= 0:
            raise ValueError(
                f"attenuation_db_cm_mhz must be >= 0, got {self.attenuation_db_cm_mhz}")
        if not self.backscatter >= 0:
            raise ValueError(f"backscatter must be >= 0, got {self.backscatter}")
        if not 300.0 <= self.speed_m_s <= 5000.0:
            raise ValueError(f"speed_m_s must be in [300, 5000], got {self.speed_m_s}")
        if not 1.0 <= self.specular_half_angle_deg <= 60.0:
            raise ValueError("specular_half_angle_deg must be in [1, 60], got "
                             f"{self.specular_half_angle_deg}")
        if not 0 < self.scatterer_density <= 1:
            raise ValueError(
                f"scatterer_density must be in (0, 1], got {self.scatterer_density}")


CORTICAL_BONE = Tissue(6.5, 15.0, 0.008, 1.0, is_bone=True, speed_m_s=3500.0,
                       specular_half_angle_deg=BONE_SPECULAR_HALF_ANGLE_DEG)
_MUSCLE = Tissue(1.65, 1.1, 0.0040, 1.0, speed_m_s=1580.0)
_FASCIA = Tissue(1.72, 1.5, 0.0080, 1.0, speed_m_s=1620.0)

#: Label -> tissue. Air gets a large attenuation so nothing beyond an air gap is seen.
TISSUES: dict[int, Tissue] = {
    # Air: the gap under a coupled face is gel, so its time of flight is the gel's.
    labels.AIR: Tissue(0.0004, 1000.0, 0.0, speed_m_s=1520.0),
    # Gel: water-like with added scatterers (a phantom's cellulose or graphite), so
    # that a shadow under bone shows against it.
    labels.GEL: Tissue(1.48, 0.002, 0.0014, 1.0, speed_m_s=1520.0),
    labels.SKIN: Tissue(1.85, 0.35, 0.0080, 1.0, speed_m_s=1615.0),
    labels.FAT: Tissue(1.39, 0.7, 0.0030, 0.25, speed_m_s=1460.0),
    labels.MUSCLE: _MUSCLE,
    labels.DISC: Tissue(1.80, 1.0, 0.0030, 1.0, speed_m_s=1570.0),  # annulus
    # Inside the dura: CSF is water-like (Duck 1990: c 1515 m/s, rho 1007 kg/m3, Z 1.52
    # MRayl, attenuation near water's) with almost no scatterers (anechoic); the
    # nerve roots of the cauda equina give the few sparse echoes left.
    labels.CANAL: Tissue(1.52, 0.05, 0.0003, 0.1, speed_m_s=1515.0),
    labels.LIGAMENT: Tissue(1.85, 1.5, 0.0060, 1.0, speed_m_s=1630.0),  # collagen
    # Thoracolumbar fascia, the intermuscular plane and the septa of the fat: dense
    # collagenous sheets like tendon / aponeurosis, Z ~1.65-1.75 MRayl (Duck 1990,
    # tendon c 1650-1750 m/s), strongly backscattering (a bright line on B-mode,
    # like the dermis): Z 1.72, c 1620 m/s, attenuation as ligament, skin-like
    # backscatter.
    labels.FASCIA: _FASCIA,
    labels.MUSCLE_FASCIA: _FASCIA,
    labels.FAT_SEPTUM: _FASCIA,
    # Perimysium: connective tissue between the fascicles, seen as hyperechoic
    # striations along the fibres. Muscle's impedance and speed (the streaks are
    # thinner than a voxel, so no specular jump of their own) with 2.5x muscle's
    # backscatter amplitude (+8 dB; muscle is brighter along than across its fibres,
    # Topp & O'Brien, J Acoust Soc Am 2000, rat muscle in vitro: backscatter
    # anisotropy of the order of 10 dB; the +8 dB here is a modelling choice).
    labels.MUSCLE_FIBRE: Tissue(1.65, 1.1, 0.0100, 1.0, speed_m_s=1580.0),
    # Ligamentum flavum: elastin-rich ligament, echogenic like the interspinous one.
    labels.FLAVUM: Tissue(1.85, 1.5, 0.0060, 1.0, speed_m_s=1630.0),
    # Epidural fat: as subcutaneous fat (Duck 1990: c 1450-1470 m/s, Z 1.39).
    labels.EPIDURAL_FAT: Tissue(1.39, 0.7, 0.0030, 0.25, speed_m_s=1460.0),
    # Dura mater: dense collagen like ligament (Z 1.80, c 1600 m/s). A membrane of
    # 0.3-0.6 mm: its echo is that of its two interfaces (specular, in the narrow lobe
    # of soft sheets), which makes the posterior and anterior complexes. Its diffuse
    # backscatter is anisotropic like tendon's, falling to the surrounding tissue's
    # within degrees of perpendicular (Crass et al. 1988), so where the beam grazes
    # it (the sac's sides in a transverse view, which clinical images do not show)
    # it is set to the epidural fat's mean backscattered power around it (0.003 at
    # density 0.25: 0.0015 at density 1). With ligament's 0.006 the sac showed as a
    # full bright ring.
    labels.DURA: Tissue(1.80, 1.5, 0.0015, 1.0, speed_m_s=1600.0),
    **{lab: CORTICAL_BONE for lab in labels.BONE_LABELS},
}


def tissue_for(label: int, table: dict[int, Tissue] | None = None) -> Tissue:
    """The tissue of ``label``: listed labels from ``table`` (default :data:`TISSUES`);
    unlisted labels below 19 count as muscle, from 19 up (VerSe vertebrae) as bone."""
    table = TISSUES if table is None else table
    if label in table:
        return table[label]
    return _MUSCLE if label < labels.T12 else CORTICAL_BONE


def property_tables(table: dict[int, Tissue] | None = None) -> dict[str, np.ndarray]:
    """Per-label (256,) arrays: ``impedance_mrayl``, ``attenuation_db_cm_mhz``,
    ``backscatter``, ``scatterer_density``, ``speed_m_s`` (float64) and ``is_bone``
    (bool)."""
    tissues = [tissue_for(lab, table) for lab in range(256)]
    return {
        "impedance_mrayl": np.array([t.impedance_mrayl for t in tissues]),
        "attenuation_db_cm_mhz": np.array([t.attenuation_db_cm_mhz for t in tissues]),
        "backscatter": np.array([t.backscatter for t in tissues]),
        "scatterer_density": np.array([t.scatterer_density for t in tissues]),
        "speed_m_s": np.array([t.speed_m_s for t in tissues]),
        "is_bone": np.array([t.is_bone for t in tissues]),
        "specular_exponent": np.array([specular_exponent(t.specular_half_angle_deg)
                                       for t in tissues]),
    }


def specular_exponent(half_angle_deg: float) -> float:
    """Exponent n of the |cos|^n echo amplitude whose value is 1/2 at ``half_angle_deg``
    (deg; 45 gives 2, the cos^2 law)."""
    if not 0.0 < half_angle_deg < 90.0:
        raise ValueError(f"half_angle_deg must be in (0, 90), got {half_angle_deg}")
    return float(np.log(0.5) / np.log(np.cos(np.deg2rad(half_angle_deg))))


def intensity_reflection(z1_mrayl: np.ndarray | float, z2_mrayl: np.ndarray | float):
    """Normal-incidence intensity reflection coefficient ((Z2 - Z1) / (Z2 + Z1))^2."""
    z1 = np.asarray(z1_mrayl, dtype=np.float64)
    z2 = np.asarray(z2_mrayl, dtype=np.float64)
    return ((z2 - z1) / (z2 + z1)) ** 2
