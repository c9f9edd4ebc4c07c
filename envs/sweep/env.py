"""LumbarSweepEnv: a force-controlled robotic ultrasound sweep with perception and shape
completion inside, as a Gymnasium environment (``RoboUS/LumbarSweep-v1``).

World frame (DESIGN.md), metres: patient prone on a table whose top is z = 0, x to the
patient's left, y cranial, z up (posterior); the L3 body centre at x = y = 0.
"""

from __future__ import annotations

import math
import time
from contextlib import contextmanager
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from envs.sweep.maps import CHANNELS, ScanMaps
from envs.core.labels import LUMBAR
from envs.world.patients import Patient, PatientSource, make_source

PERCEPTION_MODES = ("learned", "oracle")
REWARD_METRICS = ("cd", "f1")
#: Index of each entry of the observation vector.
VECTOR_FIELDS = (
    "probe_x", "probe_y", "orientation", "force_mean", "path_used", "path_left", "steps_used",
    "start_x", "start_y", "end_x", "end_y",
    *(f"points_{lv}" for lv in LUMBAR), *(f"uncertainty_{lv}" for lv in LUMBAR), "force_max",
)
#: Displacements shorter than this (m) move nothing: the step only sets the orientation.
MIN_MOVE_M = 1e-3
#: Default largest fan tilt (rad) of the env's fifth action (30 deg).
DEFAULT_MAX_TILT_RAD = float(np.deg2rad(30.0))
#: Tilts smaller than this (rad) do not fan.
MIN_TILT_RAD = float(np.deg2rad(1.0))
#: Depth (m) below the face at which a fan's image plane moves at the probe speed and
#: frames are taken ``frame_spacing_m`` apart.
TILT_DEPTH_M = 0.04
#: Path budget (m) a fan needs left (the most its face slides), else it is skipped.
TILT_MIN_BUDGET_M = 0.012
#: Length (m) of the gliding approach that makes contact at the start point on reset.
SETTLE_GLIDE_M = 2e-3
_STAGES = ("robot", "bmode", "segmentation", "compounding", "surface", "levels", "completion",
           "uncertainty", "metrics", "maps")


def trajectory_to_actions(trajectory, max_step_m: float = 0.04, stop: bool = True
                          ) -> np.ndarray:
    """The env actions that drive ``trajectory`` (an :class:`envs.world.robot.Trajectory`).

    Each segment is split into the fewest equal pieces whose x and y displacement are
    both within ``max_step_m``; a piece becomes the action
    ``(dx / max_step_m, dy / max_step_m, +1 sagittal | -1 transverse, -1, 0)`` (no
    tilt). With
    ``stop``, a final stop action ``(0, 0, 0, 1, 0)`` ends the episode. The env must start
    at ``trajectory.points_m[0]`` (true after ``reset`` for the protocols of
    :mod:`envs.world.protocols` built from the episode's operator points).

    Returns:
        (n, 5) float32 actions in [-1, 1].
    """
    from envs.world.robot import Trajectory

    if not isinstance(trajectory, Trajectory):
        raise ValueError(f"trajectory must be an envs.world.robot.Trajectory, got "
                         f"{type(trajectory).__name__}")
    if not (np.isfinite(max_step_m) and max_step_m > 0):
        raise ValueError(f"max_step_m must be positive, got {max_step_m}")
    rows = []
    for vec, ori in zip(trajectory.segment_vectors_m, trajectory.orientations, strict=True):
        n = max(1, math.ceil(float(np.abs(vec).max()) / max_step_m - 1e-9))
        piece = vec / n / max_step_m
        rot = 1.0 if ori == "sagittal" else -1.0
        rows.extend([[piece[0], piece[1], rot, -1.0, 0.0]] * n)
    if stop:
        rows.append([0.0, 0.0, 0.0, 1.0, 0.0])
    return np.clip(np.asarray(rows, dtype=np.float32), -1.0, 1.0)


def level_metrics(pred_m: np.ndarray, truth_m: np.ndarray, norm, emd_points: int = 256,
                  truth_tree=None, emd: bool = True) -> dict[str, float | None]:
    """The figures of :func:`completion.metrics.all_metrics` from one pair of k-d tree
    queries and one matching.

    The paper's normalisation is a translation and a uniform scale, so distances in its
    units are the metric distances times ``norm.scale_per_m``; computing them once in
    metres gives both unit systems at a sixth of the cost.

    Args:
        pred_m, truth_m: (N, 3) and (M, 3) world metres.
        norm: the :class:`completion.metrics.Normalization` of the level's partial.
        emd_points: points per cloud of the exact EMD matching.
        truth_tree: a ``scipy.spatial.cKDTree`` of ``truth_m``, when already built.
        emd: compute the EMD (the costliest figure: an exact matching); None without.

    Returns:
        ``cd``, ``emd``, ``f1`` (paper units) and ``cd_mm``, ``emd_mm``, ``f1_mm``.
    """
    from scipy.spatial import cKDTree

    from completion.metrics import F1_THRESHOLD_SQ

    d1 = (truth_tree if truth_tree is not None else cKDTree(truth_m)).query(pred_m)[0]
    d2 = cKDTree(pred_m).query(truth_m)[0]
    s = float(norm.scale_per_m)
    sq = float(np.mean(d1**2) + np.mean(d2**2))

    def f1(thr_m: float) -> float:
        p, r = float(np.mean(d1 < thr_m)), float(np.mean(d2 < thr_m))
        return 0.0 if p + r == 0 else 2 * p * r / (p + r)

    out = {"cd": sq * s * s * 1e4, "emd": None, "f1": f1(math.sqrt(F1_THRESHOLD_SQ) / s),
           "cd_mm": math.sqrt(0.5 * sq) * 1e3, "emd_mm": None, "f1_mm": f1(1e-3)}
    if emd:
        out.update(level_emd(pred_m, truth_m, s, emd_points))
    return out


def level_emd(pred_m: np.ndarray, truth_m: np.ndarray, scale_per_m: float,
              emd_points: int = 256) -> dict[str, float]:
    """``emd`` (paper units, ``scale_per_m`` of the level's normalisation) and ``emd_mm``
    of one exact matching of ``emd_points`` points per cloud (world metres in)."""
    from completion.metrics import matched_distances

    matched = float(matched_distances(pred_m, truth_m, emd_points).mean())
    return {"emd": matched * float(scale_per_m), "emd_mm": matched * 1e3}


class LumbarSweepEnv(gym.Env):
    """Robotic ultrasound of the lumbar spine: choose the next sweep segment.

    ## Description
    A KUKA iiwa 14 (MuJoCo) holds a curvilinear probe on the back of a prone patient
    under 5 N force control. Each step sweeps one straight segment across the skin
    (the probe stays in contact from one segment to the next; it lifts and makes
    contact again only where the probe turns between transverse and sagittal);
    the frames acquired on it (one per ``frame_spacing_m`` travelled) are simulated
    (B-mode), segmented (U-Net, or the true masks in ``perception="oracle"``),
    compounded into a 3D bone volume, turned into surface points, split into
    vertebra levels (PointNet, or the nearest true bone in oracle mode), and each
    level whose partial cloud changed is completed again by the shape-completion
    network, with its uncertainty from sampled completions. The agent is rewarded for
    how much the completed shapes of L1-L5 improve per metre of probe path.

    ## Action Space
    ``Box(-1, 1, (5,), float32)``; values outside [-1, 1] are clipped, NaN or inf
    raise ``ValueError``.

    | Num | Action                                    | Min | Max | Unit                 |
    |-----|-------------------------------------------|-----|-----|----------------------|
    | 0   | displacement along world x (to the left)  | -1  | 1   | x ``max_step_m`` (m) |
    | 1   | displacement along world y (cranial)      | -1  | 1   | x ``max_step_m`` (m) |
    | 2   | probe orientation: > 0 sagittal, else transverse | -1 | 1 | -              |
    | 3   | stop: > 0 ends the episode without moving | -1  | 1   | -                    |
    | 4   | tilt before the segment (fan in place)    | -1  | 1   | x ``max_tilt_rad``   |

    A tilt of 1 deg or more first rocks the probe in place about its array axis to
    that angle and back (:meth:`envs.world.robot.RobotSim.tilt_sweep`, the sonographer's
    fan), in the orientation the probe has before the step, acquiring frames as the
    image plane sweeps the tissue beyond the probe: with the probe transverse, positive
    tilts the beam cranially, negative caudally. The
    probe pivots where it stands; twice the farthest its face slides across the skin
    meanwhile (a few millimetres) counts as path, and with less than 12 mm of path
    left the fan is skipped.

    A displacement shorter than 1 mm moves nothing (the step only sets the
    orientation). A segment that would leave the scan region is cut at its edge and
    ends the episode; one longer than the path left is cut to it.
    :func:`trajectory_to_actions` turns a scripted :class:`envs.world.robot.Trajectory`
    into actions (and :meth:`scripted_actions` the protocol of the episode).

    ## Observation Space
    ``Dict`` (usable by stable-baselines3's ``MultiInputPolicy``):

    - ``"maps"``: ``Box(0, 255, (4, H, W), uint8)``, ``H, W = map_shape``, top-down
      over the scan region (row 0 cranial, column 0 the patient's right), see
      :mod:`envs.sweep.maps`:

      | Channel | Map                   | Encoding                                       |
      |---------|-----------------------|------------------------------------------------|
      | 0       | coverage of the back  | 255 where an image plane passed                |
      | 1       | observed bone surface | depth below the start contact, 1..255 over 12 cm; 0 none |
      | 2       | completed shape       | same encoding                                  |
      | 3       | completion uncertainty| spread of sampled completions, 1..255 over 5 mm |

    - ``"vector"``: ``Box(-1, 1, (22,), float32)`` (fields in :data:`VECTOR_FIELDS`):

      | Num   | Observation                                  | Unit / scale                 |
      |-------|----------------------------------------------|------------------------------|
      | 0-1   | probe x, y                                   | region mapped to [-1, 1]     |
      | 2     | orientation                                  | -1 transverse, +1 sagittal   |
      | 3     | mean measured force on the last segment      | / ``force_limit_n``          |
      | 4-5   | path used, path left                         | / the episode's path budget  |
      | 6     | steps used                                   | / ``max_steps``              |
      | 7-10  | operator's start and end points (x, y)       | region mapped to [-1, 1]     |
      | 11-15 | observed points per level L1..L5             | / ``n_surface_points``       |
      | 16-20 | mean completion spread per level L1..L5      | / 5 mm, 1 for unseen levels  |
      | 21    | largest measured force on the last segment   | / ``force_limit_n``          |

    Ground truth never enters the observation: forces, poses and path are what the
    robot measures, the rest comes from the perception chain.

    ## Rewards
    ``reward = quality_weight * (Q_t - Q_{t-1}) - path_cost_per_m * path_m``, with
    ``Q = mean over L1..L5 of q_level``. For ``reward_metric="cd"`` (default),
    ``q = exp(-CD_mm / cd_scale_mm)`` with CD_mm the RMS Chamfer distance (mm) of
    the completed level to its true surface; for ``"f1"``, ``q`` is the paper's F1
    (1 mm). A level not yet seen has ``q = 0``. ``Q`` lies in [0, 1] whatever the
    completion network, so the reward is well defined with any completer. ``info``
    holds each term (``reward_quality``, ``reward_path``).

    ## Starting State
    A patient is drawn from the pool with the seeded ``np_random`` (or named by
    ``options["patient"]``); the operator's two points for ``protocol`` (or
    ``options["protocol"]``) come from :func:`envs.world.protocols.operator_points`; the
    robot makes contact at the start point (a 2 mm glide towards it); the compounded
    volume is empty.

    ## Episode End
    Termination: the stop action; a fault of the force-controlled sweep
    (``"force_limit"``, ``"contact_lost"``, ``"unreachable"``); leaving the scan region
    (``"left_region"``). Truncation: path budget (``"path_budget"``: less than 1 mm
    left) or step budget (``"step_budget"``) spent. ``info["end_reason"]`` says which.
    The path budget is ``path_budget_m``, or with ``protocol_budget`` that multiple of
    the path the episode's protocol plans between its operator points
    (``info["path_budget_m"]``), so that a policy can be held to the path of the scan it
    is compared with. When the episode ends, every level completed from an earlier
    surface is completed again from the last one, so the final shapes use all the data.

    ## Info
    ``levels`` (per level: ``cd``, ``emd``, ``f1`` in the paper's units, ``cd_mm``,
    ``emd_mm``, ``f1_mm``, ``quality``, ``n_points``, ``uncertainty_mm``, ``seen``;
    metrics ``None`` while unseen; ``emd`` and ``emd_mm``, an exact matching and the
    costliest figure, only once the episode has ended), ``quality``, ``reward_quality``,
    ``reward_path``, ``path_m``, ``path_left_m``, ``path_budget_m``, ``scan_time_s``
    (simulated time of the motion along the segments, s), ``step_path_m``, ``steps``,
    ``frames``, ``frames_step``, ``force_mean_n``, ``force_max_n``, ``force_min_n`` (last segment),
    ``episode_force_max_n``, ``end_reason``, ``patient``, ``protocol``. The wall time per
    stage of the last step is ``env.unwrapped.timings`` (seconds; with a completer that
    has ``complete_with_uncertainty`` (the shipped one: posterior draws through its
    coarse decoder) or ``complete_and_sample`` the uncertainty draws are timed under
    ``completion`` and ``uncertainty`` stays 0); it enters ``info``
    as ``timings_s`` only with ``timings_in_info=True`` because it differs between
    identical runs.

    ## Arguments
    | Argument | Type | Default | Meaning |
    |---|---|---|---|
    | ``patients`` | source, "synthetic", "phantom", paths | "synthetic" | :mod:`envs.world.patients` |
    | ``perception`` | str | "learned" | "learned" (U-Net, PointNet) or "oracle" (truth) |
    | ``protocol`` | str | "zigzag" | whose operator points start the episode |
    | ``probe`` | CurvilinearProbe | 64 lines, 128 x 128 | probe and image size |
    | ``max_step_m`` | float | 0.04 | largest displacement per axis and step (m) |
    | ``max_tilt_rad`` | float | 0.52 | largest tilt of a fan (rad, 30 deg) |
    | ``max_steps`` | int | 50 | step budget |
    | ``path_budget_m`` | float | 1.0 | path budget (m) |
    | ``protocol_budget`` | float | None | budget: this x the protocol's planned path |
    | ``speed_m_s`` | float | 0.03 | probe speed along the skin (m/s) |
    | ``accel_m_s2`` | float | 0.1 | acceleration at segment ends (m/s^2) |
    | ``frame_spacing_m`` | float | 0.002 | distance between acquired frames (m) |
    | ``force_n``, ``force_limit_n`` | float | 5, 15 | contact force and its limit (N) |
    | ``quality_weight`` | float | 1.0 | weight of the quality gain |
    | ``path_cost_per_m`` | float | 0.2 | cost per metre of path |
    | ``reward_metric`` | str | "cd" | "cd" or "f1" |
    | ``cd_scale_mm`` | float | 5.0 | CD scale of the "cd" quality |
    | ``n_surface_points`` | int | 4096 | surface points drawn from the volume |
    | ``uncertainty_samples`` | int | 2 | posterior draws per changed level (0: none) |
    | ``recomplete_tol`` | float | 0.2 | relative point-count change re-completing a level |
    | ``map_shape`` | (int, int) | (96, 48) | map rows (y) and columns (x) |
    | ``compound_spacing_m`` | float | 0.001 | voxel size of the compounded volume (m) |
    | ``operator_error_m`` | float | 0.003 | std of the operator's placement error (m) |
    | ``tracking_noise_m`` | float | 0.0 | std of the tracked-pose noise (m) |
    | ``segmenter``, ``level_classifier``, ``completer`` | | ``.pretrained()`` | stages |
    | ``device`` | str | "cpu" | torch device of simulator and networks |
    | ``render_mode`` | str | None | "rgb_array": B-mode with overlay beside a 3D view |
    | ``render_size`` | int | 256 | height and width (px) of each panel |
    | ``timings_in_info`` | bool | False | add ``timings_s`` to ``info`` |
    | ``emd_points`` | int | 256 | points of the exact EMD matching |
    | ``speckle_seed`` | int | 0 | scatterer texture of the simulator |

    ## Version History
    - v0: first version.
    - v1: a fifth action, the tilt of a fan in place before the segment; the skin stays
      level cranial of L1 (the torso goes on above the modelled bones).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(self, patients: PatientSource | str | list = "synthetic",
                 perception: str = "learned", protocol: str = "zigzag", probe=None,
                 max_step_m: float = 0.04, max_tilt_rad: float = DEFAULT_MAX_TILT_RAD,
                 max_steps: int = 50, path_budget_m: float = 1.0,
                 protocol_budget: float | None = None,
                 speed_m_s: float = 0.03, accel_m_s2: float = 0.1,
                 frame_spacing_m: float = 2e-3,
                 force_n: float = 5.0, force_limit_n: float = 15.0,
                 quality_weight: float = 1.0, path_cost_per_m: float = 0.2,
                 reward_metric: str = "cd", cd_scale_mm: float = 5.0,
                 n_surface_points: int = 4096, uncertainty_samples: int = 2,
                 recomplete_tol: float = 0.2, map_shape: tuple[int, int] = (96, 48),
                 compound_spacing_m: float = 1e-3, operator_error_m: float = 0.003,
                 tracking_noise_m: float = 0.0, segmenter=None, level_classifier=None,
                 completer=None, device: str = "cpu", render_mode: str | None = None,
                 render_size: int = 256, timings_in_info: bool = False,
                 emd_points: int = 256, speckle_seed: int = 0) -> None:
        from envs.world.protocols import PROTOCOLS
        from envs.world.robot import MAX_TILT_RAD
        from envs.world.ultrasound import CurvilinearProbe, env_probe

        if perception not in PERCEPTION_MODES:
            raise ValueError(f"perception must be one of {PERCEPTION_MODES}, got {perception!r}")
        if protocol not in PROTOCOLS:
            raise ValueError(f"protocol must be one of {PROTOCOLS}, got {protocol!r}")
        if reward_metric not in REWARD_METRICS:
            raise ValueError(f"reward_metric must be one of {REWARD_METRICS}, "
                             f"got {reward_metric!r}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or one of "
                             f"{self.metadata['render_modes']}, got {render_mode!r}")
        for name, val, lo, hi in (("max_step_m", max_step_m, 0.0, 0.2),
                                  ("max_tilt_rad", max_tilt_rad, 0.0, MAX_TILT_RAD),
                                  ("path_budget_m", path_budget_m, 0.0, 20.0),
                                  ("speed_m_s", speed_m_s, 0.0, 0.1),
                                  ("accel_m_s2", accel_m_s2, 0.0, 10.0),
                                  ("frame_spacing_m", frame_spacing_m, 0.0, 0.02),
                                  ("force_n", force_n, 0.0, 30.0),
                                  ("cd_scale_mm", cd_scale_mm, 0.0, 1e3),
                                  ("compound_spacing_m", compound_spacing_m, 0.0, 0.005)):
            if not (np.isfinite(val) and lo < val <= hi):
                raise ValueError(f"{name} must be in ({lo}, {hi}], got {val}")
        if protocol_budget is not None and not (
                isinstance(protocol_budget, (int, float, np.floating))
                and not isinstance(protocol_budget, bool) and np.isfinite(protocol_budget)
                and 0 < protocol_budget <= 10):
            raise ValueError(f"protocol_budget must be None or in (0, 10], got "
                             f"{protocol_budget!r}")
        if not (np.isfinite(force_limit_n) and force_limit_n > force_n):
            raise ValueError(f"force_limit_n ({force_limit_n}) must exceed force_n ({force_n})")
        for name, val in (("quality_weight", quality_weight),
                          ("path_cost_per_m", path_cost_per_m),
                          ("operator_error_m", operator_error_m),
                          ("tracking_noise_m", tracking_noise_m),
                          ("recomplete_tol", recomplete_tol)):
            if not (np.isfinite(val) and val >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {val}")
        for name, val, lo in (("max_steps", max_steps, 1), ("n_surface_points",
                              n_surface_points, 64), ("uncertainty_samples",
                              uncertainty_samples, 0), ("render_size", render_size, 32),
                              ("emd_points", emd_points, 8)):
            if isinstance(val, bool) or not isinstance(val, (int, np.integer)) or val < lo:
                raise ValueError(f"{name} must be an integer >= {lo}, got {val!r}")
        if uncertainty_samples == 1:
            raise ValueError("uncertainty_samples must be 0 or >= 2 (a spread needs two draws)")
        map_shape = tuple(int(v) for v in map_shape)
        if len(map_shape) != 2 or min(map_shape) < 36:
            raise ValueError(f"map_shape must be two integers >= 36 (the CNN's smallest "
                             f"input), got {map_shape}")
        probe = env_probe() if probe is None else probe
        if not isinstance(probe, CurvilinearProbe):
            raise ValueError(f"probe must be an envs.world.ultrasound.CurvilinearProbe, got "
                             f"{type(probe).__name__}")

        self.source = make_source(patients)
        self.perception, self.protocol, self.probe = perception, protocol, probe
        self.max_step_m, self.max_steps = float(max_step_m), int(max_steps)
        self.max_tilt_rad = float(max_tilt_rad)
        self.path_budget_m, self.speed_m_s = float(path_budget_m), float(speed_m_s)
        self.protocol_budget = None if protocol_budget is None else float(protocol_budget)
        self.budget_m = self.path_budget_m
        self.accel_m_s2 = float(accel_m_s2)
        self.frame_spacing_m = float(frame_spacing_m)
        self.force_n, self.force_limit_n = float(force_n), float(force_limit_n)
        self.quality_weight, self.path_cost_per_m = float(quality_weight), float(path_cost_per_m)
        self.reward_metric, self.cd_scale_mm = reward_metric, float(cd_scale_mm)
        self.n_surface_points = int(n_surface_points)
        self.uncertainty_samples = int(uncertainty_samples)
        self.recomplete_tol, self.map_shape = float(recomplete_tol), map_shape
        self.compound_spacing_m = float(compound_spacing_m)
        self.operator_error_m, self.tracking_noise_m = float(operator_error_m), \
            float(tracking_noise_m)
        self.device, self.render_mode, self.render_size = device, render_mode, int(render_size)
        self.timings_in_info, self.emd_points = bool(timings_in_info), int(emd_points)
        self.speckle_seed = int(speckle_seed)
        self.segmenter, self.level_classifier, self.completer = self._components(
            segmenter, level_classifier, completer)

        self.action_space = spaces.Box(-1.0, 1.0, shape=(5,), dtype=np.float32)
        self.observation_space = spaces.Dict({
            "maps": spaces.Box(0, 255, shape=(len(CHANNELS), *map_shape), dtype=np.uint8),
            "vector": spaces.Box(-1.0, 1.0, shape=(len(VECTOR_FIELDS),), dtype=np.float32),
        })
        self._fan_px = self._fan_pixels()
        self._renderer = None
        self.timings: dict[str, float] = dict.fromkeys(_STAGES, 0.0)
        self.patient: Patient | None = None

    # ------------------------------------------------------------------ set-up
    def _components(self, segmenter, level_classifier, completer):
        """The injected stages, or the shipped ones (a clear error when their weights are
        missing)."""
        from envs.core.io import WeightsError

        def load(what: str, kwarg: str, loader):
            try:
                return loader()
            except WeightsError as exc:
                raise WeightsError(f"LumbarSweepEnv needs the trained {what}: {exc}. Train it, "
                                   f"or pass {kwarg}=... (any object with the same "
                                   f"methods).") from exc

        if completer is None:
            from completion.model import ShapeCompleter

            completer = load("shape-completion network", "completer", ShapeCompleter.pretrained)
        if self.perception == "learned":
            if segmenter is None:
                from perception.segmentation import BoneSegmenter

                segmenter = load("bone segmentation U-Net", "segmenter",
                                 lambda: BoneSegmenter.pretrained(device=self.device))
            if level_classifier is None:
                from perception.levels import LevelClassifier

                level_classifier = load("vertebra level PointNet", "level_classifier",
                                        lambda: LevelClassifier.pretrained(device=self.device))
        for name, obj, meth in (("completer", completer, "complete"),
                                ("segmenter", segmenter, "predict"),
                                ("level_classifier", level_classifier, "predict")):
            if obj is not None and not callable(getattr(obj, meth, None)):
                raise ValueError(f"{name} must have a {meth}() method, got {type(obj).__name__}")
        return segmenter, level_classifier, completer

    def _fan_pixels(self) -> np.ndarray:
        """(4, P) homogeneous (col, row, 0, 1) image pixels spread over the fan, whose
        top-down footprint marks the coverage map."""
        mask = np.asarray(self.probe.fan_mask, dtype=bool)
        rows, cols = np.nonzero(mask[::8, ::8])
        px = np.stack([cols * 8.0, rows * 8.0, np.zeros(len(rows)), np.ones(len(rows))])
        return px

    # ------------------------------------------------------------------ reset
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        from envs.world.protocols import PROTOCOLS, operator_points
        from perception.compounding import Compounder

        super().reset(seed=seed)
        options = dict(options or {})
        unknown = set(options) - {"patient", "protocol"}
        if unknown:
            raise ValueError(f"unknown reset options {sorted(unknown)}; use 'patient', "
                             f"'protocol'")
        protocol = options.get("protocol", self.protocol)
        if protocol not in PROTOCOLS:
            raise ValueError(f"options['protocol'] must be one of {PROTOCOLS}, got {protocol!r}")
        self.patient = (self.source.get(options["patient"]) if "patient" in options
                        else self.source.draw(self.np_random))
        self.episode_protocol = protocol
        region = self.patient.region_m
        start, end = operator_points(self.patient.spine, protocol, rng=self.np_random,
                                     error_m=self.operator_error_m)
        self.start_xy = np.clip(start[:2], region[0], region[1])
        self.end_xy = np.clip(end[:2], region[0], region[1])
        self.xy = self.start_xy.copy()
        self.budget_m = self.path_budget_m
        if self.protocol_budget is not None:
            from envs.world.protocols import make

            planned = make(protocol, [*self.start_xy, 0.0], [*self.end_xy, 0.0]).length_m
            self.budget_m = min(self.path_budget_m, self.protocol_budget * planned)
        self.orientation = "transverse"
        sweep = self._settle()
        self.z_ref_m = float(sweep.T_world_probe[-1, 2, 3])
        self.maps = ScanMaps(region, self.map_shape, self.z_ref_m)
        self.compounder = Compounder(spacing_m=self.compound_spacing_m,
                                     slice_thickness_m=self.frame_spacing_m)
        self.points_m = np.zeros((0, 3))
        self._crops: dict[str, Any] = {}  # level name -> LevelCrop of the last surface
        self._surface_version = 0  # surfaces extracted this episode
        self.levels_state: dict[str, dict[str, Any]] = {}
        self.quality = 0.0
        self.path_m, self.steps, self.frames = 0.0, 0, 0
        self.scan_time_s = 0.0
        self.last_force = (sweep.force_mean_n, sweep.force_max_n, sweep.force_min_n)
        self.episode_force_max_n = float(sweep.force_max_n)
        self.last_qpos = sweep.qpos[-1].copy()
        self.last_image: np.ndarray | None = None
        self.last_T_world_image: np.ndarray | None = None
        self.end_reason: str | None = None
        self.timings = dict.fromkeys(_STAGES, 0.0)
        return self._obs(), self._info(0.0, 0.0, 0.0, 0)

    def _settle(self):
        """Make contact at the start point: a short glide that ends on it."""
        from envs.world.robot import Trajectory

        region = self.patient.region_m
        toward = self.end_xy - self.start_xy
        norm = float(np.linalg.norm(toward))
        direction = toward / norm if norm > 1e-6 else np.array([0.0, -1.0])
        before = np.clip(self.start_xy - SETTLE_GLIDE_M * direction, region[0], region[1])
        if np.linalg.norm(before - self.start_xy) < 5e-4:
            before = np.clip(self.start_xy + SETTLE_GLIDE_M * direction, region[0], region[1])
            self.xy = self.start_xy = before.copy()
            before = np.clip(before + SETTLE_GLIDE_M * direction, region[0], region[1])
        traj = Trajectory(np.array([[*before, 0.0], [*self.start_xy, 0.0]]), ("transverse",))
        sweep = self._follow(traj)
        if sweep.stopped_reason is not None or sweep.n_frames == 0:
            raise RuntimeError(f"the robot could not make contact at the start point "
                               f"{np.round(self.start_xy, 4).tolist()} m of patient "
                               f"{self.patient.key} ({sweep.stopped_reason})")
        return sweep

    def _follow(self, traj, continue_contact: bool = False):
        """Sweep ``traj``; with ``continue_contact`` the robot goes on from the contact
        of the previous segment (no lift-off between segments) when the segment starts
        where that one ended in the same orientation."""
        return self.patient.robot.follow(
            traj, speed_m_s=self.speed_m_s, frame_rate_hz=self._frame_rate_hz(),
            accel_m_s2=self.accel_m_s2,
            force_n=self.force_n,
            force_limit_n=self.force_limit_n, tracking_noise_m=self.tracking_noise_m,
            rng=int(self.np_random.integers(2**31)), continue_contact=continue_contact)

    def _frame_rate_hz(self) -> float:
        """Rate (Hz) at which the robot records poses: two per ``frame_spacing_m`` at the
        probe speed, so that :meth:`_acquire` finds a frame in every spacing."""
        return min(self.patient.robot.control_hz, 2.0 * self.speed_m_s / self.frame_spacing_m)

    # ------------------------------------------------------------------ step
    def step(self, action):
        if self.patient is None:
            raise RuntimeError("call reset() before step()")
        if self.end_reason is not None:
            raise RuntimeError(f"the episode has ended ({self.end_reason}); call reset()")
        self.timings = dict.fromkeys(_STAGES, 0.0)
        a = self._check_action(action)
        self.steps += 1
        step_path, frames_step, reason = 0.0, 0, None
        if a[3] > 0:
            reason = "stop"
        else:
            step_path, frames_step, reason = self._tilt(a[4] * self.max_tilt_rad)
            if reason is None:
                path, frames, reason = self._sweep_segment(a)
                step_path, frames_step = step_path + path, frames_step + frames
            if frames_step:
                self._update_shape()
        truncated = False
        if reason is None:
            if self.budget_m - self.path_m < MIN_MOVE_M:  # no move can be made any more
                reason, truncated = "path_budget", True
            elif self.steps >= self.max_steps:
                reason, truncated = "step_budget", True
        if reason is not None:
            self._recomplete(final=True)
            self._final_emd()
        q_prev, self.quality = self.quality, self._total_quality()
        r_quality = self.quality_weight * (self.quality - q_prev)
        r_path = -self.path_cost_per_m * step_path
        terminated = reason is not None and not truncated
        self.end_reason = reason
        info = self._info(r_quality, r_path, step_path, frames_step)
        return self._obs(), float(r_quality + r_path), terminated, truncated, info

    def _check_action(self, action) -> np.ndarray:
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (5,):
            raise ValueError(f"action must have shape (5,), got {a.shape}")
        if not np.isfinite(a).all():
            raise ValueError(f"action must be finite, got {a.tolist()}")
        return np.clip(a, -1.0, 1.0)

    def _tilt(self, angle_rad: float) -> tuple[float, int, str | None]:
        """Fan in place by ``angle_rad`` (nothing below :data:`MIN_TILT_RAD`); returns
        (path m the face rolled, frames, end reason)."""
        if abs(angle_rad) < MIN_TILT_RAD or self.budget_m - self.path_m < TILT_MIN_BUDGET_M:
            return 0.0, 0, None
        t0 = time.perf_counter()
        try:
            sweep = self.patient.robot.tilt_sweep(
                angle_rad, frame_rate_hz=self._frame_rate_hz(),
                rate_rad_s=self.speed_m_s / TILT_DEPTH_M, tracking_noise_m=self.tracking_noise_m,
                rng=int(self.np_random.integers(2**31)))
        except ValueError:
            self.timings["robot"] += time.perf_counter() - t0
            return 0.0, 0, "unreachable"
        self.timings["robot"] += time.perf_counter() - t0
        reason = self._record_forces(sweep)
        if sweep.n_frames == 0:
            return 0.0, 0, reason
        pos = sweep.T_world_probe[:, :3, 3]
        # The face slides out and back while it rocks: count twice its farthest excursion
        # across the skin (the control loop's sub-millimetre jitter is not travel).
        moved = 2.0 * float(np.linalg.norm(pos[:, :2] - pos[0, :2], axis=1).max())
        self.path_m += moved
        self.scan_time_s += float(sweep.times_s[-1])
        # Frames one frame_spacing_m apart where the image plane moves: at TILT_DEPTH_M.
        deep = pos + TILT_DEPTH_M * sweep.T_world_probe[:, :3, 2]
        return moved, self._acquire(sweep, deep), reason

    def _record_forces(self, sweep) -> str | None:
        """Keep the sweep's force figures and last posture; its fault, if any."""
        self.last_force = (sweep.force_mean_n, sweep.force_max_n, sweep.force_min_n)
        if sweep.n_frames:
            self.episode_force_max_n = max(self.episode_force_max_n, float(sweep.force_max_n))
            self.last_qpos = sweep.qpos[-1].copy()
        return sweep.stopped_reason

    def _sweep_segment(self, a: np.ndarray) -> tuple[float, int, str | None]:
        """Move along the commanded segment; returns (path m, frames, end reason)."""
        from envs.world.robot import Trajectory

        self.orientation = "sagittal" if a[2] > 0 else "transverse"
        region = self.patient.region_m
        target = self.xy + a[:2] * self.max_step_m
        clipped = np.clip(target, region[0], region[1])
        reason = "left_region" if np.linalg.norm(clipped - target) > 1e-9 else None
        d = clipped - self.xy
        length = float(np.linalg.norm(d))
        left = self.budget_m - self.path_m
        if length > left:
            length = max(left, 0.0)
            d *= length / max(float(np.linalg.norm(d)), 1e-12)
        if length < MIN_MOVE_M:
            return 0.0, 0, reason
        target = self.xy + d
        traj = Trajectory(np.array([[*self.xy, 0.0], [*target, 0.0]]), (self.orientation,))
        t0 = time.perf_counter()
        try:
            sweep = self._follow(traj, continue_contact=True)
        except ValueError:
            self.timings["robot"] += time.perf_counter() - t0
            return 0.0, 0, "unreachable"
        self.timings["robot"] += time.perf_counter() - t0
        self._record_forces(sweep)
        if sweep.stopped_reason is None:
            moved, self.xy = length, target
        else:
            reason = sweep.stopped_reason
            if sweep.n_frames:
                pos = sweep.T_world_probe[-1, :2, 3]
                moved = float(np.linalg.norm(pos - self.xy))
                self.xy = np.clip(pos, region[0], region[1])
            else:
                moved = 0.0
        self.path_m += moved
        if sweep.n_frames:
            self.scan_time_s += float(sweep.times_s[-1])
        frames = self._acquire(sweep)
        return moved, frames, reason

    def _acquire(self, sweep, along: np.ndarray | None = None) -> int:
        """Simulate, segment and compound the frames one ``frame_spacing_m`` apart along
        ``along`` ((N, 3) world points per recorded frame; default the probe origin)."""
        from envs.world.ultrasound import simulate_bmode

        if sweep.n_frames == 0:
            return 0
        pos = sweep.T_world_probe[:, :3, 3] if along is None else along
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pos, axis=0), axis=1))])
        bins = np.floor(s / self.frame_spacing_m)
        sel = np.flatnonzero(np.diff(np.concatenate([[-1.0], bins])) > 0)
        sel = sel[sweep.in_contact[sel]]
        if len(sel) == 0:
            return 0
        t0 = time.perf_counter()
        # Oracle perception reads the true masks: the B-mode pixels are then made only
        # for the last frame (render_mode and last_image); pixels do not change masks.
        oracle = self.perception == "oracle"
        res = simulate_bmode(self.patient.phantom, sweep.T_world_probe[sel], self.probe,
                             seed=self.speckle_seed, device=self.device, pixels=not oracle)
        keep = res.in_contact
        if not keep.any():
            self.timings["bmode"] += time.perf_counter() - t0
            return 0
        images, T_img = res.images[keep], res.T_world_image[keep]
        if oracle:
            last = sel[np.flatnonzero(keep)[-1]]
            images[-1] = simulate_bmode(self.patient.phantom, sweep.T_world_probe[last],
                                        self.probe, seed=self.speckle_seed,
                                        device=self.device).images[0]
        t1 = time.perf_counter()
        masks = (res.bone_masks[keep] if oracle
                 else np.asarray(self.segmenter.predict(images), dtype=bool))
        t2 = time.perf_counter()
        self.compounder.add(masks, T_img)
        t3 = time.perf_counter()
        foot = np.einsum("nij,jp->npi", T_img[:, :3], self._fan_px)
        self.maps.add_coverage(foot[..., :2].reshape(-1, 2))
        for stage, dt in (("bmode", t1 - t0), ("segmentation", t2 - t1),
                          ("compounding", t3 - t2), ("maps", time.perf_counter() - t3)):
            self.timings[stage] += dt
        self.last_image, self.last_T_world_image = images[-1].copy(), T_img[-1].copy()
        self.frames += int(keep.sum())
        return int(keep.sum())

    # ------------------------------------------------------------------ perception
    def _update_shape(self) -> None:
        """Surface points, levels, and completion of the levels whose partial changed by
        more than ``recomplete_tol`` of its points."""
        from perception.levels import level_crops
        from perception.surface import extract_surface_points

        t0 = time.perf_counter()
        pts = extract_surface_points(self.compounder, n=self.n_surface_points)
        t1 = time.perf_counter()
        self.timings["surface"] = t1 - t0
        self.points_m = pts
        if len(pts) == 0:
            return
        labels = (self.patient.nearest_levels(pts) if self.perception == "oracle"
                  else np.asarray(self.level_classifier.predict(pts), dtype=np.int64))
        self._crops = {LUMBAR[k - 1]: crop for k, crop in level_crops(pts, labels).items()
                       if LUMBAR[k - 1] in self.patient.truth_m}
        self._surface_version += 1
        self.timings["levels"] = time.perf_counter() - t1
        self._recomplete(final=False)
        t2 = time.perf_counter()
        self.maps.set_surface(pts)
        self.timings["maps"] += time.perf_counter() - t2

    def _final_emd(self) -> None:
        """The EMD of every level's final shape (left out during the episode: the reward
        does not use it, and its exact matching is the costliest figure)."""
        t0 = time.perf_counter()
        for name, state in self.levels_state.items():
            if state["metrics"]["emd"] is None:
                state["metrics"].update(level_emd(state["completion"], self.patient.truth_m[name],
                                                  state["scale_per_m"], self.emd_points))
        self.timings["metrics"] += time.perf_counter() - t0

    def _recomplete(self, final: bool) -> None:
        """Complete the levels of the last surface whose partial changed by more than
        ``recomplete_tol`` of its points, or with ``final`` every level completed from
        an earlier surface (the episode's final shapes use all the data)."""
        changed: list[tuple[str, np.ndarray, int]] = []
        for name, crop in self._crops.items():
            prev = self.levels_state.get(name)
            stale = prev is None or (prev["surface_version"] != self._surface_version if final
                                     else abs(crop.n_level - prev["n_points"])
                                     > self.recomplete_tol * max(prev["n_points"], 1))
            if stale:
                changed.append((name, self.points_m[crop.indices], crop.n_level))
        if not changed:
            return
        self._complete(changed, sample=not final)
        t0 = time.perf_counter()
        done = list(self.levels_state.values())
        self.maps.set_completion(np.concatenate([s["completion"] for s in done]),
                                 np.concatenate([s["spread"] for s in done]))
        self.timings["maps"] += time.perf_counter() - t0

    def _complete(self, changed: list[tuple[str, np.ndarray, int]], sample: bool = True
                  ) -> None:
        """Complete the ``changed`` levels ((name, partial world m, own points)) and score
        them; without ``sample`` no posterior draws are made and each level keeps the
        spread of its previous completion (the final pass of an episode, whose
        observation no action follows)."""
        from completion.metrics import Normalization
        from completion.partial import resample

        t0 = time.perf_counter()
        n_in = getattr(getattr(self.completer, "config", None), "n_in", None)
        partials = [p if n_in is None else resample(p, n_in, np.random.default_rng(0))
                    for _, p, _ in changed]
        names = [c[0] for c in changed]
        k = self.uncertainty_samples if sample else 0
        t1 = None
        draws: list = [None] * len(changed)
        spreads: list | None = None
        if k and callable(getattr(self.completer, "complete_with_uncertainty", None)):
            # One encoder pass; the draws through the coarse decoder only.
            with self._seeded_torch():
                outs, spreads = self.completer.complete_with_uncertainty(partials, names, k)
        elif k and callable(getattr(self.completer, "complete_and_sample", None)):
            # One encoder pass and one decoder batch for means and draws.
            with self._seeded_torch():
                outs, draws = self.completer.complete_and_sample(partials, names, k)
        else:
            if callable(getattr(self.completer, "complete_many", None)):
                outs = self.completer.complete_many(partials, names)
            else:
                outs = [self.completer.complete(p, lv)
                        for p, lv in zip(partials, names, strict=True)]
            t1 = time.perf_counter()
            if k and callable(getattr(self.completer, "sample", None)):
                with self._seeded_torch():
                    draws = [self.completer.sample(p, k, level=lv)
                             for p, lv in zip(partials, names, strict=True)]
        if spreads is None:
            spreads = []
            for out, d in zip(outs, draws, strict=True):
                d = None if d is None else np.asarray(d)
                spreads.append(np.linalg.norm(d.std(axis=0), axis=1)
                               if d is not None and d.shape[1:] == np.shape(out)
                               else np.zeros(len(out)))
            if not sample:
                for i, (name, _, _) in enumerate(changed):
                    prev = self.levels_state.get(name)
                    if prev is not None and len(prev["spread"]) == len(spreads[i]):
                        spreads[i] = prev["spread"]
        t1 = time.perf_counter() if t1 is None else t1
        t2 = time.perf_counter()
        for (name, partial, n_level), out, spread in zip(changed, outs, spreads, strict=True):
            out = np.asarray(out, dtype=np.float64)
            if out.ndim != 2 or out.shape[1] != 3 or not np.isfinite(out).all() or not len(out):
                raise RuntimeError(f"the completer returned an invalid cloud for {name}: "
                                   f"shape {out.shape}")
            norm = Normalization.from_partial(partial)
            m = level_metrics(out, self.patient.truth_m[name], norm, self.emd_points,
                              truth_tree=self.patient.truth_tree[name], emd=False)
            self.levels_state[name] = {
                "n_points": int(n_level), "completion": out, "spread": spread,
                "surface_version": self._surface_version,
                "scale_per_m": float(norm.scale_per_m),
                "metrics": {k: None if v is None else float(v) for k, v in m.items()},
                "uncertainty_mm": float(spread.mean() * 1e3)}
        for stage, dt in (("completion", t1 - t0), ("uncertainty", t2 - t1),
                          ("metrics", time.perf_counter() - t2)):
            self.timings[stage] += dt

    @contextmanager
    def _seeded_torch(self):
        """Torch's global generator, which the completer draws from, seeded from the
        episode's generator (so that equal seeds give equal observations) and restored
        afterwards."""
        import torch

        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(int(self.np_random.integers(2**31)))
            yield

    def _level_quality(self, name: str) -> float:
        state = self.levels_state.get(name)
        if state is None:
            return 0.0
        m = state["metrics"]
        if self.reward_metric == "f1":
            return float(m["f1"])
        return float(math.exp(-m["cd_mm"] / self.cd_scale_mm))

    def _total_quality(self) -> float:
        return float(np.mean([self._level_quality(lv) for lv in LUMBAR]))

    # ------------------------------------------------------------------ outputs
    def _norm_xy(self, xy: np.ndarray) -> np.ndarray:
        lo, hi = self.patient.region_m
        return 2.0 * (np.asarray(xy) - lo) / (hi - lo) - 1.0

    def _obs(self) -> dict[str, np.ndarray]:
        lim = self.force_limit_n
        counts = [self.levels_state[lv]["n_points"] / self.n_surface_points
                  if lv in self.levels_state else 0.0 for lv in LUMBAR]
        spread = [self.levels_state[lv]["uncertainty_mm"] / 5.0 if lv in self.levels_state
                  else 1.0 for lv in LUMBAR]
        f_mean, f_max, _ = (0.0 if not np.isfinite(v) else v for v in self.last_force)
        vec = np.array([*self._norm_xy(self.xy), 1.0 if self.orientation == "sagittal" else -1.0,
                        f_mean / lim, self.path_m / self.budget_m,
                        (self.budget_m - self.path_m) / self.budget_m,
                        self.steps / self.max_steps, *self._norm_xy(self.start_xy),
                        *self._norm_xy(self.end_xy), *counts, *spread, f_max / lim])
        vec = np.clip(np.nan_to_num(vec, nan=0.0, posinf=1.0, neginf=-1.0), -1.0, 1.0)
        return {"maps": self.maps.observation(), "vector": vec.astype(np.float32)}

    def _info(self, r_quality: float, r_path: float, step_path: float, frames: int) -> dict:
        levels = {}
        for lv in LUMBAR:
            state = self.levels_state.get(lv)
            if state is None:
                levels[lv] = {"seen": False, "quality": 0.0, "n_points": 0,
                              "uncertainty_mm": None,
                              **dict.fromkeys(("cd", "emd", "f1", "cd_mm", "emd_mm", "f1_mm"))}
            else:
                levels[lv] = {"seen": True, "quality": self._level_quality(lv),
                              "n_points": state["n_points"],
                              "uncertainty_mm": state["uncertainty_mm"], **state["metrics"]}
        finite = lambda v: float(v) if np.isfinite(v) else None
        info = {
            "levels": levels, "quality": float(self.quality),
            "reward_quality": float(r_quality), "reward_path": float(r_path),
            "path_m": float(self.path_m), "path_left_m": float(self.budget_m - self.path_m),
            "path_budget_m": float(self.budget_m),
            "scan_time_s": float(self.scan_time_s),
            "step_path_m": float(step_path), "steps": int(self.steps),
            "frames": int(self.frames), "frames_step": int(frames),
            "force_mean_n": finite(self.last_force[0]), "force_max_n": finite(self.last_force[1]),
            "force_min_n": finite(self.last_force[2]),
            "episode_force_max_n": float(self.episode_force_max_n),
            "end_reason": self.end_reason, "patient": self.patient.key,
            "protocol": self.episode_protocol,
            "probe_xy_m": [float(v) for v in self.xy], "orientation": self.orientation,
        }
        if self.timings_in_info:
            info["timings_s"] = dict(self.timings)
        return info

    def scripted_actions(self, protocol: str | None = None, stop: bool = True) -> np.ndarray:
        """(n, 5) actions that run ``protocol`` (default: the episode's) from the
        episode's operator points (see :func:`trajectory_to_actions`)."""
        from envs.world.protocols import make

        if self.patient is None:
            raise RuntimeError("call reset() before scripted_actions()")
        protocol = self.episode_protocol if protocol is None else protocol
        traj = make(protocol, [*self.start_xy, 0.0], [*self.end_xy, 0.0])
        return trajectory_to_actions(traj, self.max_step_m, stop=stop)

    # ------------------------------------------------------------------ render
    def render(self):
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass "
                            "render_mode='rgb_array'")
            return None
        if self.patient is None:
            raise RuntimeError("call reset() before render()")
        from envs.sweep.render import bmode_panel, scene_panel

        left = bmode_panel(self, self.render_size)
        right = scene_panel(self, self.render_size)
        return np.concatenate([left, right], axis=1)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer[1].close()
            self._renderer = None
