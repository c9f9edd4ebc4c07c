"""Training data for the perception networks, generated from the simulator.

Segmentation: B-mode frames at freehand-like probe poses (varied position, tilt,
rotation about the beam, pressure into the skin) over synthetic patients and gel
phantoms, with the simulator's true bone masks, plus image augmentation (gain, gamma,
noise, lateral flip).

Levels: surface point clouds labelled L1..L5 / other, either from the full chain
(sweep poses -> the scan pipeline: simulated frames, true or U-Net masks, compounding,
marching cubes + FPS; each point labelled by the nearest true bone) or from
clean ultrasound-aware ray casts of the meshes; plus the pose augmentation a patient
on the table allows.

World frame, metres: x to the patient's right, y cranial, z up (posterior). Probe
frame: z along the beam, x along the array, y elevation.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.ndimage import gaussian_filter, median_filter
from scipy.spatial.transform import Rotation

from completion.partial import first_hits, random_sweep, sweep_rays
from envs.core import labels as lab
from envs.core.geometry import farthest_points
from envs.pipeline import PipelineConfig, ScanPipeline
from envs.sweep.env import LumbarSweepEnv
from envs.sweep.menu import MENU, menu_actions
from envs.world.anatomy import sample_spine
from envs.world.level_truth import DEFAULT_MAX_DIST_M, LevelOracle
from envs.world.patients import SyntheticPatients
from envs.world.phantom import Phantom
from envs.world.ultrasound import CurvilinearProbe, simulate_bmode
from envs.world.us_probe import TGC_PRESETS_DB_CM_MHZ
from perception.levels import SACRUM

SWEEP_PATTERNS = ("linear", "u_shape", "zigzag")

# --------------------------------------------------------------------------- patients
def make_phantom(seed: int, kind: str | None = None):
    """The synthetic patient (or gel phantom) of ``seed``: ``Phantom.from_spine``.

    Args:
        seed: spine seed; training and held-out seeds must not overlap.
        kind: ``"patient"`` or ``"phantom"``; None picks one from the seed (1 in 4
            phantoms, as the paper's training data came from a phantom).
    """
    if kind is None:
        kind = "phantom" if np.random.default_rng([seed, 7]).random() < 0.25 else "patient"
    if kind not in ("patient", "phantom"):
        raise ValueError(f"kind must be 'patient' or 'phantom', got {kind!r}")
    return Phantom.from_spine(sample_spine(seed), kind=kind)


def _skin_z(phantom, xy: np.ndarray) -> np.ndarray:
    """World z (m) of the top of the body (skin or gel) above each (x, y) of (N, 2)."""
    body = phantom.labels != lab.AIR
    top = np.where(body.any(axis=2), body.shape[2] - 1 - np.argmax(body[:, :, ::-1], axis=2), -1)
    ij = np.rint((xy - phantom.origin_m[:2]) / phantom.spacing_m).astype(np.int64)
    ij = np.clip(ij, 0, np.asarray(body.shape[:2]) - 1)
    k = top[ij[:, 0], ij[:, 1]]
    return np.where(k >= 0, phantom.origin_m[2] + phantom.spacing_m * (k + 0.5), np.nan)


def _spine_y_range(phantom) -> tuple[float, float]:
    """(y_min, y_max) world metres from the sacral crest to above L1 (or the volume)."""
    spine = phantom.spine
    if spine is not None and "L1/spinous_tip" in spine.landmarks:
        ys = [spine.landmarks[f"{lv}/spinous_tip"][1] for lv in lab.LUMBAR
              if f"{lv}/spinous_tip" in spine.landmarks]
        lo = spine.landmarks["S/crest"][1] if "S/crest" in spine.landmarks else min(ys) - 0.03
        return float(lo), float(max(ys) + 0.02)
    ext = phantom.extent_m
    return float(ext[0, 1] + 0.02), float(ext[1, 1] - 0.02)


def probe_frames(beam: np.ndarray, lateral_hint: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotations whose columns are the probe x (array), y, z (beam) axes.

    Args:
        beam: (N, 3) beam directions (into the tissue), any length.
        lateral_hint: (N, 3) directions the array should follow (made orthogonal).
    """
    z = beam / np.linalg.norm(beam, axis=1, keepdims=True)
    x = lateral_hint - np.sum(lateral_hint * z, axis=1, keepdims=True) * z
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    return np.stack([x, np.cross(z, x), z], axis=-1)


def _poses(positions: np.ndarray, R: np.ndarray) -> np.ndarray:
    T = np.tile(np.eye(4), (len(positions), 1, 1))
    T[:, :3, :3] = R
    T[:, :3, 3] = positions
    return T


def freehand_poses(phantom, rng: np.random.Generator, n: int, max_tilt_rad: float = 0.35,
                   max_press_m: float = 0.006) -> np.ndarray:
    """(n, 4, 4) T_world_probe of freehand-like frames over the lumbar spine.

    Positions: x within +-45 mm of the midline, y from the sacrum to above L1; the
    face sits on the skin, pressed in by up to ``max_press_m``. Orientation: beam
    down (-z) tilted by up to ``max_tilt_rad`` in any direction, array transverse,
    longitudinal or oblique (uniform rotation about the beam, biased to the two
    standard views).
    """
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    y0, y1 = _spine_y_range(phantom)
    xy = np.column_stack([rng.uniform(-0.045, 0.045, n), rng.uniform(y0, y1, n)])
    z = _skin_z(phantom, xy)
    z = np.where(np.isfinite(z), z, np.nanmax(z) if np.isfinite(z).any() else 0.15)
    view = rng.choice(3, size=n, p=[0.5, 0.3, 0.2])  # transverse, longitudinal, oblique
    yaw = np.where(view == 0, 0.0, np.where(view == 1, np.pi / 2, rng.uniform(0, np.pi, n)))
    yaw = yaw + rng.normal(0.0, 0.1, n) + np.pi * rng.integers(0, 2, n)
    tilt = np.minimum(np.abs(rng.normal(0.0, max_tilt_rad / 2, n)), max_tilt_rad)
    tilt_dir = rng.uniform(0, 2 * np.pi, n)
    beam = np.column_stack([np.sin(tilt) * np.cos(tilt_dir), np.sin(tilt) * np.sin(tilt_dir),
                            -np.cos(tilt)])
    R = probe_frames(beam, np.column_stack([np.cos(yaw), np.sin(yaw), np.zeros(n)]))
    press = rng.uniform(0.0, max_press_m, n)
    pos = np.column_stack([xy, z]) + beam * press[:, None]
    return _poses(pos, R)


def sweep_poses(phantom, pattern: str, rng: np.random.Generator, step_m: float = 7e-4,
                jitter: bool = True) -> np.ndarray:
    """(N, 4, 4) T_world_probe of a scripted sweep, probe transverse, face on the skin.

    The paper's patterns over the lumbar spine (``_spine_y_range``): ``"linear"``
    (midline, cranial to caudal), ``"u_shape"`` (down one paramedian line, across,
    up the other) and ``"zigzag"`` (three longitudinal lines joined by two
    transverse ones, starting and ending on opposite sides). ``jitter`` adds the
    small offsets and tilts of a real scan. Kinematic only: the force-controlled
    robot (``envs.world.robot``) gives the realistic poses of the env.
    """
    if pattern not in SWEEP_PATTERNS:
        raise ValueError(f"pattern must be one of {SWEEP_PATTERNS}, got {pattern!r}")
    if not np.isfinite(step_m) or step_m <= 0:
        raise ValueError(f"step_m must be positive, got {step_m}")
    y0, y1 = _spine_y_range(phantom)
    j = (lambda s: rng.normal(0.0, s)) if jitter else (lambda s: 0.0)
    xo = rng.uniform(0.025, 0.04) if jitter else 0.03
    top, bot = y1 + j(0.005), y0 + j(0.005)
    if pattern == "linear":
        way = [(j(0.003), top), (j(0.003), bot)]
    elif pattern == "u_shape":
        way = [(-xo, top), (-xo, bot), (xo, bot), (xo, top)]
    else:
        way = [(-xo, top), (-xo, bot), (0.0, bot), (0.0, top), (xo, top), (xo, bot)]
    way = np.asarray(way, dtype=np.float64)
    seg = np.diff(way, axis=0)
    lengths = np.linalg.norm(seg, axis=1)
    s = np.arange(0.0, lengths.sum(), step_m)
    cum = np.concatenate([[0.0], np.cumsum(lengths)])
    k = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg) - 1)
    xy = way[k] + seg[k] * ((s - cum[k]) / lengths[k])[:, None]
    z = _skin_z(phantom, xy)
    z = np.where(np.isfinite(z), z, np.nanmax(z) if np.isfinite(z).any() else 0.15)
    n = len(xy)
    # Slowly varying tilt, as a hand or a compliant robot would hold it.
    smooth = lambda s_: np.convolve(rng.normal(0, s_, n + 40), np.ones(41) / 41, "valid")
    roll = (smooth(0.25) if jitter else np.zeros(n)) - 0.15 * np.sign(xy[:, 0])
    pitch = smooth(0.2) if jitter else np.zeros(n)
    beam = np.column_stack([np.sin(roll), np.sin(pitch), -np.cos(roll) * np.cos(pitch)])
    R = probe_frames(beam, np.tile([1.0, 0.0, 0.0], (n, 1)))
    return _poses(np.column_stack([xy, z]) + beam * 0.002, R)


# --------------------------------------------------------------------------- segmentation
def augment_frames(images: np.ndarray, masks: np.ndarray,
                   rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Random gain, gamma, speckle-like noise and lateral flip of (N, H, W) frames."""
    x = images.astype(np.float32) / 255.0
    n = len(x)
    gain = rng.uniform(0.6, 1.5, (n, 1, 1)).astype(np.float32)
    gamma = rng.uniform(0.7, 1.4, (n, 1, 1)).astype(np.float32)
    x = np.clip(x * gain, 0, 1) ** gamma
    x = x * rng.gamma(20.0, 1 / 20.0, x.shape).astype(np.float32)  # multiplicative noise
    x = x + rng.normal(0, 0.02, (n, 1, 1)).astype(np.float32)
    flip = rng.random(n) < 0.5
    x[flip] = x[flip, :, ::-1]
    m = masks.copy()
    m[flip] = m[flip, :, ::-1]
    return (np.clip(x, 0, 1) * 255).astype(np.uint8), m


#: Domain randomisation of the scanner per block of frames (uniform ranges): transmit
#: frequency (MHz), displayed dynamic range (dB), display gain (dB), the TGC slope
#: around the operator's preset for the phantom (dB/cm/MHz), and the chance and
#: strength (Gaussian sigma, pixels, after a 3 x 3 median) of a speckle-reduction
#: filter, as scanners apply in post-processing.
SCANNER_RANGES = {"freq_mhz": (2.5, 5.0), "dynamic_range_db": (45.0, 75.0),
                  "gain_db": (-6.0, 6.0), "tgc_delta": (-0.25, 0.25),
                  "speckle_reduction_p": 0.5, "speckle_reduction_sigma": (0.4, 1.2)}


def speckle_reduction(images: np.ndarray, sigma_px: float) -> np.ndarray:
    """(N, H, W) uint8 frames smoothed as a scanner's speckle reduction does: a 3 x 3
    median then a Gaussian of ``sigma_px`` pixels, per frame (zeros outside the fan
    stay zero)."""
    x = median_filter(images, size=(1, 3, 3))
    x = gaussian_filter(x.astype(np.float32), sigma=(0.0, sigma_px, sigma_px))
    x[images == 0] = 0.0
    return np.clip(np.rint(x), 0, 255).astype(np.uint8)


def segmentation_frames(seed: int, n_frames: int, kind: str | None = None,
                        probe=None, randomise: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Simulated frames and true bone masks of patient ``seed`` at freehand poses.

    The frames come in four blocks; with ``randomise`` each block has its own scanner
    settings drawn from :data:`SCANNER_RANGES` (frequency, dynamic range, gain, TGC,
    speckle reduction), as different machines and operators would set them;
    without, only the gain changes.

    Returns:
        images (M, H, W) uint8 and masks (M, H, W) bool, M <= n_frames: the frames
        whose probe is in contact with the skin.
    """
    phantom = make_phantom(seed, kind)
    rng = np.random.default_rng([seed, 1])
    probe = CurvilinearProbe() if probe is None else probe
    poses = freehand_poses(phantom, rng, n_frames)
    images, masks = [], []
    r = SCANNER_RANGES
    preset = TGC_PRESETS_DB_CM_MHZ.get(phantom.kind, TGC_PRESETS_DB_CM_MHZ["patient"])
    for part in np.array_split(np.arange(n_frames), 4):
        if len(part) == 0:
            continue
        gain = float(rng.uniform(*r["gain_db"]))
        block_probe, dr, smooth = probe, 60.0, 0.0
        if randomise:
            tgc = max(0.0, preset + float(rng.uniform(*r["tgc_delta"])))
            block_probe = replace(probe, center_freq_hz=1e6 * float(rng.uniform(*r["freq_mhz"])),
                                  tgc_db_cm_mhz=tgc)
            dr = float(rng.uniform(*r["dynamic_range_db"]))
            if rng.random() < r["speckle_reduction_p"]:
                smooth = float(rng.uniform(*r["speckle_reduction_sigma"]))
        res = simulate_bmode(phantom, poses[part], block_probe, seed=seed, gain_db=gain,
                             dynamic_range_db=dr)
        keep = np.asarray(res.in_contact, dtype=bool)
        im = np.asarray(res.images)[keep]
        images.append(speckle_reduction(im, smooth) if smooth > 0 else im)
        masks.append(np.asarray(res.bone_masks, dtype=bool)[keep])
    return np.concatenate(images), np.concatenate(masks)


# --------------------------------------------------------------------------- levels
def point_classes(phantom, points: np.ndarray, radius_m: float = DEFAULT_MAX_DIST_M,
                  oracle: LevelOracle | None = None) -> np.ndarray:
    """(N,) network class of the nearest true bone to each point
    (:data:`perception.levels.CLASS_NAMES`: 1..5 L1..L5, :data:`perception.levels.SACRUM`
    the sacrum, 0 other bone), from the :class:`envs.world.level_truth.LevelOracle` of
    ``phantom`` or ``oracle``.

    Points with no bone within ``radius_m`` (noise, soft-tissue echoes) are 0. The
    default is the oracle's own limit, the one the env's oracle perception labels with:
    compounded surfaces lie up to 2-3 mm off the bone, and those points are the bone's.
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got shape {pts.shape}")
    oracle = LevelOracle.from_phantom(phantom) if oracle is None else oracle
    return _CLASS_OF_VERSE[oracle.bones(pts, max_dist_m=radius_m)]


#: Network class of each VerSe label (index), for :func:`point_classes`.
_CLASS_OF_VERSE = np.zeros(max(lab.VERSE_LEVELS) + 1, dtype=np.int64)
_CLASS_OF_VERSE[[lab.L1 + i for i in range(len(lab.LUMBAR))]] = np.arange(1, 1 + len(lab.LUMBAR))
_CLASS_OF_VERSE[lab.SACRUM] = SACRUM


@dataclass(frozen=True)
class LevelSample:
    """A labelled surface cloud: points (N, 3) world metres, classes (N,) int 0..6
    (:func:`point_classes`)."""

    points: np.ndarray
    classes: np.ndarray
    seed: int
    pattern: str
    source: str


def chain_sample(phantom, pattern: str, rng: np.random.Generator, n_points: int = 4096,
                 segmenter=None, probe=None) -> tuple[np.ndarray, np.ndarray]:
    """Points and classes of one sweep through the full chain.

    Sweep poses -> :class:`envs.pipeline.ScanPipeline` (the true masks, or
    ``segmenter``'s on the frames; compounding; surface points); each point is labelled
    by :func:`point_classes`.
    """
    oracle = LevelOracle.from_phantom(phantom)
    T_world_probe = sweep_poses(phantom, pattern, rng)
    config = PipelineConfig(slice_thickness_m=1e-3, n_surface_points=n_points,
                            speckle_seed=int(rng.integers(1 << 31)), frames_per_batch=64)
    pipe = ScanPipeline(phantom, config, probe=CurvilinearProbe() if probe is None else probe,
                        segmenter=segmenter, oracle=oracle)
    pipe.add_frames(T_world_probe)
    pts = pipe.update().points_m
    return pts, point_classes(phantom, pts, oracle=oracle)


#: Scans of :func:`env_samples`: the paper's three protocols, Linear with a cranial fan
#: first, random walks of segments along the spine with fans in place, and Linear carried
#: on past its end point by :data:`CAUDAL_EXTRA_SEGMENTS` 40 mm segments, over the
#: sacrum (the protocols end at L5-S1, so their clouds hold almost no sacrum: a median
#: of 0 sacrum points per cloud in the ``env`` clouds of the three patients checked).
ENV_SCANS = ("linear", "u_shape", "zigzag", "linear_fan", "random", "linear_caudal")
#: Segments of the ``linear_caudal`` scan after Linear's end point: the segment menu's
#: 40 mm caudal move (:data:`envs.sweep.menu.MENU`), this many times.
CAUDAL_SEGMENT = (0.0, -0.04, "transverse", 0.0)
CAUDAL_EXTRA_SEGMENTS = 2
#: Path budget of a ``linear_caudal`` scan, in Linear's planned paths (room for the
#: extra segments; the scan stops itself).
CAUDAL_BUDGET = 2.0


def _random_scan_actions(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, 5) env actions of a random scan: transverse segments mostly caudal (40, 20
    or 10 mm; now and then 10 or 20 mm back up), a little off the midline, a fan in
    place before a third of them (cranial more often than caudal), then a stop."""
    dy = rng.choice([-1.0, -0.5, -0.25, 0.25, 0.5], size=n, p=[0.45, 0.2, 0.1, 0.15, 0.1])
    dx = rng.uniform(-0.1, 0.1, n)
    tilt = rng.choice([0.0, 1.0, -1.0], size=n, p=[0.65, 0.25, 0.1])
    tilt = tilt * rng.uniform(0.5, 1.0, n)
    acts = np.column_stack([dx, dy, -np.ones(n), -np.ones(n), tilt])
    return np.vstack([acts, [0.0, 0.0, 0.0, 1.0, 0.0]]).astype(np.float32)


def env_samples(seed: int, rng: np.random.Generator, scans: tuple[str, ...] = ENV_SCANS,
                n_points: int = 4096, env=None, population: str = "typical",
                perception: str = "oracle") -> list[tuple[np.ndarray, np.ndarray]]:
    """Labelled surface clouds of the env's own chain, after every step of its scans.

    :class:`envs.sweep.env.LumbarSweepEnv` (oracle masks by default, so the clouds do
    not depend on the classifier being trained) scans patient ``seed`` under force control
    with each of ``scans`` (:data:`ENV_SCANS`; each protocol from its own operator
    points, the rest from Linear's): the robot's real poses, fans in place included,
    and the partial clouds an episode shows the classifier step by step. Each point is
    labelled by :func:`point_classes`.

    Args:
        seed: synthetic patient seed.
        rng: generator of the reset seeds and the random scans.
        scans: which scans to run.
        n_points: surface points per cloud (the env's ``n_surface_points``).
        env: a ``LumbarSweepEnv`` to reuse (its patients must include ``seed`` of
            ``population``); made with the training settings (each scan's path budget:
            its protocol's path, or :data:`CAUDAL_BUDGET` of Linear's for all scans when
            ``linear_caudal`` is among them) if None.
        population: the patient population (:mod:`envs.world.population`); ``"varied"``
            brings curved spines, deep backs and starts palpated an interspace off, so
            that a scan does not always begin at L1.
        perception: the env's perception when it makes ``env``: ``"oracle"`` (true
            masks) or ``"learned"`` (the shipped U-Net's masks, so the clouds carry its
            false echoes; the shipped PointNet labels the env's levels, which the clouds
            do not depend on).

    Returns:
        a list of ``(points (N, 3) world m, classes (N,) int 0..6)``, N <= n_points
        (:func:`point_classes`).
    """
    for s in scans:
        if s not in ENV_SCANS:
            raise ValueError(f"scan must be one of {ENV_SCANS}, got {s!r}")
    source = SyntheticPatients([seed], population=population)
    budget = CAUDAL_BUDGET if "linear_caudal" in scans else 1.0
    if env is None:
        env = LumbarSweepEnv(patients=source, perception=perception, protocol="linear",
                             protocol_budget=budget, n_surface_points=n_points,
                             uncertainty_samples=0)
    key = source.keys()[0]
    out = []
    for scan in scans:
        protocol = scan if scan in ("linear", "u_shape", "zigzag") else "linear"
        env.reset(seed=int(rng.integers(1 << 31)), options={"patient": key,
                                                             "protocol": protocol})
        if scan == "random":
            actions = _random_scan_actions(rng, env.max_steps)
        elif scan == "linear_caudal":
            linear = env.scripted_actions("linear")  # its stop last
            caudal = menu_actions(env.config.max_step_m)[MENU.index(CAUDAL_SEGMENT)]
            actions = np.insert(linear, len(linear) - 1,
                                np.tile(caudal, (CAUDAL_EXTRA_SEGMENTS, 1)), axis=0)
        else:
            actions = env.scripted_actions(protocol).copy()
            if scan == "linear_fan":
                actions[0, 4] = rng.uniform(0.5, 1.0)
        done, t = False, 0
        while not done:
            _, _, terminated, truncated, _ = env.step(actions[min(t, len(actions) - 1)])
            done, t = terminated or truncated, t + 1
            pts = np.asarray(env.points_m, dtype=np.float64)
            if len(pts) >= 64:
                out.append((pts, point_classes(env.patient.phantom, pts,
                                               oracle=env.patient.levels)))
    return out


def raycast_sample(spine, rng: np.random.Generator, n_points: int = 4096,
                   noise_m: float = 5e-4) -> tuple[np.ndarray, np.ndarray]:
    """Points and classes of a clean ultrasound-aware ray cast of the spine's meshes.

    Uses the shared ray caster of :mod:`completion.partial` (first hit per scan line,
    oblique echoes dropped) with one of the paper's sweep families, then Gaussian
    noise and FPS.
    """
    o, d = sweep_rays(spine.meshes, random_sweep(rng), rng=rng)
    hits = first_hits(spine.meshes, o, d, max_range_m=0.17)
    cls_of_name = _CLASS_OF_VERSE[[lab.LEVEL_LABELS.get(nm, 0) for nm in hits.names]]
    pts = hits.points_m + rng.normal(0.0, noise_m, hits.points_m.shape)
    idx = farthest_points(pts, n_points) if len(pts) else np.zeros(0, np.int64)
    return pts[idx], cls_of_name[hits.level[idx]]


def augment_cloud(points: np.ndarray, rng: np.random.Generator, yaw_rad: float = 0.15,
                  tilt_rad: float = 0.08, shift_m: float = 0.03, jitter_m: float = 3e-4,
                  drop_frac: float = 0.1, cranial_cut_p: float = 0.0,
                  cranial_cut_m: tuple[float, float] = (0.01, 0.05)
                  ) -> tuple[np.ndarray, np.ndarray]:
    """A random patient pose of a cloud: rotation about its centroid (yaw about z up
    to ``yaw_rad``, roll/pitch up to ``tilt_rad``), translation up to ``shift_m``,
    point jitter, and a random fraction of points dropped. With probability
    ``cranial_cut_p`` the cloud's cranial end is cut off first (world y more than a
    uniform ``cranial_cut_m`` below its top): a scan that began at L2 or lower, as
    after a start palpated an interspace caudal, so that the top of a cloud is not
    always L1.

    Returns:
        (M, 3) points and the (M,) indices of the kept input points.
    """
    base = np.arange(len(points))
    if cranial_cut_p > 0 and rng.random() < cranial_cut_p:
        top = points[:, 1].max() - rng.uniform(*cranial_cut_m)
        kept = np.nonzero(points[:, 1] <= top)[0]
        if len(kept) >= max(64, len(points) // 3):
            points, base = points[kept], kept
    c = points.mean(axis=0)
    R = Rotation.from_euler("zyx", [rng.uniform(-yaw_rad, yaw_rad),
                                    rng.uniform(-tilt_rad, tilt_rad),
                                    rng.uniform(-tilt_rad, tilt_rad)]).as_matrix()
    out = (points - c) @ R.T + c + rng.uniform(-shift_m, shift_m, 3)
    out = out + rng.normal(0.0, jitter_m, out.shape)
    keep = np.nonzero(rng.random(len(out)) >= rng.uniform(0, drop_frac))[0]
    return out[keep], base[keep]


# --------------------------------------------------------------------------- toy frames
def synthetic_frames(rng: np.random.Generator, n: int, h: int = 256,
                     w: int = 256) -> tuple[np.ndarray, np.ndarray]:
    """Procedural B-mode-like frames with known bone masks, independent of the simulator.

    Each frame: Rayleigh speckle with depth attenuation, a few bright soft-tissue
    interfaces (not bone), and one to three bone surfaces (curved bright bands of
    2-4 px with a dark acoustic shadow below). For tests and smoke runs of the
    training script; the shipped weights come from simulated frames.

    Returns:
        images (n, h, w) uint8 and masks (n, h, w) bool.
    """
    if n < 1 or h < 8 or w < 8:
        raise ValueError(f"need n >= 1 and h, w >= 8, got {n}, {h}, {w}")
    rows = np.arange(h, dtype=np.float32)[:, None]
    cols = np.arange(w, dtype=np.float32)[None, :]
    images = np.empty((n, h, w), dtype=np.uint8)
    masks = np.zeros((n, h, w), dtype=bool)
    for i in range(n):
        tissue = rng.rayleigh(1.0, (h, w)).astype(np.float32) * 0.25
        tissue *= np.exp(-rows / rng.uniform(0.6 * h, 2.0 * h))
        for _ in range(rng.integers(1, 4)):  # fascia: bright but not bone
            d = rng.uniform(0.05, 0.5) * h + rng.uniform(-0.03, 0.03) * h * np.sin(cols / 20)
            tissue += 0.35 * np.exp(-0.5 * ((rows - d) / 1.2) ** 2)
        shadow = np.ones((h, w), dtype=np.float32)
        # Shallow bones first, so a deeper one hidden in their shadow stays unseen.
        for d0 in np.sort(rng.uniform(0.3, 0.8, rng.integers(1, 4))) * h:
            c0, half = rng.uniform(0, w), rng.uniform(0.08, 0.3) * w
            curve = d0 + rng.uniform(-0.004, 0.004) * h / w * (cols - c0) ** 2
            thick = rng.uniform(2.0, 4.0)
            span = np.abs(cols - c0) <= half
            band = (rows >= curve) & (rows < curve + thick) & span & (shadow == 1.0)
            masks[i] |= band
            tissue += band * rng.uniform(0.6, 1.0)
            shadow *= np.where((rows >= curve + thick) & span, rng.uniform(0.05, 0.2), 1.0)
        img = np.clip(tissue * shadow * rng.uniform(0.7, 1.2), 0, 1)
        images[i] = (np.sqrt(img) * 255).astype(np.uint8)
    return images, masks


def random_crops(images: np.ndarray, masks: np.ndarray, size: int, rng: np.random.Generator,
                 p_bone: float = 0.8) -> tuple[np.ndarray, np.ndarray]:
    """(N, size, size) windows of (N, H, W) frames; with probability ``p_bone`` a window
    is centred near a bone pixel, so the rare bone lines are seen often."""
    n, h, w = images.shape
    if not 1 <= size <= min(h, w):
        raise ValueError(f"size must be in [1, {min(h, w)}], got {size}")
    out_i = np.empty((n, size, size), images.dtype)
    out_m = np.empty((n, size, size), masks.dtype)
    for k in range(n):
        rr, cc = np.nonzero(masks[k])
        if len(rr) and rng.random() < p_bone:
            j = rng.integers(len(rr))
            r0 = rr[j] - size // 2 + rng.integers(-size // 4, size // 4 + 1)
            c0 = cc[j] - size // 2 + rng.integers(-size // 4, size // 4 + 1)
        else:
            r0, c0 = rng.integers(0, h - size + 1), rng.integers(0, w - size + 1)
        r0 = int(np.clip(r0, 0, h - size))
        c0 = int(np.clip(c0, 0, w - size))
        out_i[k] = images[k, r0:r0 + size, c0:c0 + size]
        out_m[k] = masks[k, r0:r0 + size, c0:c0 + size]
    return out_i, out_m
