"""Settings of :class:`envs.sweep.env.LumbarSweepEnv`, in one frozen dataclass.

Every keyword of the env (and of ``gymnasium.make("RoboUS/LumbarSweep-v1", ...)``) that
is a plain setting is a field of :class:`SweepConfig`, checked in ``__post_init__``;
the episode constants that used to be module globals are fields too. SI units.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from envs.core.checks import check_int, check_non_negative, check_range
from envs.pipeline import PipelineConfig
from envs.world.protocols import PROTOCOLS
from envs.world.robot import MAX_TILT_RAD

PERCEPTION_MODES = ("learned", "oracle")  #: both networks, or the true masks and levels
REWARD_METRICS = ("cd", "f1")
#: What a segment that would leave the scan region does: cut at the edge and go on
#: ("clip"), or cut at the edge and end the episode ("end", ``"left_region"``).
REGION_EDGES = ("clip", "end")
#: Default largest fan tilt (rad) of the env's fifth action (30 deg).
DEFAULT_MAX_TILT_RAD = float(np.deg2rad(30.0))


@dataclass(frozen=True)
class SweepConfig:
    """The env's settings; see the Arguments table of :class:`envs.sweep.env.LumbarSweepEnv`
    for each field's meaning."""

    perception: str = "learned"
    protocol: str = "zigzag"
    max_step_m: float = 0.04
    max_tilt_rad: float = DEFAULT_MAX_TILT_RAD
    max_steps: int = 50
    stop_threshold: float = 0.8
    region_edge: str = "clip"
    path_budget_m: float = 1.0
    protocol_budget: float | None = None
    speed_m_s: float = 0.03
    accel_m_s2: float = 0.1
    frame_spacing_m: float = 2e-3
    force_n: float = 5.0
    force_limit_n: float = 15.0
    quality_weight: float = 1.0
    path_cost_per_m: float = 0.2
    reward_metric: str = "cd"
    cd_scale_mm: float = 5.0
    n_surface_points: int = 4096
    uncertainty_samples: int = 2
    recomplete_tol: float = 0.2
    map_shape: tuple[int, int] = (96, 48)
    compound_spacing_m: float = 1e-3
    operator_error_m: float | None = None
    tracking_noise_m: float = 0.0
    device: str = "cpu"
    render_size: int = 256
    timings_in_info: bool = False
    emd_points: int = 256
    speckle_seed: int = 0
    min_move_m: float = 1e-3
    min_tilt_rad: float = float(np.deg2rad(1.0))
    tilt_depth_m: float = 0.04
    tilt_min_budget_m: float = 0.012
    settle_glide_m: float = 2e-3
    depth_scale_m: float = 0.12
    uncertainty_scale_mm: float = 10.0

    def __post_init__(self) -> None:
        for name, choices in (("perception", PERCEPTION_MODES), ("protocol", PROTOCOLS),
                              ("reward_metric", REWARD_METRICS),
                              ("region_edge", REGION_EDGES)):
            if getattr(self, name) not in choices:
                raise ValueError(f"{name} must be one of {choices}, got {getattr(self, name)!r}")
        for name, lo, hi in (("max_step_m", 0.0, 0.2), ("max_tilt_rad", 0.0, MAX_TILT_RAD),
                             ("path_budget_m", 0.0, 20.0), ("speed_m_s", 0.0, 0.1),
                             ("accel_m_s2", 0.0, 10.0), ("frame_spacing_m", 0.0, 0.02),
                             ("force_n", 0.0, 30.0), ("cd_scale_mm", 0.0, 1e3),
                             ("min_move_m", 0.0, 0.01), ("min_tilt_rad", 0.0, 0.2),
                             ("tilt_depth_m", 0.0, 0.2), ("tilt_min_budget_m", 0.0, 0.1),
                             ("settle_glide_m", 0.0, 0.02), ("depth_scale_m", 0.0, 1.0),
                             ("uncertainty_scale_mm", 0.0, 100.0)):
            check_range(name, getattr(self, name), lo, hi)
        check_range("stop_threshold", self.stop_threshold, -1.0, 1.0)
        if self.protocol_budget is not None:
            check_range("protocol_budget", self.protocol_budget, 0.0, 10.0)
        if not (np.isfinite(self.force_limit_n) and self.force_limit_n > self.force_n):
            raise ValueError(f"force_limit_n ({self.force_limit_n}) must exceed force_n "
                             f"({self.force_n})")
        for name in ("quality_weight", "path_cost_per_m", "tracking_noise_m"):
            check_non_negative(name, getattr(self, name))
        if self.operator_error_m is not None:
            check_non_negative("operator_error_m", self.operator_error_m)
        for name, lo in (("max_steps", 1), ("render_size", 32), ("emd_points", 8)):
            check_int(name, getattr(self, name), lo)
        shape = tuple(self.map_shape)
        if len(shape) != 2 or not all(isinstance(v, (int, np.integer)) for v in shape) \
                or min(shape) < 36:
            raise ValueError(f"map_shape must be two integers >= 36 (the CNN's smallest "
                             f"input), got {self.map_shape}")
        object.__setattr__(self, "map_shape", (int(shape[0]), int(shape[1])))
        self.pipeline()  # the pipeline's settings (points, draws, device) check themselves

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls))

    def pipeline(self) -> PipelineConfig:
        """The scan pipeline's settings of this env."""
        return PipelineConfig(compound_spacing_m=self.compound_spacing_m,
                              slice_thickness_m=self.frame_spacing_m,
                              n_surface_points=self.n_surface_points,
                              recomplete_tol=self.recomplete_tol,
                              uncertainty_samples=self.uncertainty_samples,
                              speckle_seed=self.speckle_seed, device=self.device)
