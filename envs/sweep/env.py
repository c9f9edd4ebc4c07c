"""LumbarSweepEnv: a force-controlled robotic ultrasound sweep with perception and shape
completion inside, as a Gymnasium environment (``RoboUS/LumbarSweep-v1``).

World frame (DESIGN.md), metres: patient prone on a table whose top is z = 0, x to the
patient's right, y cranial, z up (posterior); the L3 body centre at x = y = 0.
"""

from __future__ import annotations

import copy
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from completion.metrics import level_emd, level_metrics
from envs.core.labels import LUMBAR
from envs.core.timing import StageTimes
from envs.pipeline import STAGES as PIPELINE_STAGES
from envs.pipeline import ScanEstimate, ScanPipeline, completed_points
from envs.sweep import observation
from envs.sweep.actions import check_action, trajectory_to_actions
from envs.sweep.components import load_components, load_error_model
from envs.sweep.config import SweepConfig
from envs.sweep.frame_log import FrameLog
from envs.sweep.limits import outer_step_limit
from envs.sweep.maps import CHANNELS, ScanMaps
from envs.sweep.observation import VECTOR_FIELDS
from envs.sweep.render import RenderView, render_frame
from envs.world.patients import Patient, make_source
from envs.world.population import get_population, interspace_offset
from envs.world.protocols import PROTOCOLS, make, operator_points
from envs.world.robot import RobotSim, Trajectory, UnreachableError
from envs.world.ultrasound import CurvilinearProbe, env_probe

#: Views rendered per sweep or fan in ``render_mode="rgb_array_list"``.
RENDER_VIEWS_PER_SWEEP = 4
#: The learned stages (attributes of the env and of its pipeline).
COMPONENTS = ("segmenter", "level_classifier", "completer")
#: Names of the settings (fields of SweepConfig), looked up on every attribute access.
_SETTINGS = frozenset(SweepConfig.field_names())
#: Stages of ``env.timings`` (seconds of the last step).
STAGES = ("robot", *PIPELINE_STAGES, "metrics", "maps")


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
    network, with its expected error (the calibrated uncertainty of
    :mod:`completion.uncertainty`, from how much of the level was seen and how far each
    completed point lies from observed bone). The agent is rewarded for
    how much the completed shapes of L1-L5 improve per metre of probe path.

    ## Action Space
    ``Box(-1, 1, (5,), float32)``; values outside [-1, 1] are clipped, NaN or inf
    raise ``ValueError``.

    | Num | Action                                    | Min | Max | Unit                 |
    |-----|-------------------------------------------|-----|-----|----------------------|
    | 0   | displacement along world x (to the right) | -1  | 1   | x ``max_step_m`` (m) |
    | 1   | displacement along world y (cranial)      | -1  | 1   | x ``max_step_m`` (m) |
    | 2   | probe orientation: > 0 sagittal, else transverse | -1 | 1 | -              |
    | 3   | stop: > ``stop_threshold`` (0.8) ends the episode without moving | -1 | 1 | - |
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
    orientation). A segment that would leave the scan region is cut at its edge; with
    ``region_edge="clip"`` (default) the episode goes on, with ``"end"`` it ends
    (``"left_region"``). A segment longer than the path left is cut to it. The stop
    needs ``a[3] > stop_threshold`` (0.8), so a zero-mean exploring policy stops on a
    tenth of its steps at most (uniform random actions: 10 %), not on half of them.
    The registered ``RoboUS/LumbarSweepMenu-v1`` takes ``Discrete(8)`` menu indices
    instead (:mod:`envs.sweep.menu`).
    :func:`envs.sweep.actions.trajectory_to_actions` turns a scripted
    :class:`envs.world.robot.Trajectory` into actions (and :meth:`scripted_actions`
    the protocol of the episode).

    ## Observation Space
    ``Dict`` (usable by stable-baselines3's ``MultiInputPolicy``):

    - ``"maps"``: ``Box(0, 255, (4, H, W), uint8)``, ``H, W = map_shape``, top-down
      over the scan region (row 0 cranial, column 0 the patient's left: smallest x), see
      :mod:`envs.sweep.maps`:

      | Channel | Map                   | Encoding                                       |
      |---------|-----------------------|------------------------------------------------|
      | 0       | coverage of the back  | 255 where an image plane passed                |
      | 1       | observed bone surface | depth below the start contact, 1..255 over 12 cm; 0 none |
      | 2       | completed shape       | same encoding                                  |
      | 3       | completion uncertainty| expected point error, 1..255 over 10 mm        |

    - ``"vector"``: ``Box(-1, 1, (22,), float32)`` (fields in
      :data:`envs.sweep.observation.VECTOR_FIELDS`):

      | Num   | Observation                                  | Unit / scale                 |
      |-------|----------------------------------------------|------------------------------|
      | 0-1   | probe x, y                                   | region mapped to [-1, 1]     |
      | 2     | orientation                                  | -1 transverse, +1 sagittal   |
      | 3     | mean measured force on the last segment      | / ``force_limit_n``          |
      | 4-5   | path used, path left                         | / the episode's path budget  |
      | 6     | steps used                                   | / ``max_steps``              |
      | 7-10  | operator's start and end points (x, y)       | region mapped to [-1, 1]     |
      | 11-15 | observed points per level L1..L5             | / ``n_surface_points``       |
      | 16-20 | expected completion error per level L1..L5   | / 10 mm, 1 for unseen levels |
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
    with ``region_edge="end"`` (``"left_region"``). Truncation: path budget
    (``"path_budget"``: less than 1 mm left) or step budget (``"step_budget"``) spent.
    ``info["end_reason"]`` says which. The step budget is ``max_steps``, or the smaller
    ``max_episode_steps`` of a TimeLimit wrapper around the env (the registered ids
    have 50, ``gymnasium.make(..., max_episode_steps=K)`` sets K): the env finds it at
    reset (:mod:`envs.sweep.limits`) and ends that step itself, with all the
    end-of-episode work below.
    The path budget is ``path_budget_m``, or with ``protocol_budget`` that multiple of
    the path the episode's protocol plans between its operator points
    (``info["path_budget_m"]``), so that a policy can be held to the path of the scan it
    is compared with. When the episode ends, every level completed from an earlier
    surface is completed again from the last one, so the final shapes use all the data.

    ## Info
    The same keys with the same dtypes at reset and at every step, so that infos stack
    in vector envs without object arrays: floats are NaN for "not yet", never None;
    text is a 0-d fixed-width numpy string array (``str(info["end_reason"])``, ``""``
    while the episode runs; compare with ``==``).
    ``levels`` (per level: ``cd``, ``emd``, ``f1`` in the paper's units, ``cd_mm``,
    ``emd_mm``, ``f1_mm``, ``quality``, ``n_points``, ``uncertainty_mm`` (the calibrated
    expected RMS Chamfer error of the completion, :mod:`completion.uncertainty`),
    ``spread_mm`` (the network's raw posterior spread), ``seen``; metrics NaN while unseen;
    ``emd`` and ``emd_mm``, an exact matching and the
    costliest figure, NaN until the episode has ended), ``quality``, ``reward_quality``,
    ``reward_path``, ``path_m``, ``path_left_m``, ``path_budget_m``, ``scan_time_s``
    (simulated time of the motion along the segments, s), ``step_path_m``, ``steps``,
    ``frames``, ``frames_step``, ``force_mean_n``, ``force_max_n``, ``force_min_n``
    (last segment), ``episode_force_max_n``, ``end_reason``, ``patient``,
    ``start_offset`` (interspaces by which the operator palpated the start off: -1
    caudal, 0, +1 cranial; from the patient's population), ``protocol``,
    ``probe_xy_m``, ``orientation``. When the episode ends, ``final`` is a flat dict of
    its figures (:func:`envs.sweep.observation.final_info`): per level and mean CD,
    EMD and F1 (an unseen level at the worst seen value), ``levels_unseen``,
    ``quality``, ``return``, ``path_m``, ``scan_time_s``, ``frames``, ``steps``,
    ``force_max_n``, ``end_reason``. (Gymnasium's ``check_env`` compares the infos of
    two identical runs with ``==``, under which NaN never equals itself; the env is
    deterministic, and the project's tests run the checker with NaN equal to NaN.)
    The wall time per
    stage of the last step is ``env.unwrapped.timings`` (seconds; the posterior draws
    of the shipped completer are timed under ``completion``); it enters ``info`` as
    ``timings_s`` only with ``timings_in_info=True`` because it differs between
    identical runs.

    ## Perception chain
    One :class:`envs.pipeline.ScanPipeline` per episode does the frames, masks, volume,
    points, levels and completions; ``env.unwrapped.estimate`` is its last
    :class:`envs.pipeline.ScanEstimate` (ground truth never enters it).

    ## Arguments
    Every setting is a field of :class:`envs.sweep.config.SweepConfig`; pass them as
    keywords or as one ``config=SweepConfig(...)``. The table lists each field (a test
    checks it against the dataclass) and the objects that are not settings.

    | Argument | Type | Default | Meaning |
    |---|---|---|---|
    | ``patients`` | source, "synthetic", "phantom", paths | "synthetic" | see ``make_source`` |
    | ``perception`` | str | "learned" | "learned" (U-Net, PointNet) or "oracle" (truth) |
    | ``protocol`` | str | "zigzag" | whose operator points start the episode |
    | ``probe`` | CurvilinearProbe | 64 lines, 128 x 128 | probe and image size |
    | ``max_step_m`` | float | 0.04 | largest displacement per axis and step (m) |
    | ``max_tilt_rad`` | float | 0.52 | largest tilt of a fan (rad, 30 deg) |
    | ``max_steps`` | int | 50 | step budget |
    | ``stop_threshold`` | float | 0.8 | the stop action ends the episode above it (1: never) |
    | ``region_edge`` | str | "clip" | a segment leaving the region: "clip" or "end" |
    | ``path_budget_m`` | float | 1.0 | path budget (m) |
    | ``protocol_budget`` | float | None | budget: this x the protocol's planned path |
    | ``speed_m_s`` | float | 0.03 | probe speed along the skin (m/s) |
    | ``accel_m_s2`` | float | 0.1 | acceleration at segment ends (m/s^2) |
    | ``frame_spacing_m`` | float | 0.002 | distance between acquired frames (m) |
    | ``force_n`` | float | 5.0 | contact force (N) |
    | ``force_limit_n`` | float | 15.0 | force that ends the episode (N) |
    | ``quality_weight`` | float | 1.0 | weight of the quality gain |
    | ``path_cost_per_m`` | float | 0.2 | cost per metre of path |
    | ``reward_metric`` | str | "cd" | "cd" or "f1" |
    | ``cd_scale_mm`` | float | 5.0 | CD scale of the "cd" quality |
    | ``n_surface_points`` | int | 4096 | surface points drawn from the volume |
    | ``uncertainty_samples`` | int | 2 | posterior draws per changed level (0: none) |
    | ``recomplete_tol`` | float | 0.2 | relative point-count change re-completing a level |
    | ``map_shape`` | (int, int) | (96, 48) | map rows (y) and columns (x) |
    | ``compound_spacing_m`` | float | 0.001 | voxel size of the compounded volume (m) |
    | ``operator_error_m`` | float | None | operator's placement error std (m); None: population's |
    | ``tracking_noise_m`` | float | 0.0 | std of the tracked-pose noise (m) |
    | ``segmenter`` | object | ``BoneSegmenter.pretrained()`` | ``predict(images) -> masks`` |
    | ``level_classifier`` | object | ``LevelClassifier.pretrained()`` | ``predict(points)`` |
    | ``completer`` | Completer | ``ShapeCompleter.pretrained()`` | :mod:`completion.completer` |
    | ``error_model`` | ErrorModel | ``ErrorModel.pretrained()`` | False: the raw spread |
    | ``config`` | SweepConfig | None | all settings at once (instead of keywords) |
    | ``device`` | str | "cpu" | torch device of simulator and networks |
    | ``render_mode`` | str | None | "rgb_array" or "rgb_array_list", see Rendering |
    | ``render_size`` | int | 256 | height and width (px) of each panel |
    | ``timings_in_info`` | bool | False | add ``timings_s`` to ``info`` |
    | ``emd_points`` | int | 256 | points of the exact EMD matching |
    | ``speckle_seed`` | int | 0 | scatterer texture of the simulator |
    | ``min_move_m`` | float | 0.001 | shorter displacements move nothing (m) |
    | ``min_tilt_rad`` | float | 0.017 | smaller tilts do not fan (rad, 1 deg) |
    | ``tilt_depth_m`` | float | 0.04 | depth where a fan's plane moves at probe speed (m) |
    | ``tilt_min_budget_m`` | float | 0.012 | path a fan needs left, else skipped (m) |
    | ``settle_glide_m`` | float | 0.002 | glide that makes contact on reset (m) |
    | ``depth_scale_m`` | float | 0.12 | depth at the top of the depth maps (m) |
    | ``uncertainty_scale_mm`` | float | 10.0 | top of the uncertainty map and vector (mm) |

    ## Rendering
    A frame (:func:`envs.sweep.render.render_frame`) shows the latest B-mode with the
    completed (green) and observed (red) bone in its plane, the robot over the patient
    in 3D (a camera that frames the whole arm and the scan region), the agent's four
    maps with the probe marked, and a text line: step, reward, quality, path left, end
    reason. ``"rgb_array"`` renders the robot's latest posture (at reset: the start
    contact and its B-mode); ``"rgb_array_list"`` the frames of the last step,
    :data:`RENDER_VIEWS_PER_SWEEP` per sweep and per fan (their B-mode simulated for
    display only: rendering changes nothing the episode computes).
    :class:`envs.sweep.video.RecordVideo` records all of them (Gymnasium's keeps one
    per step).

    ## Registered ids
    ``RoboUS/LumbarSweep-v1`` (this class), ``RoboUS/LumbarSweepMenu-v1``
    (:class:`envs.sweep.menu.LumbarSweepMenuEnv`, ``Discrete(8)``) and their Oracle
    variants ``RoboUS/LumbarSweepOracle-v1`` and ``RoboUS/LumbarSweepMenuOracle-v1``
    (``perception="oracle"``); each has ``max_episode_steps=50`` and a vector entry
    point (:mod:`envs.sweep.vector`). With stable-baselines3 and nothing else::

        import gymnasium as gym, envs
        from stable_baselines3 import PPO, SAC
        PPO("MultiInputPolicy", gym.make("RoboUS/LumbarSweepMenu-v1"), n_steps=256).learn(2000)
        SAC("MultiInputPolicy", gym.make("RoboUS/LumbarSweep-v1"), buffer_size=10_000).learn(2000)
        PPO("MultiInputPolicy", gym.make("RoboUS/LumbarSweepOracle-v1"), n_steps=256).learn(2000)

    ## Example
    >>> import gymnasium as gym, envs
    >>> env = gym.make("RoboUS/LumbarSweepOracle-v1", protocol="linear")
    >>> obs, info = env.reset(seed=0)
    >>> obs, reward, terminated, truncated, info = env.step(env.action_space.sample())

    ## Version History
    - v0: first version.
    - v1: a fifth action, the tilt of a fan in place before the segment; the skin stays
      level cranial of L1 (the torso goes on above the modelled bones). Since
      2026-12-18: stop above ``stop_threshold`` (was > 0), segments cut at the
      region's edge without ending the episode (``region_edge``), ``max_episode_steps``
      50 in the spec, NaN instead of None in ``info`` and its ``final`` figures, the
      Menu and Oracle ids; the scripted and menu actions (stop +1, go on -1) act as
      before.
    """

    metadata = {"render_modes": ["rgb_array", "rgb_array_list"], "render_fps": 8}

    def __init__(self, patients="synthetic", *, probe: CurvilinearProbe | None = None,
                 segmenter=None, level_classifier=None, completer=None, error_model=None,
                 render_mode: str | None = None, config: SweepConfig | None = None,
                 **settings: Any) -> None:
        self.config = _make_config(config, settings)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or one of "
                             f"{self.metadata['render_modes']}, got {render_mode!r}")
        probe = env_probe() if probe is None else probe
        if not isinstance(probe, CurvilinearProbe):
            raise ValueError(f"probe must be an envs.world.ultrasound.CurvilinearProbe, got "
                             f"{type(probe).__name__}")
        self.source = make_source(patients)
        self.probe, self.render_mode = probe, render_mode
        # Networks loaded from the shipped weights are not pickled (loaded again).
        self._shipped = tuple(c is None for c in (segmenter, level_classifier, completer))
        self.segmenter, self.level_classifier, self.completer = load_components(
            self.config.perception, self.config.device, segmenter, level_classifier, completer)
        self.error_model = load_error_model(error_model)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(5,), dtype=np.float32)
        self.observation_space = spaces.Dict({
            "maps": spaces.Box(0, 255, shape=(len(CHANNELS), *self.config.map_shape),
                               dtype=np.uint8),
            "vector": spaces.Box(-1.0, 1.0, shape=(len(VECTOR_FIELDS),), dtype=np.float32),
        })
        self._fan_px = _fan_pixels(probe)
        self._renderer = None
        self.timings = StageTimes(STAGES)
        self.patient: Patient | None = None
        self.robot: RobotSim | None = None  # this env's robot over the patient (reset)
        self.pipeline: ScanPipeline | None = None
        self.outer_step_limit: int | None = None  # an outer TimeLimit's, found at reset
        self.keep_frames = False  # True: each step's frames in self.step_frames (recorders)
        self.step_frames: FrameLog | None = None

    def __getattr__(self, name: str):
        """The settings read as attributes (``env.max_steps`` is ``env.config.max_steps``)."""
        config = self.__dict__.get("config")
        if config is not None and name in _SETTINGS:
            return getattr(config, name)
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    def __setattr__(self, name: str, value) -> None:
        if name in _SETTINGS:
            raise AttributeError(f"{name} is a setting of env.config (a frozen SweepConfig); "
                                 f"change it with env.config = dataclasses.replace(env.config, "
                                 f"{name}=...)")
        super().__setattr__(name, value)

    # ------------------------------------------------------------------ state views
    @property
    def estimate(self) -> ScanEstimate:
        """The scan pipeline's last estimate (empty before the first frames)."""
        return ScanEstimate() if self.pipeline is None else self.pipeline.estimate

    @property
    def step_limit(self) -> int:
        """The episode's step budget: ``max_steps``, or the smaller ``max_episode_steps``
        of an outer TimeLimit found at reset (:mod:`envs.sweep.limits`)."""
        outer = self.outer_step_limit
        return self.config.max_steps if outer is None else min(self.config.max_steps, outer)

    @property
    def points_m(self) -> np.ndarray:
        """(N, 3) surface points of the compounded volume, world metres."""
        return self.estimate.points_m

    @property
    def last_image(self) -> np.ndarray | None:
        """(H, W) uint8 B-mode of the last frame compounded (None before the first). With
        the true masks no frame needs pixels: this one is simulated when first read (for
        viewers; nothing the episode computes uses it), the image the pipeline's
        :meth:`~envs.pipeline.ScanPipeline.preview` gives at its pose."""
        if self._last_image is None and self._last_T_world_probe is not None:
            self._last_image = self.pipeline.preview(self._last_T_world_probe)[0][0]
        return self._last_image

    @property
    def frames(self) -> int:
        """Frames compounded this episode."""
        return 0 if self.pipeline is None else self.pipeline.frames

    # ------------------------------------------------------------------ reset
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        options = dict(options or {})
        unknown = set(options) - {"patient", "protocol"}
        if unknown:
            raise ValueError(f"unknown reset options {sorted(unknown)}; use 'patient', "
                             f"'protocol'")
        protocol = options.get("protocol", self.config.protocol)
        if protocol not in PROTOCOLS:
            raise ValueError(f"options['protocol'] must be one of {PROTOCOLS}, got {protocol!r}")
        self.patient = (self.source.get(options["patient"]) if "patient" in options
                        else self.source.draw(self.np_random))
        # The cached patient may be shared by other envs of this process: sweep it with a
        # robot state of this env's own.
        self.robot = self.patient.robot.fork()
        self.episode_protocol = protocol
        self._place_operator_points(protocol)
        self.orientation = "transverse"
        sweep = self._settle()
        self.z_ref_m = float(sweep.T_world_probe[-1, 2, 3])
        cfg = self.config
        self.maps = ScanMaps(self.patient.region_m, cfg.map_shape, self.z_ref_m,
                             cfg.depth_scale_m, cfg.uncertainty_scale_mm * 1e-3)
        learned = cfg.perception == "learned"  # oracle: the true masks and levels
        self.pipeline = ScanPipeline(
            self.patient.phantom, cfg.pipeline(), probe=self.probe,
            segmenter=self.segmenter if learned else None,
            level_classifier=self.level_classifier if learned else None,
            completer=self.completer, oracle=self.patient.levels,
            levels=tuple(self.patient.truth_m), error_model=self.error_model)
        self.scores: dict[str, dict[str, float | None]] = {}
        self.quality, self.path_m, self.steps, self.scan_time_s = 0.0, 0.0, 0, 0.0
        self.last_force = (sweep.force_mean_n, sweep.force_max_n, sweep.force_min_n)
        self.episode_force_max_n = float(sweep.force_max_n)
        self.last_qpos = sweep.qpos[-1].copy()
        self._last_image: np.ndarray | None = None  # see last_image
        self._last_T_world_probe: np.ndarray | None = None
        self.last_T_world_image: np.ndarray | None = None
        self.end_reason: str | None = None
        self.last_reward = self.episode_return = 0.0
        self.outer_step_limit = outer_step_limit(self)
        self._views: list[RenderView] = []  # views of the last step, for render()
        self._new_views = self._rendered = False
        self._capture(sweep, 1)
        self._new_frame_log()
        self.timings.zero()
        return observation_dict(self), observation.info(self, 0.0, 0.0, 0.0, 0)

    def _place_operator_points(self, protocol: str) -> None:
        """The operator's start and end points (clipped to the region) and the budget."""
        region = self.patient.region_m
        pop = get_population(self.patient.spine.params.get("population", "typical"))
        error = self.config.operator_error_m
        self.start_offset = interspace_offset(pop, self.np_random, self.patient.key)
        start, end = operator_points(self.patient.spine, protocol, rng=self.np_random,
                                     error_m=pop.operator_error_m if error is None else error,
                                     interspace_offset=self.start_offset)
        self.start_xy = np.clip(start[:2], region[0], region[1])
        self.end_xy = np.clip(end[:2], region[0], region[1])
        self.xy = self.start_xy.copy()
        self.budget_m = self.config.path_budget_m
        if self.config.protocol_budget is not None:
            planned = make(protocol, [*self.start_xy, 0.0], [*self.end_xy, 0.0]).length_m
            self.budget_m = min(self.budget_m, self.config.protocol_budget * planned)

    def _settle(self):
        """Make contact at the start point: a short glide that ends on it."""
        region, glide = self.patient.region_m, self.config.settle_glide_m
        toward = self.end_xy - self.start_xy
        norm = float(np.linalg.norm(toward))
        direction = toward / norm if norm > 1e-6 else np.array([0.0, -1.0])
        before = np.clip(self.start_xy - glide * direction, region[0], region[1])
        if np.linalg.norm(before - self.start_xy) < 5e-4:
            before = np.clip(self.start_xy + glide * direction, region[0], region[1])
            self.xy = self.start_xy = before.copy()
            before = np.clip(before + glide * direction, region[0], region[1])
        traj = Trajectory(np.array([[*before, 0.0], [*self.start_xy, 0.0]]), ("transverse",))
        sweep = self._follow(traj)
        if sweep.stopped_reason is not None or sweep.n_frames == 0:
            raise RuntimeError(f"the robot could not make contact at the start point "
                               f"{np.round(self.start_xy, 4).tolist()} m of patient "
                               f"{self.patient.key} ({sweep.stopped_reason})")
        return sweep

    # ------------------------------------------------------------------ step
    def step(self, action):
        if self.patient is None:
            raise RuntimeError("call reset() before step()")
        if self.end_reason is not None:
            raise RuntimeError(f"the episode has ended ({self.end_reason}); call reset()")
        self.timings.zero()
        self.pipeline.timings.zero()
        a = check_action(action)
        self.steps += 1
        self._new_views = True  # the step's first sweep replaces the views
        self._new_frame_log()
        step_path, frames, reason = self._act(a)
        if frames:
            self._observe_shapes(self.pipeline.update(self.np_random))
        reason, truncated = self._budget_end(reason)
        if reason is not None:
            self._observe_shapes(self.pipeline.finish(), final=True)
        q_prev, self.quality = self.quality, self._total_quality()
        r_quality = self.config.quality_weight * (self.quality - q_prev)
        r_path = -self.config.path_cost_per_m * step_path
        self.end_reason, self.last_reward = reason, float(r_quality + r_path)
        self.episode_return += self.last_reward
        self.timings.update({k: self.pipeline.timings[k] for k in PIPELINE_STAGES})
        info = observation.info(self, r_quality, r_path, step_path, frames)
        terminated = reason is not None and not truncated
        return observation_dict(self), float(r_quality + r_path), terminated, truncated, info

    def _act(self, a: np.ndarray) -> tuple[float, int, str | None]:
        """Stop, or fan then sweep the segment: (path m, frames, end reason or None)."""
        if a[3] > self.config.stop_threshold:
            return 0.0, 0, "stop"
        path, frames, reason = self._tilt(a[4] * self.config.max_tilt_rad)
        if reason is None:
            seg_path, seg_frames, reason = self._sweep_segment(a)
            path, frames = path + seg_path, frames + seg_frames
        return path, frames, reason

    def _budget_end(self, reason: str | None) -> tuple[str | None, bool]:
        """(end reason, truncated): a spent path or step budget truncates."""
        if reason is not None:
            return reason, False
        if self.budget_m - self.path_m < self.config.min_move_m:  # no move is left
            return "path_budget", True
        if self.steps >= self.step_limit:
            return "step_budget", True
        return None, False

    def _observe_shapes(self, est: ScanEstimate, final: bool = False) -> None:
        """Score the levels the pipeline completed again and redraw the maps; with
        ``final``, the EMD of every final shape (the costliest figure, which the reward
        does not use)."""
        truth, cfg = self.patient, self.config
        with self.timings.timed("metrics"):
            for name in est.changed:
                lv = est.levels[name]
                m = level_metrics(lv.completion_m, truth.truth_m[name], lv.normalization,
                                  cfg.emd_points, truth_tree=truth.truth_tree[name], emd=False)
                self.scores[name] = {k: None if v is None else float(v) for k, v in m.items()}
            if final:
                for name, m in self.scores.items():
                    if m["emd"] is None:
                        lv = est.levels[name]
                        m.update(level_emd(lv.completion_m, truth.truth_m[name],
                                           lv.normalization.scale_per_m, cfg.emd_points))
        with self.timings.timed("maps"):
            if not final:
                self.maps.set_surface(est.points_m)
            if est.changed:
                self.maps.set_completion(*completed_points(est))

    def _total_quality(self) -> float:
        cfg = self.config
        return float(np.mean([observation.level_quality(self.scores.get(lv), cfg.reward_metric,
                                                        cfg.cd_scale_mm) for lv in LUMBAR]))

    # ------------------------------------------------------------------ robot motion
    def _follow(self, traj, continue_contact: bool = False):
        """Sweep ``traj``; with ``continue_contact`` the robot goes on from the contact
        of the previous segment (no lift-off between segments) when the segment starts
        where that one ended in the same orientation."""
        cfg = self.config
        return self.robot.follow(
            traj, speed_m_s=cfg.speed_m_s, frame_rate_hz=self._frame_rate_hz(),
            accel_m_s2=cfg.accel_m_s2, force_n=cfg.force_n, force_limit_n=cfg.force_limit_n,
            tracking_noise_m=cfg.tracking_noise_m, rng=int(self.np_random.integers(2**31)),
            continue_contact=continue_contact)

    def _frame_rate_hz(self) -> float:
        """Rate (Hz) at which the robot records poses: two per ``frame_spacing_m`` at the
        probe speed, so that :meth:`_acquire` finds a frame in every spacing."""
        return min(self.robot.control_hz,
                   2.0 * self.config.speed_m_s / self.config.frame_spacing_m)

    def _tilt(self, angle_rad: float) -> tuple[float, int, str | None]:
        """Fan in place by ``angle_rad`` (nothing below ``min_tilt_rad``); returns (path m
        the face rolled, frames, end reason)."""
        cfg = self.config
        if abs(angle_rad) < cfg.min_tilt_rad or self.budget_m - self.path_m < cfg.tilt_min_budget_m:
            return 0.0, 0, None
        try:
            with self.timings.timed("robot"):
                sweep = self.robot.tilt_sweep(
                    angle_rad, frame_rate_hz=self._frame_rate_hz(),
                    rate_rad_s=cfg.speed_m_s / cfg.tilt_depth_m,
                    tracking_noise_m=cfg.tracking_noise_m, rng=int(self.np_random.integers(2**31)))
        except UnreachableError:
            return 0.0, 0, "unreachable"
        reason = self._record_forces(sweep)
        if sweep.n_frames == 0:
            return 0.0, 0, reason
        self._capture(sweep)
        pos = sweep.T_world_probe[:, :3, 3]
        # The face slides out and back while it rocks: count twice its farthest excursion
        # across the skin (the control loop's sub-millimetre jitter is not travel).
        moved = 2.0 * float(np.linalg.norm(pos[:, :2] - pos[0, :2], axis=1).max())
        self.path_m += moved
        self.scan_time_s += float(sweep.times_s[-1])
        # Frames one frame_spacing_m apart where the image plane moves: at tilt_depth_m.
        deep = pos + cfg.tilt_depth_m * sweep.T_world_probe[:, :3, 2]
        return moved, self._acquire(sweep, deep), reason

    def _record_forces(self, sweep) -> str | None:
        """Keep the sweep's force figures and last posture; its fault, if any."""
        self.last_force = (sweep.force_mean_n, sweep.force_max_n, sweep.force_min_n)
        if sweep.n_frames:
            self.episode_force_max_n = max(self.episode_force_max_n, float(sweep.force_max_n))
            self.last_qpos = sweep.qpos[-1].copy()
        return sweep.stopped_reason

    def _segment_target(self, a: np.ndarray) -> tuple[np.ndarray, float, str | None]:
        """(displacement m, its length cut to the path left, "left_region" or None)."""
        region = self.patient.region_m
        target = self.xy + a[:2] * self.config.max_step_m
        clipped = np.clip(target, region[0], region[1])
        outside = np.linalg.norm(clipped - target) > 1e-9
        reason = "left_region" if outside and self.config.region_edge == "end" else None
        d = clipped - self.xy
        length = float(np.linalg.norm(d))
        left = self.budget_m - self.path_m
        if length > left:
            length = max(left, 0.0)
            d *= length / max(float(np.linalg.norm(d)), 1e-12)
        return d, length, reason

    def _sweep_segment(self, a: np.ndarray) -> tuple[float, int, str | None]:
        """Move along the commanded segment; returns (path m, frames, end reason)."""
        self.orientation = "sagittal" if a[2] > 0 else "transverse"
        d, length, reason = self._segment_target(a)
        if length < self.config.min_move_m:
            return 0.0, 0, reason
        target = self.xy + d
        traj = Trajectory(np.array([[*self.xy, 0.0], [*target, 0.0]]), (self.orientation,))
        try:
            with self.timings.timed("robot"):
                sweep = self._follow(traj, continue_contact=True)
        except UnreachableError:
            return 0.0, 0, "unreachable"
        self._record_forces(sweep)
        self._capture(sweep)
        if sweep.stopped_reason is None:
            moved, self.xy = length, target
        else:
            reason, moved = sweep.stopped_reason, 0.0
            if sweep.n_frames:
                pos = sweep.T_world_probe[-1, :2, 3]
                moved = float(np.linalg.norm(pos - self.xy))
                region = self.patient.region_m
                self.xy = np.clip(pos, region[0], region[1])
        self.path_m += moved
        if sweep.n_frames:
            self.scan_time_s += float(sweep.times_s[-1])
        return moved, self._acquire(sweep), reason

    def _acquire(self, sweep, along: np.ndarray | None = None) -> int:
        """Hand the pipeline the frames one ``frame_spacing_m`` apart along ``along``
        ((N, 3) world points per recorded pose; default the probe origin), in contact;
        returns how many it compounded."""
        if sweep.n_frames == 0:
            return 0
        pos = sweep.T_world_probe[:, :3, 3] if along is None else along
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pos, axis=0), axis=1))])
        bins = np.floor(s / self.config.frame_spacing_m)
        sel = np.flatnonzero(np.diff(np.concatenate([[-1.0], bins])) > 0)
        sel = sel[sweep.in_contact[sel]]
        if len(sel) == 0:
            return 0
        if self.step_frames is not None:
            self._log_frames(sweep, sel, "sweep" if along is None else "tilt")
        got = self.pipeline.add_frames(sweep.T_world_probe[sel])
        if got.n == 0:
            return 0
        with self.timings.timed("maps"):
            foot = np.einsum("nij,jp->npi", got.T_world_image[:, :3], self._fan_px)
            self.maps.add_coverage(foot[..., :2].reshape(-1, 2))
        self._last_image, self._last_T_world_probe = got.last_image, got.last_T_world_probe
        self.last_T_world_image = got.T_world_image[-1].copy()
        return got.n

    def _new_frame_log(self) -> None:
        self.step_frames = FrameLog(self.probe.image_shape) if self.keep_frames else None

    def _log_frames(self, sweep, sel: np.ndarray, motion: str) -> None:
        """Keep the frames ``sel`` of ``sweep`` in :attr:`step_frames`, their B-mode
        simulated again for display (the pipeline's own results are untouched)."""
        images, T_image, contact = self.pipeline.preview(sweep.T_world_probe[sel])
        t0 = self.scan_time_s - float(sweep.times_s[-1])  # the sweep's time is counted
        self.step_frames.append(images, sweep.T_world_probe[sel], T_image,
                                sweep.forces[sel], t0 + sweep.times_s[sel], sweep.qpos[sel],
                                contact, motion)

    # ------------------------------------------------------------------ helpers
    def scripted_actions(self, protocol: str | None = None, stop: bool = True) -> np.ndarray:
        """(n, 5) actions that run ``protocol`` (default: the episode's) from the
        episode's operator points (see :func:`envs.sweep.actions.trajectory_to_actions`)."""
        if self.patient is None:
            raise RuntimeError("call reset() before scripted_actions()")
        protocol = self.episode_protocol if protocol is None else protocol
        traj = make(protocol, [*self.start_xy, 0.0], [*self.end_xy, 0.0])
        return trajectory_to_actions(traj, self.config.max_step_m, stop=stop)

    # ------------------------------------------------------------------ render
    def _capture(self, sweep, n: int = RENDER_VIEWS_PER_SWEEP) -> None:
        """With a render mode, keep ``n`` views spread evenly over ``sweep``'s recorded
        poses (the last one its end), their B-mode frames simulated for display only
        (nothing the episode computes changes); the first sweep of a step replaces the
        views of the step before."""
        if self.render_mode is None or sweep.n_frames == 0:
            return
        if self._new_views:
            self._views, self._new_views = [], False
        idx = np.unique(np.linspace(0, sweep.n_frames - 1, n + 1)[1:].round().astype(int))
        images, T_image, contact = self.pipeline.preview(sweep.T_world_probe[idx])
        for k, i in enumerate(idx):
            self._views.append(RenderView(
                qpos=sweep.qpos[i].copy(), image=images[k] if contact[k] else None,
                T_world_image=T_image[k] if contact[k] else None,
                probe_xy=sweep.T_world_probe[i, :2, 3].copy()))
        self._rendered = False

    def render(self):
        """``"rgb_array"``: the frame of the robot's latest posture; ``"rgb_array_list"``:
        the frames of the last step (several per sweep and fan, at least one). Each frame
        is :func:`envs.sweep.render.render_frame`: B-mode, 3D view, the agent's maps and a
        text line."""
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass "
                            "render_mode='rgb_array'")
            return None
        if self.patient is None:
            raise RuntimeError("call reset() before render()")
        if self.render_mode == "rgb_array":
            return render_frame(self, self._views[-1])
        views = self._views[-1:] if self._rendered else self._views
        self._rendered = True
        return [render_frame(self, v) for v in views]

    # ------------------------------------------------------------------ pickling
    def __getstate__(self) -> dict:
        """The env without what it can rebuild: the patient (its phantom and robot model,
        rebuilt by key from ``source``), the shipped networks (loaded again from their
        weights), the renderer. The robot keeps its simulation state and the pipeline its
        volume, estimate and counts, so an unpickled env goes on where this one is."""
        state = self.__dict__.copy()
        state["_renderer"] = None
        for name, shipped in zip(COMPONENTS, self._shipped, strict=True):
            if shipped:
                state[name] = None
        if self.patient is not None:
            state["patient"] = self.patient.key
            state["robot"] = self.robot.sim_state()
            pipeline = copy.copy(self.pipeline)
            pipeline.phantom = pipeline.oracle = None
            pipeline.segmenter = pipeline.level_classifier = pipeline.completer = None
            state["pipeline"] = pipeline
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        cfg = self.config
        loaded = load_components(cfg.perception, cfg.device,
                                 *(getattr(self, name) for name in COMPONENTS))
        self.__dict__.update(zip(COMPONENTS, loaded, strict=True))
        if isinstance(self.patient, str):
            self.patient = self.source.get(self.patient)
            self.robot = self.patient.robot.fork(state["robot"])
            learned = cfg.perception == "learned"
            pipeline = self.pipeline
            pipeline.phantom, pipeline.oracle = self.patient.phantom, self.patient.levels
            pipeline.segmenter = self.segmenter if learned else None
            pipeline.level_classifier = self.level_classifier if learned else None
            pipeline.completer = self.completer

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


def observation_dict(env: LumbarSweepEnv) -> dict[str, np.ndarray]:
    """The env's observation: ``maps`` (4, H, W) uint8 and ``vector`` (22,) float32."""
    return {"maps": env.maps.observation(), "vector": observation.vector(env)}


def _make_config(config: SweepConfig | None, settings: dict) -> SweepConfig:
    if config is not None:
        if settings:
            raise ValueError(f"pass the settings either as config= or as keywords, not both "
                             f"(got config and {sorted(settings)})")
        if not isinstance(config, SweepConfig):
            raise ValueError(f"config must be an envs.sweep.config.SweepConfig, got "
                             f"{type(config).__name__}")
        return config
    unknown = sorted(set(settings) - _SETTINGS)
    if unknown:
        raise ValueError(f"unknown LumbarSweepEnv argument(s) {unknown}; the settings are "
                         f"{list(SweepConfig.field_names())}")
    return SweepConfig(**settings)


def _fan_pixels(probe: CurvilinearProbe) -> np.ndarray:
    """(4, P) homogeneous (col, row, 0, 1) image pixels spread over the fan, whose
    top-down footprint marks the coverage map."""
    mask = np.asarray(probe.fan_mask, dtype=bool)
    rows, cols = np.nonzero(mask[::8, ::8])
    return np.stack([cols * 8.0, rows * 8.0, np.zeros(len(rows)), np.ones(len(rows))])
