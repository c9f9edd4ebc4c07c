"""Settings of :class:`envs.sweep.env.LumbarSweepEnv`, in one frozen dataclass.

Every keyword of the env (and of ``gymnasium.make("RoboUS/LumbarSweep-v1", ...)``) that
is a plain setting is a field of :class:`SweepConfig`, checked in ``__post_init__``;
the episode constants that used to be module globals are fields too. SI units.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np
import torch

from envs.pipeline import PERCEPTION_MODES, PipelineConfig
from envs.world.protocols import PROTOCOLS
from envs.world.robot import MAX_TILT_RAD

REWARD_METRICS = ("cd", "f1")
#: Default largest fan tilt (rad) of the env's fifth action (30 deg).
DEFAULT_MAX_TILT_RAD = float(np.deg2rad(30.0))


def _check_range(name: str, val, lo: float, hi: float) -> None:
    if not (isinstance(val, (int, float, np.floating)) and not isinstance(val, bool)
            and np.isfinite(val) and lo < val <= hi):
        raise ValueError(f"{name} must be in ({lo}, {hi}], got {val!r}")


def _check_device(device) -> None:
    """A torch device name this torch build can run on (CUDA only where it is available)."""
    try:
        dev = torch.device(device)
    except (TypeError, RuntimeError) as exc:
        raise ValueError(f"device must be a torch device name such as 'cpu' or 'cuda', got "
                         f"{device!r}") from exc
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device={device!r}, but CUDA is not available in this torch build "
                         f"(torch {torch.__version__}); use device='cpu'")
    if dev.type not in ("cpu", "cuda"):
        raise ValueError(f"device must be 'cpu' or 'cuda', got {device!r}")


def _check_int(name: str, val, lo: int) -> None:
    if isinstance(val, bool) or not isinstance(val, (int, np.integer)) or val < lo:
        raise ValueError(f"{name} must be an integer >= {lo}, got {val!r}")


@dataclass(frozen=True)
class SweepConfig:
    """The env's settings; see the Arguments table of :class:`envs.sweep.env.LumbarSweepEnv`
    for each field's meaning."""

    perception: str = "learned"
    protocol: str = "zigzag"
    max_step_m: float = 0.04
    max_tilt_rad: float = DEFAULT_MAX_TILT_RAD
    max_steps: int = 50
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
    operator_error_m: float = 0.003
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
    spread_scale_mm: float = 5.0

    def __post_init__(self) -> None:
        for name, choices in (("perception", PERCEPTION_MODES), ("protocol", PROTOCOLS),
                              ("reward_metric", REWARD_METRICS)):
            if getattr(self, name) not in choices:
                raise ValueError(f"{name} must be one of {choices}, got {getattr(self, name)!r}")
        for name, lo, hi in (("max_step_m", 0.0, 0.2), ("max_tilt_rad", 0.0, MAX_TILT_RAD),
                             ("path_budget_m", 0.0, 20.0), ("speed_m_s", 0.0, 0.1),
                             ("accel_m_s2", 0.0, 10.0), ("frame_spacing_m", 0.0, 0.02),
                             ("force_n", 0.0, 30.0), ("cd_scale_mm", 0.0, 1e3),
                             ("compound_spacing_m", 0.0, 0.005), ("min_move_m", 0.0, 0.01),
                             ("min_tilt_rad", 0.0, 0.2), ("tilt_depth_m", 0.0, 0.2),
                             ("tilt_min_budget_m", 0.0, 0.1), ("settle_glide_m", 0.0, 0.02),
                             ("depth_scale_m", 0.0, 1.0), ("spread_scale_mm", 0.0, 100.0)):
            _check_range(name, getattr(self, name), lo, hi)
        if self.protocol_budget is not None:
            _check_range("protocol_budget", self.protocol_budget, 0.0, 10.0)
        if not (np.isfinite(self.force_limit_n) and self.force_limit_n > self.force_n):
            raise ValueError(f"force_limit_n ({self.force_limit_n}) must exceed force_n "
                             f"({self.force_n})")
        for name in ("quality_weight", "path_cost_per_m", "operator_error_m",
                     "tracking_noise_m", "recomplete_tol"):
            val = getattr(self, name)
            if not (np.isfinite(val) and val >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {val}")
        for name, lo in (("max_steps", 1), ("n_surface_points", 64), ("uncertainty_samples", 0),
                         ("render_size", 32), ("emd_points", 8), ("speckle_seed", 0)):
            _check_int(name, getattr(self, name), lo)
        if self.uncertainty_samples == 1:
            raise ValueError("uncertainty_samples must be 0 or >= 2 (a spread needs two draws)")
        shape = tuple(self.map_shape)
        if len(shape) != 2 or not all(isinstance(v, (int, np.integer)) for v in shape) \
                or min(shape) < 36:
            raise ValueError(f"map_shape must be two integers >= 36 (the CNN's smallest "
                             f"input), got {self.map_shape}")
        object.__setattr__(self, "map_shape", (int(shape[0]), int(shape[1])))
        _check_device(self.device)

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
