"""Batched, physics-based B-mode simulation from label volumes, with true bone masks.

The probe geometry (:class:`CurvilinearProbe`, :func:`probe_pose_looking_down`) lives
in :mod:`envs.world.us_probe` and is re-exported here. Frames (DESIGN.md): probe z along
the beam, x along the array, y elevation; the image plane is the probe's x-z plane
and ``T_world_image = T_world_probe @ probe.T_probe_image``.

The simulator (:func:`simulate_bmode`) marches every scan line of every frame through
the label volume at once (one gather), looks the tissue properties up per sample, and
builds the echo signal line by line:

* time of flight: each tissue's speed of sound sets how long the pulse takes through
  it, and the scanner shows an echo at the depth that time gives at 1540 m/s, so a
  line's samples are taken at true positions that keep the displayed depth uniform
  (slow fat puts what lies under it deeper);
* specular reflection at each label interface from the impedance jump, weighted by
  |cos|^n of the angle between the beam and the surface normal (normals from a Sobel
  stencil on the impedance field, evaluated only at interfaces): n = 2 for bone's
  rough surface, a narrow lobe for smooth soft-tissue sheets (the rougher side of an
  interface sets it; :attr:`envs.world.acoustics.Tissue.specular_half_angle_deg`), and
  no angle at the skin under the face, which conforms to it; each interface is
  located to a fraction of a sample by bisection on the volume;
* the elevation beam: besides the ray in the image plane, ``probe.elevation_rays - 1``
  rays across it, each weighted by the pulse-echo elevation profile at its offset
  (:attr:`CurvilinearProbe.elevation_offsets_m`), find their first bone; bone off the
  image plane echoes at its own depth with its weight and shadows that part of the
  beam (partial shadows at bone edges);
* round-trip transmission loss and frequency-dependent attenuation carried down the
  line (a cumulative sum in the log domain), so bone casts a real shadow, followed by
  time-gain compensation;
* speckle from a world-fixed scatterer texture (:mod:`envs.world.speckle`);
* echoes formed with the analytic axial pulse at ``probe.rf_spacing_m`` or finer and
  decimated (averaged) onto the line samples; speckle through the same pulse at the
  line sampling (its statistics do not depend on where the samples fall);
* the lateral beam, focused (its width shrinks to ``probe.focal_fwhm_m`` at
  ``probe.focal_depth_m``), with a side-lobe pedestal around strong echoes, and each
  interface's first reverberation between it and the face at twice its depth;
* receiver noise (amplified by the TGC with depth) over a depth-independent clutter
  floor (reverberation and off-axis scattering), so shadows are dark but not black;
* envelope, log compression to a set dynamic range, bilinear scan conversion to the
  fan image, uint8.

True bone masks mark the first bone surface each scan line reaches in the image plane
(1.5 mm thick by default), where its echo shows: the echo of that surface alone (its
reflection, incidence and the round trip down to it) within ``mask_min_db`` of the
display top; scan-converted like the image, at the depth the image shows it.

Coupling: air between the face and the skin counts as gel up to the gap the curved
face leaves on a flat skin (plus ``contact_tolerance_m``); a line with more air is
uncoupled and dark, air further down blocks the line. A frame with fewer than
``min_coupled_fraction`` coupled lines is out of contact: black, empty mask, flagged.

Simplifications: labels are read by nearest voxel; soft-tissue interfaces and speckle
come from the image plane (the speckle texture carries the elevation blur); no
refraction, no diffuse scattering from the bone surface.
The label volume is cached between calls by identity of ``phantom.labels``, so edit
a phantom by building a new one, not in place.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import torch

from envs.core import labels as lab
from envs.world.acoustics import Tissue, property_tables
from envs.world.phantom import Phantom
from envs.world.speckle import (
    CELL_OFFSET,
    SpeckleTexture,
    elevation_alignment,
    noise_offsets,
    receiver_noise,
)
from envs.world.us_lines import (
    axial_speckle,
    elevation_gain,
    form_echoes,
    scan_convert,
    scan_convert_u8,
    scan_plan,
    side_gain,
    side_lobes,
)
from envs.world.us_march import (
    Volume,
    incidence_cos,
    march_shown,
    prepared_volume,
    refine_boundary,
    side_echoes,
)
from envs.world.us_probe import (
    FWHM_PER_SIGMA,
    SPEED_OF_SOUND_M_S,
    TGC_PRESETS_DB_CM_MHZ,
    CurvilinearProbe,
    check_poses,
    env_probe,
    line_geometry,
    line_points_world,
    probe_pose_looking_down,
)

__all__ = ["BModeResult", "CurvilinearProbe", "env_probe", "line_points_world",
           "probe_pose_looking_down", "simulate_bmode"]

#: Version of the simulated images and masks: training caches of frames, clouds and
#: scans made with the simulator are keyed on it, so a change of the physics that
#: alters what it produces must bump it. 2: elevation rays, time of flight, RF echo
#: formation, side lobes, reverberation, clutter, visibility-gated masks. 3: the narrow
#: specular lobe of soft-tissue interfaces, no incidence angle at the skin under the face.
#: 4: the dura's diffuse backscatter as the epidural fat's (the thecal sac no ring).
SIMULATOR_VERSION = 4

#: Fractional-position bins of the decimated pulse table (1/128 sample: micrometres).
PULSE_BINS = 128

#: Amplitude at the top of the displayed dynamic range (a soft tissue-bone interface
#: at normal incidence reflects with amplitude ~0.6 and saturates).
REFERENCE_AMPLITUDE = 0.25


@dataclass
class BModeResult:
    """Simulated frames.

    Attributes:
        images: (N, H, W) uint8 B-mode images; 0 outside the fan and for frames out of
            contact.
        bone_masks: (N, H, W) bool, the first bone surface each scan line reaches.
        in_contact: (N,) bool, enough scan lines coupled into the skin.
        T_world_image: (N, 4, 4) float64, ``T_world_probe @ probe.T_probe_image``.
        bone_depth_m: (N, n_lines) float32 depth along each line of its first bone
            hit (metres from the array surface), NaN where the line reaches no bone.
        envelope: (N, H, W) float32 scan-converted envelope (linear amplitude, after
            TGC, before log compression), when asked for.
        envelope_lines: (N, n_lines, n_samples) float32 envelope on the scan lines,
            when asked for.
        echo_rf_lines: (N, n_lines, n_samples * probe.rf_oversample) float32 the
            specular echoes (with their reverberations) of each line at the RF
            spacing, before the decimation onto the samples and before the lateral
            beam: the axial pulse as formed, when asked for.
    """

    images: np.ndarray
    bone_masks: np.ndarray
    in_contact: np.ndarray
    T_world_image: np.ndarray
    bone_depth_m: np.ndarray
    envelope: np.ndarray | None = None
    envelope_lines: np.ndarray | None = None
    echo_rf_lines: np.ndarray | None = None


# --- prepared inputs (cached: a sweep calls the simulator many times) -----------------
class _Tables:
    """Per-label property lookups and per-probe kernels on a device."""

    def __init__(self, probe: CurvilinearProbe, tissues: dict[int, Tissue] | None,
                 device: torch.device):
        t = property_tables(tissues)
        f32 = dict(dtype=torch.float32, device=device)
        f_mhz = probe.center_freq_hz * 1e-6
        ds_cm = probe.sample_spacing_m * 100.0
        neper = math.log(10.0) / 20.0
        # Round-trip amplitude loss per sample (nepers); TGC adds a constant per sample.
        loss = 2.0 * t["attenuation_db_cm_mhz"] * f_mhz * ds_cm * neper
        self.tgc_step = 2.0 * probe.tgc_db_cm_mhz * f_mhz * ds_cm * neper
        self.neg_loss = torch.tensor(self.tgc_step - loss, **f32)
        self.air_loss = float(loss[lab.AIR])
        # Scatterer power |z|^2 of the texture is Exp(1): keeping |z|^2 > -ln(density)
        # keeps that fraction, with mean power (1 - ln density); rescale to 1.
        density = np.clip(t["scatterer_density"], 1e-6, 1.0)
        threshold = -np.log(density)
        scale = 1.0 / np.sqrt(density * (1.0 + threshold))
        threshold[density >= 1.0] = -1.0  # keep every scatterer
        self.backscatter = torch.tensor(t["backscatter"] * scale, **f32)
        self.threshold = torch.tensor(threshold, **f32)
        self.impedance = torch.tensor(t["impedance_mrayl"], **f32)
        self.is_bone = torch.tensor(t["is_bone"], device=device)
        self.specular_exponent = torch.tensor(t["specular_exponent"], **f32)
        # Time of flight: displayed samples per true sample of each tissue.
        self.slowness = torch.tensor(SPEED_OF_SOUND_M_S / t["speed_m_s"], **f32)
        self.muscle_step = float(self.tgc_step - loss[lab.MUSCLE])
        # Enough true samples that the deepest displayed one is reached through fast
        # tissue (bone's 3500 m/s beyond a shadow does not matter: clamped).
        self.n_march = probe.n_samples + int(math.ceil(0.06 * probe.n_samples)) + 2
        self.radii_march = torch.tensor(
            probe.radius_m + probe.sample_spacing_m * np.arange(self.n_march), **f32)
        # Elevation rays: offsets (m) and amplitude weights, the image plane first.
        off, wts = probe.elevation_offsets_m
        self.w0 = float(wts[0])
        self.side_offsets = off[1:]
        self.side_weights = torch.tensor(wts[1:], **f32)
        # Echo formation at the RF spacing, decimated onto the samples: the pulse
        # (peak 1) at q sub-positions per sample, averaged.
        q = probe.rf_oversample
        self.rf_q = q
        self.pulse_sigma = probe.axial_sigma_m / probe.sample_spacing_m  # samples
        self.pulse_half = int(math.ceil(3.0 * self.pulse_sigma + 0.5))
        self.rf_sub = torch.tensor((np.arange(q) + 0.5) / q - 0.5, **f32)
        # The decimated pulse by the echo's fractional position (PULSE_BINS bins):
        # row f, tap j is the average over the sub-positions of the pulse at
        # j - (f + 0.5) / PULSE_BINS from the echo.
        taps = np.arange(-self.pulse_half, self.pulse_half + 2)
        frac = (np.arange(PULSE_BINS) + 0.5) / PULSE_BINS
        u = taps[None, :, None] - frac[:, None, None] + self.rf_sub.cpu().numpy()[None, None]
        self.pulse_lut = torch.tensor(np.exp(-0.5 * (u / self.pulse_sigma) ** 2).mean(-1),
                                      **f32)
        self.bisect_steps = int(math.ceil(math.log2(2 * q)))
        self.reverb = (0.0 if probe.reverberation_db is None
                       else 10.0 ** (probe.reverberation_db / 20.0))
        self.side_lobe = (0.0 if probe.side_lobe_db is None
                          else 10.0 ** (probe.side_lobe_db / 20.0))
        d_f = probe.focal_depth_m if probe.focal_depth_m is not None else 0.5 * probe.depth_m
        arc_f = (probe.radius_m + d_f) * probe.line_spacing_rad
        fwhm_f = float(FWHM_PER_SIGMA * probe.lateral_sigma_m(np.array([d_f]))[0])
        self.side_lobe_half = max(1, int(round(4.0 * fwhm_f / arc_f)))
        self.depths = torch.tensor(probe.sample_depths_m, **f32)
        gap = np.floor(probe.max_air_gap_m / probe.sample_spacing_m)
        self.max_gap_samples = torch.tensor(gap, dtype=torch.int64, device=device)

        sig_ax = max(probe.axial_sigma_m / probe.sample_spacing_m, 0.5)
        ha = int(math.ceil(3.0 * sig_ax))
        ka = np.exp(-0.5 * (np.arange(-ha, ha + 1) / sig_ax) ** 2)  # peak 1: pulse echo
        self.axial = [(int(k), float(v)) for k, v in zip(range(-ha, ha + 1), ka, strict=True)
                      if k != 0 and v > 1e-3]

        d = probe.sample_depths_m
        arc = (probe.radius_m + d) * probe.line_spacing_rad  # line spacing (m) by depth
        sig_l = np.maximum(probe.lateral_sigma_m(d) / arc, 0.3)
        hl = int(min(math.ceil(2.0 * sig_l.max()), probe.n_lines - 1))  # tails < 2 %
        taps = np.arange(-hl, hl + 1)[:, None]
        kl = np.exp(-0.5 * (taps / sig_l[None, :]) ** 2)
        kl /= kl.sum(0, keepdims=True)  # sum 1: an extended reflector keeps its amplitude
        edge = np.zeros((probe.n_lines, probe.n_samples))
        for i, t_ in enumerate(range(-hl, hl + 1)):
            lo, hi = max(0, -t_), min(probe.n_lines, probe.n_lines - t_)
            edge[lo:hi] += kl[i]
        self.lateral = torch.tensor(kl, **f32)
        self.lateral_edge = torch.tensor(1.0 / edge, **f32)
        self.lateral_half = hl

        self.fan = torch.from_numpy(probe.fan_mask.copy()).to(device)
        self.scan_plan = scan_plan(probe.scan_grid, probe.fan_mask, probe.n_lines,
                                   probe.n_samples, device)
        # Nearest line sample of every pixel; pixels off the fan read slot L * S.
        line, sample = probe.pixel_polar
        near = (np.rint(line).clip(0, probe.n_lines - 1) * probe.n_samples
                + np.rint(sample).clip(0, probe.n_samples - 1)).reshape(-1)
        near[~probe.fan_mask.reshape(-1)] = probe.n_lines * probe.n_samples
        self.nearest = torch.from_numpy(near.astype(np.int64)).to(device)
        # Host copies for the bone masks (integer work on small arrays).
        self.is_bone_np = self.is_bone.cpu().numpy()
        self.depths_np = self.depths.cpu().numpy()
        self.max_gap_np = self.max_gap_samples.cpu().numpy()
        self.nearest_np = self.nearest.cpu().numpy()


_TABLES: dict[tuple, _Tables] = {}


def _tables(probe: CurvilinearProbe, tissues: dict[int, Tissue] | None,
            device: torch.device) -> _Tables:
    if tissues is not None:
        return _Tables(probe, tissues, device)
    key = (probe, str(device))
    if key not in _TABLES:
        if len(_TABLES) > 8:
            _TABLES.clear()
        _TABLES[key] = _Tables(probe, None, device)
    return _TABLES[key]


#: Echo amplitudes below this (80 dB under the display reference) are never visible,
#: so their incidence angle is not worth a stencil.
_VISIBLE_ECHO = 1e-4 * REFERENCE_AMPLITUDE


def _resolve_device(device: torch.device | str | None) -> torch.device:
    if device is None:
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


def simulate_bmode(phantom: Phantom, T_world_probe: np.ndarray,
                   probe: CurvilinearProbe | None = None, *, seed: int = 0,
                   gain_db: float = 0.0, dynamic_range_db: float = 60.0,
                   device: torch.device | str | None = None,
                   return_envelope: bool = False, bone_thickness_m: float = 1.5e-3,
                   min_coupled_fraction: float = 0.5,
                   tissues: dict[int, Tissue] | None = None,
                   noise_db: float | None = -55.0, clutter_db: float | None = -58.0,
                   mask_min_db: float = -30.0,
                   chunk_frames: int = 8, pixels: bool = True) -> BModeResult:
    """Simulate B-mode frames of ``phantom`` at one or many probe poses.

    Args:
        phantom: label volume (world frame, metres).
        T_world_probe: (4, 4) or (N, 4, 4) probe poses (probe frame in world).
        probe: probe geometry; a default :class:`CurvilinearProbe` when None.
        seed: seed of the world-fixed scatterer texture; the same seed gives the same
            speckle for the same tissue, so the output is deterministic. A new seed
            builds a new texture (about 0.25 s; the last few are cached).
        gain_db: overall display gain (dB) added before log compression.
        dynamic_range_db: displayed dynamic range (dB) mapped onto 0..255.
        device: torch device; CUDA when available, else CPU, when None.
        return_envelope: also return the envelope before log compression.
        bone_thickness_m: thickness of the true bone mask below the first bone hit.
        min_coupled_fraction: fraction of coupled scan lines for ``in_contact``.
        tissues: label -> :class:`envs.world.acoustics.Tissue` overrides of the default table.
        noise_db: receiver noise level (dB re the top of the display) at the deepest
            sample; the TGC scales it with depth, so it shows deep in shadows. The
            noise differs between poses and is fixed for a pose and seed. None: off.
        clutter_db: level (dB re the top of the display) of a depth-independent
            clutter floor under the receiver noise: diffuse reverberation and
            off-axis scattering that keep shadows from reading as pure black. None: off.
        mask_min_db: a line's first bone surface enters the true mask when its own
            echo (reflection, incidence, round trip; before the display gain) is within
            this many dB of the top of the display (-30: about 6 dB over muscle
            speckle); fainter bone, e.g. struck at a grazing angle, is left out.
        chunk_frames: frames processed together (bounds memory, keeps caches warm).
        pixels: False skips the B-mode pixels (speckle, echoes, PSF, noise, log
            compression): ``images`` come back black while the masks, contact flags
            and bone depths are the same as with True, at a fraction of the cost (for
            consumers of the true masks only, e.g. oracle perception).

    Returns:
        :class:`BModeResult`; frames out of contact are black with empty masks.
    """
    if not isinstance(phantom, Phantom):
        raise ValueError(f"phantom must be an envs.world.phantom.Phantom, got {type(phantom)}")
    probe = _resolve_probe(probe, phantom.kind)
    T = check_poses(T_world_probe)
    _check_arguments(gain_db, dynamic_range_db, bone_thickness_m, noise_db,
                     min_coupled_fraction, chunk_frames, return_envelope, pixels)
    for name, v in (("clutter_db", -100.0 if clutter_db is None else clutter_db),
                    ("mask_min_db", mask_min_db)):
        if not math.isfinite(v):
            raise ValueError(f"{name} must be finite, got {v!r}")
    dev = _resolve_device(device)
    vol = prepared_volume(phantom, dev)
    tab = _tables(probe, tissues, dev)
    texture = SpeckleTexture(seed=int(seed),
                             elevation_sigma_m=probe.elevation_fwhm_m / FWHM_PER_SIGMA)
    tex = texture.table(dev)

    n = len(T)
    h, w = probe.image_shape
    images = np.zeros((n, h, w), np.uint8)
    masks = np.zeros((n, h, w), bool)
    contact = np.zeros(n, bool)
    depth = np.full((n, probe.n_lines), np.nan, np.float32)
    env_img = np.zeros((n, h, w), np.float32) if return_envelope else None
    env_lines = (np.zeros((n, probe.n_lines, probe.n_samples), np.float32)
                 if return_envelope else None)
    rf_lines = (np.zeros((n, probe.n_lines, probe.n_samples * probe.rf_oversample),
                         np.float32) if return_envelope else None)
    mask_min = REFERENCE_AMPLITUDE * 10.0 ** (mask_min_db / 20.0)
    nthick = max(1, int(round(bone_thickness_m / probe.sample_spacing_m)))
    noise_amp = (None if (noise_db is None and clutter_db is None) or not pixels
                 else _noise_amplitude(probe, tab, noise_db, clutter_db, dev))
    with torch.no_grad():
        for a in range(0, n, int(chunk_frames)):
            b = min(n, a + int(chunk_frames))
            out = _simulate_chunk(vol, probe, tab, texture, tex, T[a:b], gain_db,
                                  dynamic_range_db, return_envelope, nthick,
                                  min_coupled_fraction, noise_amp, int(seed), pixels,
                                  mask_min)
            masks[a:b], depth[a:b], contact[a:b] = out[1:4]
            if pixels:
                images[a:b] = out[0]
            if return_envelope:
                env_img[a:b], env_lines[a:b], rf_lines[a:b] = out[4], out[5], out[6]
    T_world_image = T @ probe.T_probe_image
    return BModeResult(images, masks, contact, T_world_image, depth, env_img, env_lines,
                       rf_lines)


def _resolve_probe(probe: CurvilinearProbe | None, kind: str) -> CurvilinearProbe:
    """``probe`` (a default one when None) with the TGC preset of the phantom ``kind``
    when it sets none."""
    probe = CurvilinearProbe() if probe is None else probe
    if not isinstance(probe, CurvilinearProbe):
        raise ValueError(f"probe must be a CurvilinearProbe, got {type(probe)}")
    if probe.tgc_db_cm_mhz is None:
        preset = TGC_PRESETS_DB_CM_MHZ.get(kind, TGC_PRESETS_DB_CM_MHZ["patient"])
        probe = dataclasses.replace(probe, tgc_db_cm_mhz=preset)
    return probe


def _check_arguments(gain_db: float, dynamic_range_db: float, bone_thickness_m: float,
                     noise_db: float | None, min_coupled_fraction: float, chunk_frames: int,
                     return_envelope: bool, pixels: bool) -> None:
    """Raise ValueError for a bad argument of :func:`simulate_bmode` (dB, metres)."""
    for name, v in (("gain_db", gain_db), ("dynamic_range_db", dynamic_range_db),
                    ("bone_thickness_m", bone_thickness_m),
                    ("noise_db", -100.0 if noise_db is None else noise_db)):
        if not math.isfinite(v):
            raise ValueError(f"{name} must be finite, got {v!r}")
    if dynamic_range_db <= 0:
        raise ValueError(f"dynamic_range_db must be positive, got {dynamic_range_db!r}")
    if bone_thickness_m <= 0:
        raise ValueError(f"bone_thickness_m must be positive, got {bone_thickness_m!r}")
    if not 0 <= min_coupled_fraction <= 1:
        raise ValueError(f"min_coupled_fraction must be in [0, 1], got {min_coupled_fraction!r}")
    if int(chunk_frames) < 1:
        raise ValueError(f"chunk_frames must be >= 1, got {chunk_frames!r}")
    if return_envelope and not pixels:
        raise ValueError("return_envelope needs pixels=True")


def _noise_amplitude(probe: CurvilinearProbe, tab: _Tables, noise_db: float | None,
                     clutter_db: float | None, dev: torch.device) -> torch.Tensor:
    """(L * S,) float32 noise amplitude (linear, as displayed) per line sample: the
    receiver noise, flat before the TGC, so that after it it reaches ``noise_db`` (dB
    re :data:`REFERENCE_AMPLITUDE`, the display top) at the deepest sample, added in
    power to a clutter floor at ``clutter_db`` at every depth (None: either off)."""
    s_idx = torch.arange(probe.n_samples, dtype=torch.float32, device=dev)
    power = torch.zeros_like(s_idx)
    if noise_db is not None:
        power += (REFERENCE_AMPLITUDE * 10.0 ** (noise_db / 20.0)
                  * torch.exp(tab.tgc_step * (s_idx - (probe.n_samples - 1)))).square()
    if clutter_db is not None:
        power += (REFERENCE_AMPLITUDE * 10.0 ** (clutter_db / 20.0)) ** 2
    return power.sqrt_().repeat(probe.n_lines)


@dataclass
class _Lines:
    """The scan lines of a chunk of B frames (L lines of S samples) marched through the
    label volume. Sample (b, l, s) is shown at depth ``s * sample_spacing_m``; the
    pulse reaches it at world ``A[b] + r[b, l, s] * U[b, l]`` (the time of flight
    through each tissue sets ``r``).

    Attributes:
        A: (B, 3) float64 world centre of curvature of each frame (metres).
        U: (B, L, 3) float64 unit line directions (world).
        r: (B, L, S) float32 true radius of each sample from the centre of curvature
            (metres).
        Ai: (B, 3) float32 ``A`` in voxel coordinates, plus 0.5 so truncation rounds.
        Ui: (B, L, 3) float32 ``U`` in voxels per metre.
        labels: (B, L, S) uint8 label of each sample (nearest voxel).
        labels_i: ``labels`` as int32, the index into the property tables.
        shown: (B, L, n_march) float32 displayed sample position of each of the true
            samples the march took (at ``tab.radii_march``), for rays beside the line.
    """

    A: np.ndarray
    U: np.ndarray
    r: torch.Tensor
    Ai: torch.Tensor
    Ui: torch.Tensor
    labels: torch.Tensor
    labels_i: torch.Tensor
    shown: torch.Tensor


@dataclass
class _Interfaces:
    """The label changes along the lines of a chunk and the coupling they decide.

    Interface k lies between samples ``si[k] - 1`` and ``si[k]`` of line ``li[k]`` of
    frame ``bi[k]``; per-line arrays are indexed by ``line_id = b * L + l``.

    Attributes:
        bi, li, si: (K,) int64 frame, line and sample (the first of the new label).
        line_id: (K,) int64 ``bi * L + li``.
        after, before: (K,) int32 labels at ``si`` and ``si - 1``.
        lab0: (B * L,) int32 label of each line's first sample.
        first: (B * L,) int64 first tissue sample of each line: 0 when the line starts
            in tissue, else where it leaves the air (S when it never does).
        coupled: (B * L,) bool, the line enters tissue within the gel allowance of the
            face's air gap (``tab.max_gap_samples``).
        in_contact: (B,) bool, at least ``min_coupled`` of the frame's lines coupled.
    """

    bi: torch.Tensor
    li: torch.Tensor
    si: torch.Tensor
    line_id: torch.Tensor
    after: torch.Tensor
    before: torch.Tensor
    lab0: torch.Tensor
    first: torch.Tensor
    coupled: torch.Tensor
    in_contact: torch.Tensor


def _march_lines(vol: Volume, probe: CurvilinearProbe, tab: _Tables,
                 T: np.ndarray) -> _Lines:
    """Ray march: the label of every sample of every scan line of the (B, 4, 4) probe
    poses ``T`` (world, metres), by nearest voxel, in one gather at uniform true
    radii, then resampled so that the displayed samples are uniform in time of flight
    (each true sample advances the display by ``tab.slowness`` of its tissue)."""
    f32 = dict(dtype=torch.float32, device=vol.flat.device)
    A, U, _ = line_geometry(T, probe)
    # Labels by nearest voxel: +0.5 so truncation rounds (after clamping at 0).
    Ai = torch.tensor((A - vol.origin_m) / vol.spacing_m + 0.5, **f32)
    Ui = torch.tensor(U / vol.spacing_m, **f32)
    labels, x, shown = march_shown(vol, tab.slowness, Ai, Ui, tab.radii_march,
                                   probe.n_samples)
    r = x.mul_(probe.sample_spacing_m).add_(probe.radius_m)
    return _Lines(A, U, r, Ai, Ui, labels, labels.to(torch.int32), shown)


def _find_interfaces(lines: _Lines, tab: _Tables, min_coupled: float) -> _Interfaces:
    """Interfaces (label changes) along the lines and the coupling into the skin.

    Interfaces carry all the sparse work: reflection, transmission, coupling, first
    bone and first air along each line. A line is coupled when it leaves the air
    within ``tab.max_gap_samples`` samples (the gap the curved face leaves on a flat
    skin); a frame is in contact when a fraction >= ``min_coupled`` of its lines is.
    """
    B, L, S = lines.labels.shape
    labels_i = lines.labels_i
    bi, li, si = torch.nonzero(lines.labels[..., 1:] != lines.labels[..., :-1]).unbind(1)
    si = si + 1
    line_id = bi * L + li
    after = labels_i[bi, li, si]
    before = labels_i[bi, li, si - 1]
    lab0 = labels_i[..., 0].reshape(-1)
    air_first = _first_per_line(line_id[before == lab.AIR], si[before == lab.AIR], B * L, S)
    first = torch.where(lab0 != lab.AIR, torch.zeros_like(air_first), air_first)
    coupled = (first < S) & (first <= tab.max_gap_samples.repeat(B))
    in_contact = _in_contact(coupled.view(B, L), min_coupled)
    return _Interfaces(bi, li, si, line_id, after, before, lab0, first, coupled, in_contact)


def _first_true(mask: np.ndarray) -> np.ndarray:
    """(R,) int64 index of the first True of each row of ``mask`` (R, S) bool, S where
    a row has none."""
    idx = mask.argmax(-1)  # the first maximum
    return np.where(mask[np.arange(len(mask)), idx], idx, mask.shape[-1])


def _line_hits(tab: _Tables, labels: np.ndarray) -> tuple[np.ndarray, ...]:
    """Per line of a chunk's (B, L, S) uint8 line labels, each (B * L,): ``(coupled,
    fb, fa)``: coupled into the skin as in :func:`_find_interfaces` (its first tissue
    sample, the first non-air one, within ``tab.max_gap_samples``), the first bone
    sample (0 when it starts in bone, S when it reaches none) and the first air sample
    below the first tissue sample (S when none). Each is where the label changes, so
    these are the interfaces' firsts, found without the interface list."""
    B, L, S = labels.shape
    lines = labels.reshape(B * L, S)
    first = _first_true(lines != lab.AIR)
    coupled = (first < S) & (first <= np.tile(tab.max_gap_np, B))
    fb = _first_true(np.take(tab.is_bone_np, lines))
    fa = _first_true((lines == lab.AIR) & (np.arange(S) > first[:, None]))
    return coupled, fb, fa


def _bone_masks(tab: _Tables, probe: CurvilinearProbe, hits: tuple[np.ndarray, ...],
                in_contact: np.ndarray, nthick: int,
                visible: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """True bone masks (B, H, W) bool and first-bone depths (B, L) float32 (displayed
    metres from the array surface, NaN where no bone is reached) of a chunk, from its
    :func:`_line_hits`: the first bone hit per line, if the beam gets there through
    no air, as a band ``nthick`` samples thick where its echo is ``visible`` (B * L,)
    bool; frames out of contact (``in_contact`` (B,) False) get no mask. Integer work
    on small arrays, done on the host."""
    L, S = probe.n_lines, probe.n_samples
    B = len(in_contact)
    coupled, fb, fa = hits
    rl = np.flatnonzero((fb < S) & coupled & (fb < fa))
    depth = np.full(B * L, np.nan, dtype=np.float32)
    depth[rl] = tab.depths_np[fb[rl]]
    rl = rl[in_contact[rl // L] & visible[rl]]  # out of contact or unseen: no mask
    band = np.zeros((B, L * S + 1), dtype=bool)  # last column: off the fan
    cols = np.minimum(fb[rl, None] + np.arange(nthick), S - 1)
    band[(rl // L)[:, None], (rl % L)[:, None] * S + cols] = True
    mimg = np.take(band, tab.nearest_np, axis=1)
    return mimg.reshape(B, *tab.fan.shape), depth.reshape(B, L)


def _in_contact(coupled: torch.Tensor, min_coupled: float) -> torch.Tensor:
    """(B,) bool: a fraction >= ``min_coupled`` of the lines of each frame coupled
    (``coupled`` (B, L) bool)."""
    return coupled.to(torch.float32).mean(-1) >= min_coupled


def _incidence_cos(vol: Volume, tab: _Tables, centre: torch.Tensor,
                   direction: torch.Tensor) -> torch.Tensor:
    """|cos| of the incidence angle at ``centre`` along ``direction`` (K, 3 each):
    :func:`envs.world.us_march.incidence_cos` on the impedance table."""
    return incidence_cos(vol, tab.impedance, centre, direction)


def _first_per_line(line_id: torch.Tensor, s: torch.Tensor, n_lines: int,
                    default: int) -> torch.Tensor:
    """Smallest ``s`` per line id (``default`` where a line has none)."""
    out = torch.full((n_lines,), default, dtype=torch.int64, device=s.device)
    return out.scatter_reduce_(0, line_id, s, reduce="amin")


def _reflection(tab: _Tables, ifc: _Interfaces
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Specular reflection at each interface at normal incidence.

    Returns:
        ``(refl, trans, at_contact)``, each (K,): the amplitude reflection coefficient
        ``|Z2 - Z1| / (Z2 + Z1)`` (impedances in MRayl; dimensionless), the round-trip
        amplitude transmission ``ln(1 - refl^2)`` (nepers), and whether the interface
        is a coupled line's entry into the skin, where the air above counts as gel
        (the tissue conforms to the face).
    """
    at_contact = ifc.coupled[ifc.line_id] & (ifc.si == ifc.first[ifc.line_id])
    z_after = tab.impedance[ifc.after]
    z_before = torch.where(at_contact, tab.impedance[lab.GEL], tab.impedance[ifc.before])
    refl = (z_after - z_before).abs_() / (z_after + z_before)
    trans = torch.log1p(-refl.square().clamp_(max=1.0 - 1e-6))
    return refl, trans, at_contact


def _attenuation(tab: _Tables, lines: _Lines, ifc: _Interfaces, trans: torch.Tensor,
                 at_contact: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Round-trip transmission loss and attenuation, with the TGC, down each line,
    cumulative in the log domain (nepers per sample, ``tab.neg_loss``).

    The air gap above a coupled line's skin is gel (its loss is undone); an uncoupled
    line is dark from its first sample.

    Returns:
        ``(echo_gain, gain)``: (K,) amplitude factor of the round trip down to each
        interface (the samples above it), and (B, L, S) the factor at each sample.
    """
    B, L, S = lines.labels.shape
    bi, li, si, first, coupled = ifc.bi, ifc.li, ifc.si, ifc.first, ifc.coupled
    step_log = tab.neg_loss.index_select(0, lines.labels_i.view(-1)).view(B, L, S)
    step_log[bi, li, si] += trans
    bl = torch.nonzero(coupled & (first > 0)).view(-1)
    step_log.view(B * L, S)[bl, first[bl]] += first[bl] * tab.air_loss  # undo the air gap
    step_log[..., 0] -= (~coupled).view(B, L) * 1e4
    cum = step_log.cumsum_(-1)
    echo_gain = (cum[bi, li, si - 1] + at_contact * (first[ifc.line_id] * tab.air_loss)).exp_()
    return echo_gain, cum.exp_()


def _refine(vol: Volume, tab: _Tables, origin: torch.Tensor, direction: torch.Tensor,
            r_lo: torch.Tensor, r_hi: torch.Tensor, lab_lo: torch.Tensor) -> torch.Tensor:
    """(K,) radius of the label boundary between ``r_lo`` and ``r_hi``:
    :func:`envs.world.us_march.refine_boundary` with ``tab.bisect_steps`` steps (a
    quarter of the RF spacing or finer)."""
    return refine_boundary(vol, origin, direction, r_lo, r_hi, lab_lo, tab.bisect_steps)


@dataclass
class _Echoes:
    """Point echoes to form: (K,) flat line id ``b * L + l``, displayed position
    (fractional sample) and amplitude (linear, after the round trip and TGC)."""

    row: torch.Tensor
    t: torch.Tensor
    amp: torch.Tensor

    @staticmethod
    def cat(parts: list[_Echoes]) -> _Echoes:
        return _Echoes(*(torch.cat([getattr(p, f) for p in parts])
                         for f in ("row", "t", "amp")))


def _interface_echoes(vol: Volume, tab: _Tables, lines: _Lines, ifc: _Interfaces,
                      refl: torch.Tensor, gain_at: torch.Tensor, at_contact: torch.Tensor,
                      bone_only: bool) -> tuple[_Echoes, torch.Tensor]:
    """Echoes of the interfaces along the image-plane lines.

    ``gain_at`` (K,) is the round-trip amplitude factor down to each interface. An
    echo is weighted by |cos|^n of its incidence angle where it could show (above
    :data:`_VISIBLE_ECHO`; elsewhere the weight is 1), n the smaller specular exponent
    of its two tissues, except at a coupled line's entry into the skin (``at_contact``:
    the skin conforms to the face), and placed at its boundary, located by bisection.
    ``bone_only``: only the entries into bone are weighted, and none is placed (what
    the true masks need).

    Returns:
        the echoes (all K, in interface order) and ``seen`` (K,) bool, the ones
        weighted and placed.
    """
    amp = refl * gain_at
    seen = amp > _VISIBLE_ECHO
    if bone_only:
        seen &= tab.is_bone[ifc.after] & ~tab.is_bone[ifc.before]
    k = torch.nonzero(seen).view(-1)
    bi, li, si = ifc.bi[k], ifc.li[k], ifc.si[k]
    r_lo, r_hi = lines.r[bi, li, si - 1], lines.r[bi, li, si]
    origin, direction = lines.Ai[bi], lines.Ui[bi, li]
    centre = torch.addcmul(origin, direction, (0.5 * (r_lo + r_hi))[:, None])
    n = torch.minimum(tab.specular_exponent[ifc.before[k]],
                      tab.specular_exponent[ifc.after[k]])
    n = torch.where(at_contact[k], torch.zeros_like(n), n)
    amp[k] *= _incidence_cos(vol, tab, centre, direction).pow_(n)
    t = ifc.si.to(torch.float32)
    if not bone_only:  # the masks need the amplitudes only
        r_b = _refine(vol, tab, origin, direction, r_lo, r_hi, ifc.before[k])
        t[k] = (si - 1).to(torch.float32) + (r_b - r_lo) / (r_hi - r_lo).clamp_min(1e-12)
    return _Echoes(ifc.line_id, t, amp), seen


@dataclass
class _SideHits:
    """First bone of the elevation rays beside the image plane, per hit (H,): flat
    line id, ray index into ``tab.side_weights``, displayed position (fractional
    sample), the first displayed sample at or below it, and the echo amplitude of
    the surface alone (reflection x cos^2, before any gain)."""

    row: torch.Tensor
    ray: torch.Tensor
    t: torch.Tensor
    k: torch.Tensor
    refl: torch.Tensor


def _side_hits(vol: Volume, tab: _Tables, probe: CurvilinearProbe, T: np.ndarray,
               lines: _Lines) -> _SideHits | None:
    """The elevation rays' first bone on every line of the chunk (None without side
    rays): each ray is the line moved by its offset along the probe's y axis."""
    if len(tab.side_offsets) == 0:
        return None
    dev = lines.Ai.device
    f32 = dict(dtype=torch.float32, device=dev)
    B, L, _ = lines.Ui.shape
    ey = T[:, :3, 1] / vol.spacing_m  # elevation axis, voxels per metre
    origin = lines.Ai[:, None, :] + torch.tensor(
        tab.side_offsets[None, :, None] * ey[:, None, :], **f32)
    t, amp = side_echoes(vol, tab.is_bone_np, tab.impedance, origin, lines.Ui,
                         tab.radii_march, lines.shown, tab.bisect_steps)
    t, amp = t.to(dev), amp.to(dev)
    b, e, ln = torch.nonzero(t <= probe.n_samples - 1).unbind(1)
    t = t[b, e, ln]
    k = torch.ceil(t).to(torch.int64)
    refl = amp[b, e, ln]
    return _SideHits(b * L + ln, e, t, k, refl)


def _elevation_gain(tab: _Tables, gain: torch.Tensor, fb: torch.Tensor,
                    side: _SideHits | None) -> torch.Tensor:
    """The round-trip gain (B, L, S) averaged over the elevation beam
    (:func:`envs.world.us_lines.elevation_gain`); ``gain`` is the image-plane ray's,
    ``fb`` (B * L,) int64 its first bone sample (S where none)."""
    if side is None:
        return gain
    B, L, S = gain.shape
    return elevation_gain(gain.view(B * L, S), fb, side.row, side.k,
                          tab.side_weights[side.ray], tab.w0, tab.muscle_step).view(B, L, S)


def _side_echoes(tab: _Tables, side: _SideHits, gain: torch.Tensor,
                 fb: torch.Tensor) -> _Echoes:
    """The side rays' bone echoes: weight x reflection x the side ray's gain above
    (:func:`envs.world.us_lines.side_gain` of the image-plane ``gain``)."""
    B, L, S = gain.shape
    g = side_gain(gain.view(B * L, S), fb, (side.k - 1).clamp(min=0), tab.muscle_step,
                  rows=side.row)
    return _Echoes(side.row, side.t, side.refl * tab.side_weights[side.ray] * g)


def _with_reverberation(tab: _Tables, echoes: _Echoes, n_samples: int) -> _Echoes:
    """``echoes`` plus the first reverberation of each between its reflector and the
    face: ``tab.reverb`` of its amplitude at twice its depth (the extra round trip's
    attenuation is what the TGC of the deeper sample makes up)."""
    if tab.reverb <= 0:
        return echoes
    t2 = 2.0 * echoes.t
    k = torch.nonzero((t2 < n_samples - 1)
                      & (echoes.amp * tab.reverb > _VISIBLE_ECHO)).view(-1)
    ghost = _Echoes(echoes.row[k], t2[k], echoes.amp[k] * tab.reverb)
    return _Echoes.cat([echoes, ghost])


def _form_echoes(tab: _Tables, echoes: _Echoes, n_rows: int, n_samples: int,
                 rf: bool = False) -> torch.Tensor:
    """(n_rows, n_samples) echo lines: each echo's axial pulse (Gaussian envelope,
    peak 1) sampled at ``tab.rf_q`` sub-positions per line sample (the RF spacing)
    and averaged onto the sample (decimation). ``rf``: the lines at the RF spacing
    itself (n_samples * rf_q per row), before the decimation."""
    k = torch.nonzero(echoes.amp > _VISIBLE_ECHO).view(-1)
    row, t, amp = echoes.row[k], echoes.t[k], echoes.amp[k]
    if not rf:
        return form_echoes(row, t, amp, n_rows, n_samples, tab.pulse_lut, tab.pulse_half)
    q = tab.rf_q
    S = n_samples * q
    out = torch.zeros(n_rows * S, dtype=torch.float32, device=amp.device)
    t = t * q + 0.5 * (q - 1)  # position on the RF grid
    half = tab.pulse_half * q
    s = torch.floor(t).to(torch.int64)[:, None] + torch.arange(-half, half + 2,
                                                               device=out.device)
    w = torch.exp(-0.5 * ((s - t[:, None]) / (tab.pulse_sigma * q)).square())
    ok = (s >= 0) & (s < S)
    w.mul_(amp[:, None]).mul_(ok)
    out.index_add_(0, (s.clamp_(0, S - 1) + row[:, None] * S).view(-1), w.view(-1))
    return out.view(n_rows, S)


def _speckle(texture: SpeckleTexture, tex: torch.Tensor, tab: _Tables, T: np.ndarray,
             lines: _Lines, gain: torch.Tensor) -> torch.Tensor:
    """(2, B, L, S) float32 I/Q of the diffuse backscatter through the axial pulse
    (:func:`envs.world.us_lines.axial_speckle` with the taps ``tab.axial``): world-fixed
    scatterers of the texture (cells of ``texture.cell_m`` metres, read through each
    frame's elevation alignment), scaled by each tissue's backscatter amplitude and the
    round-trip ``gain``. Sparse tissues keep only their strongest scatterers (|z|^2
    above a per-tissue threshold)."""
    f32 = dict(dtype=torch.float32, device=gain.device)
    Rz = elevation_alignment(T[:, :3, :3])
    At = torch.tensor(np.einsum("bij,bj->bi", Rz, lines.A) / texture.cell_m + CELL_OFFSET,
                      **f32)
    Ut = torch.tensor(np.einsum("bij,blj->bli", Rz, lines.U) / texture.cell_m, **f32)
    return axial_speckle(texture, tex, At, Ut, lines.r, lines.labels_i, tab.backscatter,
                         tab.threshold, gain, tab.axial)


def _lateral(iq: torch.Tensor, tab: _Tables) -> torch.Tensor:
    """(2, B, L, S) I/Q through the lateral beam, whose width (metres) changes with
    depth (per-depth taps across the lines, renormalised at the fan's edges)."""
    hl = tab.lateral_half
    lat = iq * tab.lateral[hl]
    for t in range(-hl, hl + 1):
        if t > 0:
            lat[:, :, :-t].addcmul_(iq[:, :, t:], tab.lateral[hl + t])
        elif t < 0:
            lat[:, :, -t:].addcmul_(iq[:, :, :t], tab.lateral[hl + t])
    return lat.mul_(tab.lateral_edge)


def _side_lobes(echo: torch.Tensor, tab: _Tables) -> torch.Tensor:
    """(B, L, S) the side-lobe pedestal of the echo lines ``echo``: a box window of
    ``2 tab.side_lobe_half + 1`` lines, unit sum, at ``tab.side_lobe`` of the echo."""
    return side_lobes(echo, tab.side_lobe_half, tab.side_lobe)


def _add_receiver_noise(iq: torch.Tensor, noise_amp: torch.Tensor, T: np.ndarray,
                        seed: int) -> None:
    """Add receiver noise to the (2, B, L, S) I/Q in place: the fixed complex noise
    table at a window per pose and seed, times ``noise_amp`` (L * S,) (linear
    amplitude, already scaled by the TGC that amplifies it)."""
    _, B, L, S = iq.shape
    table = receiver_noise(str(iq.device))
    n = torch.stack([table[:, o:o + L * S] for o in noise_offsets(T, seed, L * S)], 1)
    iq.view(2, B, L * S).addcmul_(n.to(torch.float32), noise_amp)


def _log_compress(power: torch.Tensor, gain_db: float, dr_db: float) -> torch.Tensor:
    """Grey levels in [0, 255] (float32) of the envelope power (linear, overwritten):
    10 log10 of the power plus ``gain_db``, the top ``dr_db`` dB below
    :data:`REFERENCE_AMPLITUDE` mapped onto 0..255."""
    scale = 255.0 / dr_db
    return power.clamp_min_(1e-24).log10_().mul_(10.0 * scale).add_(
        (gain_db + dr_db - 20.0 * math.log10(REFERENCE_AMPLITUDE)) * scale).clamp_(0.0, 255.0)


def _simulate_chunk(vol: Volume, probe: CurvilinearProbe, tab: _Tables,
                    texture: SpeckleTexture, tex: torch.Tensor, T: np.ndarray,
                    gain_db: float, dr_db: float, want_env: bool, nthick: int,
                    min_coupled: float, noise_amp: torch.Tensor | None, seed: int,
                    pixels: bool, mask_min: float) -> list[np.ndarray]:
    """Frames of the (B, 4, 4) poses ``T``: ``[images, bone_masks, bone_depth_m,
    in_contact]`` (+ ``[envelope, envelope_lines, echo_rf_lines]`` when ``want_env``)
    as in :class:`BModeResult`; ``pixels=False`` gives None for the images (black) and
    skips their stages (elevation rays, speckle, echoes, beam, scan conversion)."""
    B, L, S = len(T), probe.n_lines, probe.n_samples
    lines = _march_lines(vol, probe, tab, T)
    hits = _line_hits(tab, lines.labels.cpu().numpy())
    ifc = _find_interfaces(lines, tab, min_coupled)
    in_contact = ifc.in_contact.cpu().numpy()
    refl, trans, at_contact = _reflection(tab, ifc)
    echo_gain, gain = _attenuation(tab, lines, ifc, trans, at_contact)
    bone_entry = tab.is_bone[ifc.after] & ~tab.is_bone[ifc.before]
    coupled, fb, fa = hits
    fb = np.where(coupled & (fb < fa), fb, S)
    fb_t = torch.from_numpy(fb).to(gain.device)
    if pixels:
        side = _side_hits(vol, tab, probe, T, lines)
        gain_c = _elevation_gain(tab, gain, fb_t, side)
        # Soft-tissue interfaces stretch across the elevation beam and are lit by
        # every ray that reaches them; bone surfaces on this plane echo by its ray's
        # weight (the side rays bring their own).
        plain = gain_c[ifc.bi, ifc.li, ifc.si - 1]
        on_bone = tab.is_bone[ifc.after] | tab.is_bone[ifc.before]
        gain_at = torch.where(on_bone, tab.w0 * echo_gain,
                              torch.where(at_contact, echo_gain, plain))
    else:
        gain_at = tab.w0 * echo_gain
    echoes, seen = _interface_echoes(vol, tab, lines, ifc, refl, gain_at, at_contact,
                                     not pixels)
    first = seen & bone_entry & (ifc.si == fb_t[ifc.line_id])
    first &= echoes.amp >= tab.w0 * mask_min
    visible = torch.zeros(B * L, dtype=torch.bool, device=gain.device)
    visible[ifc.line_id[first]] = True
    out = [None, *_bone_masks(tab, probe, hits, in_contact, nthick, visible.cpu().numpy()),
           in_contact]
    if not pixels:
        return out
    parts = [_Echoes(echoes.row[seen], echoes.t[seen], echoes.amp[seen])]
    if side is not None:
        parts.append(_side_echoes(tab, side, gain, fb_t))
    echoes = _with_reverberation(tab, _Echoes.cat(parts), S)
    echo = _form_echoes(tab, echoes, B * L, S).view(B, L, S)
    iq = _speckle(texture, tex, tab, T, lines, gain_c)
    iq[0] += echo
    iq = _lateral(iq, tab)
    if tab.side_lobe > 0:
        iq[0] += _side_lobes(echo, tab)
    if noise_amp is not None:  # receiver noise enters before the TGC amplifies it
        _add_receiver_noise(iq, noise_amp, T, seed)
    power = iq[0].square_().addcmul_(iq[1], iq[1])
    env = power.sqrt() if want_env else None
    # Grey levels are >= 0, so adding 0.5 and truncating rounds; outside the fan and
    # out of contact gives 0.
    off = ~ifc.in_contact
    img = scan_convert_u8(_log_compress(power, gain_db, dr_db), tab.scan_plan, off)
    out[0] = img.cpu().numpy()
    if want_env:
        eimg = scan_convert(env, tab.scan_plan)
        eimg[off] = 0.0
        env[off] = 0.0
        rf = _form_echoes(tab, echoes, B * L, S, rf=True).view(B, L, -1)
        rf[off] = 0.0
        out += [eimg.cpu().numpy(), env.cpu().numpy(), rf.cpu().numpy()]
    return out
