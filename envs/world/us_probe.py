"""Curvilinear probe geometry: scan lines, the fan image and T_probe_image.

Frames (DESIGN.md): the probe frame has its origin at the centre of the transducer
face, z along the beam into tissue, x along the curved array (lateral), y elevation.
The image plane is the probe's x-z plane (y = 0); image rows are depth, columns are
lateral, and :attr:`CurvilinearProbe.T_probe_image` maps homogeneous image
coordinates ``(col, row, 0, 1)`` to probe-frame metres, so
``T_world_image = T_world_probe @ probe.T_probe_image``. Scan line ``l`` leaves the
array at angle ``line_angles_rad[l]`` from the probe z axis; its samples lie at
``sample_depths_m`` from the array surface, on rays from the centre of curvature
``(0, 0, -radius_m)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

SPEED_OF_SOUND_M_S = 1540.0
FWHM_PER_SIGMA = 2.0 * math.sqrt(2.0 * math.log(2.0))


#: Time-gain compensation an operator sets per kind of phantom (one-way dB/cm/MHz):
#: soft tissue attenuates about 0.9 on average, so a patient gets full compensation; a
#: water-like gel block hardly attenuates, and the same TGC would saturate the deep image.
TGC_PRESETS_DB_CM_MHZ: dict[str, float] = {"patient": 0.9, "nifti": 0.9, "phantom": 0.1}


@dataclass(frozen=True)
class CurvilinearProbe:
    """A curvilinear (convex) array, 5C1-like by default.

    Attributes:
        radius_m: radius of curvature of the array (metres).
        fov_deg: field of view, the angle between the outermost scan lines (degrees).
        depth_m: imaging depth along each scan line from the array surface (metres).
        center_freq_hz: transmit centre frequency (Hz); scales attenuation and sets
            the axial pulse length.
        n_lines: scan lines, evenly spaced in angle across the field of view.
        n_samples: samples per line, evenly spaced in depth over [0, depth_m].
        image_shape: (rows, cols) of the scan-converted image.
        pulse_cycles: transmit pulse length in cycles (axial resolution).
        lateral_fwhm_m: (at the face, at depth_m) lateral beam width (FWHM, metres).
        focal_depth_m: depth of the transmit focus (metres); None: no focus.
        focal_fwhm_m: lateral beam width (FWHM, metres) at the focus; the width is
            linear in depth from the face to the focus and from the focus to depth_m.
        elevation_fwhm_m: pulse-echo elevation beam width (FWHM, metres): a small
            reflector this far across the image plane echoes 6 dB weaker, and the
            speckle decorrelates over about this distance.
        elevation_rays: rays marched per scan line across the elevation beam (odd,
            >= 1): the central one in the image plane and pairs at multiples of half
            the elevation FWHM, each weighted by the beam profile it stands for (bone
            off the image plane echoes and shadows in part).
        side_lobe_db: level (dB re the main lobe) of the lateral side-lobe pedestal,
            about four main-lobe widths wide; None: no side lobes.
        reverberation_db: level (dB re the primary echo) of each interface's first
            reverberation between it and the face, shown at twice its depth; None:
            no reverberation.
        rf_spacing_m: the largest axial sample spacing (metres) at which echoes are
            formed before they are decimated onto the ``n_samples`` of a line.
        tgc_db_cm_mhz: time-gain compensation slope (one-way dB / cm / MHz). None
            (the default) takes the operator's preset for the phantom being imaged,
            :data:`TGC_PRESETS_DB_CM_MHZ`: full compensation of average soft tissue
            for a patient, almost none for a water-like gel block.
        contact_tolerance_m: air allowed between the face and the skin, beyond the
            gap the curved face itself leaves on a flat surface, before a scan line
            counts as uncoupled (the tissue conforms and gel fills the rest).
    """

    radius_m: float = 0.040
    fov_deg: float = 70.0
    depth_m: float = 0.13
    center_freq_hz: float = 3.5e6
    n_lines: int = 128
    n_samples: int = 256
    image_shape: tuple[int, int] = (256, 256)
    pulse_cycles: float = 3.0
    lateral_fwhm_m: tuple[float, float] = (2.5e-3, 4.5e-3)
    focal_depth_m: float | None = 0.06
    focal_fwhm_m: float = 1.5e-3
    elevation_fwhm_m: float = 3.5e-3
    elevation_rays: int = 3
    side_lobe_db: float | None = -35.0
    reverberation_db: float | None = -40.0
    rf_spacing_m: float = 0.25e-3
    tgc_db_cm_mhz: float | None = None
    contact_tolerance_m: float = 2.0e-3

    def __post_init__(self) -> None:
        def positive(name: str) -> None:
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number, got {v!r}")

        for name in ("radius_m", "depth_m", "center_freq_hz", "pulse_cycles",
                     "elevation_fwhm_m", "focal_fwhm_m", "rf_spacing_m"):
            positive(name)
        if self.focal_depth_m is not None:
            positive("focal_depth_m")
            if not self.focal_depth_m < self.depth_m:
                raise ValueError(f"focal_depth_m must be below depth_m ({self.depth_m}), "
                                 f"got {self.focal_depth_m!r}")
        er = self.elevation_rays
        if not (isinstance(er, (int, np.integer)) and er >= 1 and er % 2 == 1):
            raise ValueError(f"elevation_rays must be an odd integer >= 1, got {er!r}")
        for name in ("side_lobe_db", "reverberation_db"):
            v = getattr(self, name)
            if v is not None and not (math.isfinite(v) and v < 0):
                raise ValueError(f"{name} must be a negative number of dB or None, got {v!r}")
        if not (math.isfinite(self.fov_deg) and 0 < self.fov_deg < 180):
            raise ValueError(f"fov_deg must be in (0, 180), got {self.fov_deg!r}")
        for name in ("n_lines", "n_samples"):
            v = getattr(self, name)
            if not (isinstance(v, (int, np.integer)) and v >= 2):
                raise ValueError(f"{name} must be an integer >= 2, got {v!r}")
        shape = tuple(self.image_shape)
        if len(shape) != 2 or not all(isinstance(v, (int, np.integer)) and v >= 2
                                      for v in shape):
            raise ValueError(f"image_shape must be two integers >= 2, got {self.image_shape!r}")
        object.__setattr__(self, "image_shape", (int(shape[0]), int(shape[1])))
        fwhm = tuple(self.lateral_fwhm_m)
        if len(fwhm) != 2 or not all(math.isfinite(v) and v > 0 for v in fwhm):
            raise ValueError(f"lateral_fwhm_m must be two positive numbers, got {fwhm!r}")
        object.__setattr__(self, "lateral_fwhm_m", (float(fwhm[0]), float(fwhm[1])))
        if self.tgc_db_cm_mhz is not None and not (
                math.isfinite(self.tgc_db_cm_mhz) and self.tgc_db_cm_mhz >= 0):
            raise ValueError(f"tgc_db_cm_mhz must be >= 0, got {self.tgc_db_cm_mhz!r}")
        if not (math.isfinite(self.contact_tolerance_m) and self.contact_tolerance_m >= 0):
            raise ValueError(
                f"contact_tolerance_m must be >= 0, got {self.contact_tolerance_m!r}")

    # --- polar geometry -------------------------------------------------------------
    @property
    def half_fov_rad(self) -> float:
        return math.radians(self.fov_deg) / 2.0

    @cached_property
    def line_angles_rad(self) -> np.ndarray:
        """(n_lines,) steering angle of each line from the probe z axis, towards +x."""
        return np.linspace(-self.half_fov_rad, self.half_fov_rad, self.n_lines)

    @cached_property
    def sample_depths_m(self) -> np.ndarray:
        """(n_samples,) depth of each sample along its line from the array surface."""
        return np.linspace(0.0, self.depth_m, self.n_samples)

    @property
    def sample_spacing_m(self) -> float:
        return self.depth_m / (self.n_samples - 1)

    @property
    def line_spacing_rad(self) -> float:
        return 2.0 * self.half_fov_rad / (self.n_lines - 1)

    @property
    def center_of_curvature_m(self) -> np.ndarray:
        """(3,) probe-frame position of the array's centre of curvature."""
        return np.array([0.0, 0.0, -self.radius_m])

    def polar_to_probe(self, line: np.ndarray, sample: np.ndarray) -> np.ndarray:
        """Fractional (line, sample) indices -> (..., 3) probe-frame metres."""
        line, sample = np.broadcast_arrays(np.asarray(line, float), np.asarray(sample, float))
        theta = -self.half_fov_rad + line * self.line_spacing_rad
        r = self.radius_m + sample * self.sample_spacing_m
        return np.stack([r * np.sin(theta), np.zeros_like(r),
                         r * np.cos(theta) - self.radius_m], axis=-1)

    def probe_to_polar(self, points_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(..., 3) probe-frame points (projected onto y = 0) -> fractional
        (line, sample) indices; values outside [0, n-1] lie outside the fan."""
        p = np.asarray(points_m, dtype=np.float64)
        x, zc = p[..., 0], p[..., 2] + self.radius_m
        theta = np.arctan2(x, zc)
        r = np.hypot(x, zc)
        return ((theta + self.half_fov_rad) / self.line_spacing_rad,
                (r - self.radius_m) / self.sample_spacing_m)

    # --- image geometry -------------------------------------------------------------
    @property
    def _fan_top_m(self) -> float:
        """Probe z of the shallowest fan point (the outermost elements)."""
        return self.radius_m * math.cos(self.half_fov_rad) - self.radius_m

    @cached_property
    def pixel_size_m(self) -> float:
        """Edge of the square image pixels (metres): the fan just fits the image."""
        h, w = self.image_shape
        r_max = self.radius_m + self.depth_m
        half_width = r_max * math.sin(self.half_fov_rad)
        return max(2.0 * half_width / (w - 1), (self.depth_m - self._fan_top_m) / (h - 1))

    @cached_property
    def _T_probe_image(self) -> np.ndarray:
        h, w = self.image_shape
        px = self.pixel_size_m
        T = np.zeros((4, 4))
        T[0, 0] = px  # column -> probe x
        T[2, 1] = px  # row -> probe z (depth)
        T[1, 2] = -px  # image normal -> -y keeps the frame right-handed
        T[0, 3] = -0.5 * (w - 1) * px
        T[2, 3] = self._fan_top_m
        T[3, 3] = 1.0
        T.flags.writeable = False
        return T

    @property
    def T_probe_image(self) -> np.ndarray:
        """(4, 4) float64: homogeneous image coordinates (col, row, 0, 1) -> probe metres.

        Pixel (row 0, col 0) is the centre of the top-left pixel; row 0 lies at the
        depth of the outermost elements, the columns are centred on the probe axis.
        """
        return self._T_probe_image.copy()

    def pixel_to_probe(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """(fractional) pixel rows and columns -> (..., 3) probe-frame metres (y = 0)."""
        rows, cols = np.broadcast_arrays(np.asarray(rows, float), np.asarray(cols, float))
        T = self._T_probe_image
        return np.stack([T[0, 0] * cols + T[0, 3], np.zeros_like(rows),
                         T[2, 1] * rows + T[2, 3]], axis=-1)

    @cached_property
    def pixel_polar(self) -> tuple[np.ndarray, np.ndarray]:
        """(H, W) fractional line and sample index of every pixel centre."""
        h, w = self.image_shape
        rows, cols = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
        return self.probe_to_polar(self.pixel_to_probe(rows, cols))

    @cached_property
    def fan_mask(self) -> np.ndarray:
        """(H, W) bool: the pixels inside the scanned sector."""
        line, sample = self.pixel_polar
        eps = 1e-9
        out = ((line >= -eps) & (line <= self.n_lines - 1 + eps)
               & (sample >= -eps) & (sample <= self.n_samples - 1 + eps))
        out.flags.writeable = False
        return out

    @cached_property
    def scan_grid(self) -> np.ndarray:
        """(H, W, 2) float32 ``grid_sample`` grid (align_corners=True) into the
        (n_lines, n_samples) line data: [..., 0] sample axis, [..., 1] line axis."""
        line, sample = self.pixel_polar
        g = np.stack([2.0 * sample / (self.n_samples - 1) - 1.0,
                      2.0 * line / (self.n_lines - 1) - 1.0], axis=-1)
        return g.astype(np.float32)

    # --- beam ---------------------------------------------------------------------
    def lateral_sigma_m(self, depth_m: np.ndarray) -> np.ndarray:
        """Lateral beam standard deviation (metres) at the given depths: the FWHM
        linear from the face to the focus and from the focus to ``depth_m``."""
        near, far = self.lateral_fwhm_m
        d = np.asarray(depth_m, float)
        if self.focal_depth_m is None:
            fwhm = near + (far - near) * d / self.depth_m
        else:
            fwhm = np.interp(d, [0.0, self.focal_depth_m, self.depth_m],
                             [near, self.focal_fwhm_m, far])
        return fwhm / FWHM_PER_SIGMA

    @property
    def rf_oversample(self) -> int:
        """Echo samples formed per line sample: the smallest count that brings the
        spacing to ``rf_spacing_m`` or below."""
        return max(1, math.ceil(self.sample_spacing_m / self.rf_spacing_m - 1e-9))

    @property
    def elevation_sigma_m(self) -> float:
        """Standard deviation (metres) of the pulse-echo elevation profile."""
        return self.elevation_fwhm_m / FWHM_PER_SIGMA

    @cached_property
    def elevation_offsets_m(self) -> tuple[np.ndarray, np.ndarray]:
        """``(offsets, weights)``, each (elevation_rays,): the elevation position
        (metres along probe y; 0 first, then pairs at multiples of half the FWHM) and
        the amplitude weight of each ray, the pulse-echo profile there (Gaussian, 1 on
        the image plane, 1/2 at half the FWHM), normalised to sum 1: a reflector
        struck by one side ray alone echoes by that ray's weight against the
        central one's (-6 dB at half the FWHM), one across the whole beam by 1."""
        k = (self.elevation_rays - 1) // 2
        step = 0.5 * self.elevation_fwhm_m
        pos = np.concatenate([[0.0], *[[i * step, -i * step] for i in range(1, k + 1)]])
        w = np.exp(-0.5 * (pos / self.elevation_sigma_m) ** 2)
        return pos, w / w.sum()

    @property
    def axial_sigma_m(self) -> float:
        """Standard deviation (metres) of the axial pulse envelope (echo round trip)."""
        wavelength = SPEED_OF_SOUND_M_S / self.center_freq_hz
        return 0.5 * self.pulse_cycles * wavelength / FWHM_PER_SIGMA

    @cached_property
    def max_air_gap_m(self) -> np.ndarray:
        """(n_lines,) air allowed before the skin along each line: the gap the curved
        face leaves on a flat skin tangent at the face centre, plus the tolerance."""
        c = np.cos(self.line_angles_rad)
        return self.radius_m * (1.0 / c - 1.0) + self.contact_tolerance_m


def env_probe() -> CurvilinearProbe:
    """The probe of the sweep environment: the default geometry at half the lines and
    samples (64 x 128, scan-converted to 128 x 128 px, 1.0 mm per pixel), fast enough to
    simulate every 2 mm of a sweep. The shipped U-Net is trained on both resolutions."""
    return CurvilinearProbe(n_lines=64, n_samples=128, image_shape=(128, 128))


def probe_pose_looking_down(point_m: np.ndarray, yaw_rad: float = 0.0) -> np.ndarray:
    """(4, 4) T_world_probe of a probe on the back at ``point_m`` beaming straight down.

    At yaw 0 the array runs along world x (a transverse view) with elevation along
    world -y; ``yaw_rad`` turns the probe about world z (pi/2: the array along +y, a
    sagittal view).
    """
    p = np.asarray(point_m, dtype=np.float64).reshape(-1)
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        raise ValueError(f"point_m must be 3 finite numbers, got {point_m!r}")
    if not math.isfinite(yaw_rad):
        raise ValueError(f"yaw_rad must be finite, got {yaw_rad!r}")
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    T = np.eye(4)
    T[:3, :3] = Rz @ np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = p
    return T


def check_poses(T_world_probe: np.ndarray) -> np.ndarray:
    """(4, 4) or (N, 4, 4) poses -> (N, 4, 4) float64; ValueError naming a bad pose
    (wrong shape, NaN/inf, not a proper rotation, bad bottom row)."""
    T = np.asarray(T_world_probe, dtype=np.float64)
    if T.shape == (4, 4):
        T = T[None]
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise ValueError(f"T_world_probe must be (4, 4) or (N, 4, 4), got shape {T.shape}")
    if len(T) == 0:
        return T
    bad = ~np.isfinite(T).all(axis=(1, 2))
    if bad.any():
        raise ValueError(f"T_world_probe has non-finite values (NaN/inf) in pose(s) "
                         f"{np.flatnonzero(bad)[:10].tolist()}")
    R = T[:, :3, :3]
    err = np.abs(R @ R.transpose(0, 2, 1) - np.eye(3)).max(axis=(1, 2))
    det = np.linalg.det(R)
    bad = (err > 1e-4) | (det < 0)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(f"T_world_probe[{i}] rotation is not a proper rotation "
                         f"(|R R^T - I| = {err[i]:.2e}, det = {det[i]:.3f})")
    if np.abs(T[:, 3] - [0.0, 0.0, 0.0, 1.0]).max() > 1e-9:
        raise ValueError("T_world_probe bottom row must be [0, 0, 0, 1]")
    return T


def line_geometry(T: np.ndarray, probe: CurvilinearProbe):
    """Scan-line geometry of poses T (N, 4, 4): sample (n, l, s) lies at world
    ``A[n] + r[s] * U[n, l]`` with A (N, 3) the centre of curvature, U (N, L, 3) unit
    line directions and r (S,) radii from the centre of curvature (metres)."""
    R = T[:, :3, :3]
    A = T[:, :3, 3] + R @ probe.center_of_curvature_m
    th = probe.line_angles_rad
    u = np.stack([np.sin(th), np.zeros_like(th), np.cos(th)], axis=1)
    return A, np.einsum("nij,lj->nli", R, u), probe.radius_m + probe.sample_depths_m


def line_points_world(T_world_probe: np.ndarray,
                      probe: CurvilinearProbe | None = None) -> np.ndarray:
    """(N, n_lines, n_samples, 3) world metres of the samples the simulator marches."""
    probe = CurvilinearProbe() if probe is None else probe
    A, U, r = line_geometry(check_poses(T_world_probe), probe)
    return A[:, None, None, :] + r[None, None, :, None] * U[:, :, None, :]
