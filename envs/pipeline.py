"""The one scan pipeline: tracked probe poses -> B-mode frames -> bone masks -> compounded
volume -> surface points -> vertebra levels -> completed shapes with their spread.

Everything that scans a phantom and wants the perceived shapes goes through
:class:`ScanPipeline`: the env (:mod:`envs.sweep.env`), the demo (:mod:`agents.demo`),
the completion data from the imaging chain (:mod:`completion.train.chain`) and the
level classifier's training clouds (:mod:`perception.train.data`). One
:class:`PipelineConfig` holds its settings, with one default each.

Each perception stage is learned when its network is given and ground truth when not:
without a segmenter the masks are the simulator's true bone masks, without a level
classifier the levels are the true ones (:class:`envs.world.level_truth.LevelOracle`).
The env's ``perception="learned"`` passes both networks, ``"oracle"`` neither.
World frame (DESIGN.md), metres.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, replace

import numpy as np
import torch

from completion.completer import Completer
from completion.metrics import Normalization
from completion.partial import resample
from completion.uncertainty import ErrorModel
from envs.core.checks import check_device, check_int, check_non_negative, check_range
from envs.core.labels import LUMBAR
from envs.core.timing import StageTimes
from envs.world.level_truth import LevelOracle
from envs.world.ultrasound import CurvilinearProbe, simulate_bmode
from perception.compounding import Compounder
from perception.levels import LevelCrop, level_crops
from perception.surface import extract_surface_points

#: Stages of :attr:`ScanPipeline.timings` (seconds).
STAGES = ("bmode", "segmentation", "compounding", "surface", "levels", "completion",
          "uncertainty")


#: Frames per pass of the B-mode simulation when only bone masks are needed.
MASK_CHUNK_FRAMES = 32


@dataclass(frozen=True)
class PipelineConfig:
    """Settings of a :class:`ScanPipeline` (SI units).

    Attributes:
        compound_spacing_m: voxel size of the compounded bone volume (m).
        slice_thickness_m: thickness (m) each frame fills across its plane (the
            distance between frames of a sweep).
        n_surface_points: surface points drawn from the volume (farthest point sample).
        crop_margin_m: growth (m) of each level's box, keeping its neighbours' context.
        recomplete_tol: relative change of a level's own point count that completes it
            again.
        uncertainty_samples: posterior draws per completed level (0: none, else >= 2).
        speckle_seed: scatterer texture of the B-mode simulator.
        device: torch device of the simulator (``"cpu"``, or ``"cuda"`` where available).
        frames_per_batch: frames simulated and compounded together (bounds memory).
    """

    compound_spacing_m: float = 1e-3
    slice_thickness_m: float = 2e-3
    n_surface_points: int = 4096
    crop_margin_m: float = 5e-3
    recomplete_tol: float = 0.2
    uncertainty_samples: int = 2
    speckle_seed: int = 0
    device: str = "cpu"
    frames_per_batch: int = 256

    def __post_init__(self) -> None:
        check_range("compound_spacing_m", self.compound_spacing_m, 0.0, 0.005)
        check_range("slice_thickness_m", self.slice_thickness_m, 0.0, 0.02)
        if not (np.isfinite(self.crop_margin_m) and 0.0 <= self.crop_margin_m <= 0.05):
            raise ValueError(f"crop_margin_m must be in [0, 0.05], got {self.crop_margin_m}")
        check_non_negative("recomplete_tol", self.recomplete_tol)
        for name, lo in (("n_surface_points", 64), ("uncertainty_samples", 0),
                         ("frames_per_batch", 1), ("speckle_seed", 0)):
            check_int(name, getattr(self, name), lo)
        if self.uncertainty_samples == 1:
            raise ValueError("uncertainty_samples must be 0 or >= 2 (a spread needs two draws)")
        check_device(self.device)



@dataclass(frozen=True)
class Frames:
    """What one :meth:`ScanPipeline.add_frames` call kept (frames in contact).

    Attributes:
        n: frames compounded.
        T_world_image: (n, 4, 4) image poses they were compounded at.
        last_T_world_probe: (4, 4) world probe pose of the last of them (None when n = 0).
        last_image: (H, W) uint8 B-mode of the last of them where the pipeline simulated
            pixels (a learned segmenter), else None: with the true masks no frame needs
            pixels, and :meth:`ScanPipeline.preview` of ``last_T_world_probe`` gives the
            same image on demand (what a viewer shows; nothing the scan computes uses it).
    """

    n: int
    T_world_image: np.ndarray
    last_T_world_probe: np.ndarray | None
    last_image: np.ndarray | None


@dataclass(frozen=True)
class LevelEstimate:
    """The completed shape of one vertebra and what it came from (world metres).

    Attributes:
        name: ``"L1"``..``"L5"``.
        partial_m: (M, 3) the level's crop of the surface (its neighbours' parts in the
            box included): the completion's input.
        n_points: how many of those carry the level's own label.
        completion_m: (n_out, 3) completed surface.
        spread_m: (n_out,) per-point spread of sampled completions (m; 0 without draws).
        normalization: the paper's normalisation of ``partial_m`` (metrics units).
        surface_version: the surface (count of extractions) it was completed from.
        error_mm: expected RMS Chamfer error of the completion (mm) from the pipeline's
            :class:`completion.uncertainty.ErrorModel` (NaN without one).
        point_error_m: (n_out,) expected distance of each completed point to the true
            surface (m; NaN without an error model).
    """

    name: str
    partial_m: np.ndarray
    n_points: int
    completion_m: np.ndarray
    spread_m: np.ndarray
    normalization: Normalization
    surface_version: int
    error_mm: float = float("nan")
    point_error_m: np.ndarray | None = None

    @property
    def spread_mm(self) -> float:
        """Mean posterior spread over the completed points, millimetres."""
        return float(self.spread_m.mean() * 1e3)

    @property
    def uncertainty_mm(self) -> float:
        """The uncertainty reported for the level (mm): the calibrated expected error
        :attr:`error_mm`, or the raw :attr:`spread_mm` without an error model."""
        return float(self.error_mm) if np.isfinite(self.error_mm) else self.spread_mm

    @property
    def point_uncertainty_m(self) -> np.ndarray:
        """(n_out,) per-point uncertainty (m): :attr:`point_error_m`, else the spread."""
        return self.spread_m if self.point_error_m is None else self.point_error_m


@dataclass(frozen=True)
class ScanEstimate:
    """The pipeline's state after an update.

    Attributes:
        points_m: (N, 3) surface points of the compounded volume.
        labels: (N,) int64 level per point (1..5 = L1..L5, 0 other).
        crops: level name -> :class:`perception.levels.LevelCrop` into ``points_m``.
        levels: level name -> :class:`LevelEstimate` (every level completed so far).
        surface_version: surfaces extracted so far.
        changed: the levels completed by the last update.
    """

    points_m: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    labels: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    crops: Mapping[str, LevelCrop] = field(default_factory=dict)
    levels: Mapping[str, LevelEstimate] = field(default_factory=dict)
    surface_version: int = 0
    changed: tuple[str, ...] = ()


class ScanPipeline:
    """Frames in, per-level completed shapes out; one scan at a time (see module doc).

    Args:
        phantom: the :class:`envs.world.phantom.Phantom` being scanned.
        config: :class:`PipelineConfig`.
        probe: probe geometry of the frames.
        segmenter: ``predict(images) -> masks``; None: the true bone masks.
        level_classifier: ``predict(points) -> labels`` (1..5, 0 other); None: the
            ``oracle``'s true levels.
        completer: a :class:`completion.completer.Completer`; None: no completion.
        error_model: a :class:`completion.uncertainty.ErrorModel` (the calibrated
            expected error of each completion); None: the raw spread only.
        oracle: the true levels (needed without a level classifier).
        levels: the level names that may be completed (e.g. those the patient has).
    """

    def __init__(self, phantom, config: PipelineConfig | None = None, *,
                 probe: CurvilinearProbe | None = None, segmenter=None, level_classifier=None,
                 completer: Completer | None = None, oracle: LevelOracle | None = None,
                 levels: tuple[str, ...] = LUMBAR, error_model: ErrorModel | None = None
                 ) -> None:
        self.config = config = PipelineConfig() if config is None else config
        if not isinstance(config, PipelineConfig):
            raise ValueError(f"config must be a PipelineConfig, got {type(config).__name__}")
        if level_classifier is None and oracle is None:
            raise ValueError("without a level_classifier the pipeline needs the oracle's "
                             "true levels (oracle=LevelOracle(...))")
        check_stages(segmenter=segmenter, level_classifier=level_classifier, oracle=oracle,
                     completer=completer)
        self.phantom, self.probe = phantom, CurvilinearProbe() if probe is None else probe
        self.segmenter, self.level_classifier = segmenter, level_classifier
        self.completer, self.oracle, self.levels = completer, oracle, tuple(levels)
        if error_model is not None and not isinstance(error_model, ErrorModel):
            raise ValueError(f"error_model must be a completion.uncertainty.ErrorModel, got "
                             f"{type(error_model).__name__}")
        self.error_model = error_model
        self.timings = StageTimes(STAGES)
        self.reset()

    def reset(self) -> None:
        """An empty volume and no estimate (a new scan of the same phantom)."""
        self.compounder = Compounder(spacing_m=self.config.compound_spacing_m,
                                     slice_thickness_m=self.config.slice_thickness_m)
        self.estimate = ScanEstimate()
        self.frames = 0

    # ------------------------------------------------------------------ frames
    def add_frames(self, T_world_probe: np.ndarray, T_world_image: np.ndarray | None = None
                   ) -> Frames:
        """Simulate the frames at probe poses ``T_world_probe`` ((N, 4, 4) world), segment
        the ones in contact and compound their masks at ``T_world_image`` ((N, 4, 4)
        tracked image poses; default: the simulated poses), in batches of
        ``frames_per_batch``."""
        T_world_probe = np.asarray(T_world_probe, dtype=np.float64).reshape(-1, 4, 4)
        if T_world_image is not None:
            T_world_image = np.asarray(T_world_image, dtype=np.float64).reshape(-1, 4, 4)
            if len(T_world_image) != len(T_world_probe):
                raise ValueError(f"T_world_image has {len(T_world_image)} poses for "
                                 f"{len(T_world_probe)} probe poses")
        step = self.config.frames_per_batch
        kept, last_image, last_pose = [], None, None
        for s in range(0, len(T_world_probe), step):
            part = slice(s, s + step)
            T_img, image, pose = self._add_batch(
                T_world_probe[part], None if T_world_image is None else T_world_image[part])
            kept.append(T_img)
            if pose is not None:
                last_image, last_pose = image, pose
        T_all = np.concatenate(kept) if kept else np.zeros((0, 4, 4))
        self.frames += len(T_all)
        if last_pose is None:
            return Frames(0, T_all, None, None)
        return Frames(len(T_all), T_all, last_pose.copy(),
                      None if last_image is None else last_image.copy())

    def preview(self, T_world_probe: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """B-mode frames at probe poses ``T_world_probe`` ((N, 4, 4) world) for display
        only: ``(images (N, H, W) uint8, T_world_image (N, 4, 4), in_contact (N,))``.
        Nothing is compounded or timed, and no random state is drawn."""
        res = simulate_bmode(self.phantom, np.asarray(T_world_probe, dtype=np.float64)
                             .reshape(-1, 4, 4), self.probe, seed=self.config.speckle_seed,
                             device=self.config.device)
        return res.images, res.T_world_image, np.asarray(res.in_contact, dtype=bool)

    def _add_batch(self, T_world_probe: np.ndarray, T_world_image: np.ndarray | None
                   ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
        """(image poses compounded, last B-mode image, last probe pose in contact) of one
        batch; the pose is None when no frame is in contact, the image also with the
        true masks (no pixels simulated)."""
        cfg = self.config
        oracle = self.segmenter is None
        with self.timings.timed("bmode"):
            # Masks alone are light: larger chunks (same result, fewer passes).
            res = simulate_bmode(self.phantom, T_world_probe, self.probe, seed=cfg.speckle_seed,
                                 device=cfg.device, pixels=not oracle,
                                 chunk_frames=MASK_CHUNK_FRAMES if oracle else 8)
        keep = np.flatnonzero(res.in_contact)
        if len(keep) == 0:
            return np.zeros((0, 4, 4)), None, None
        T_img = (res.T_world_image if T_world_image is None else T_world_image)[keep]
        with self.timings.timed("segmentation"):
            masks = (res.bone_masks[keep] if oracle
                     else np.asarray(self.segmenter.predict(res.images[keep]), dtype=bool))
        with self.timings.timed("compounding"):
            self.compounder.add(masks, T_img)
        return T_img, None if oracle else res.images[keep[-1]], T_world_probe[keep[-1]]

    # ------------------------------------------------------------------ shapes
    def update(self, rng: np.random.Generator | None = None) -> ScanEstimate:
        """Surface points, levels, and completion of each level whose own point count
        changed by more than ``recomplete_tol`` (with posterior draws seeded from
        ``rng``, default a fixed seed). An empty volume keeps the last estimate."""
        with self.timings.timed("surface"):
            pts = extract_surface_points(self.compounder, n=self.config.n_surface_points)
        if len(pts) == 0:
            self.estimate = replace(self.estimate, changed=())
            return self.estimate
        with self.timings.timed("levels"):
            labels = np.asarray(self.oracle.predict(pts) if self.level_classifier is None
                                else self.level_classifier.predict(pts), dtype=np.int64)
            crops = {LUMBAR[k - 1]: c for k, c in
                     level_crops(pts, labels, margin_m=self.config.crop_margin_m).items()
                     if 1 <= k <= len(LUMBAR) and LUMBAR[k - 1] in self.levels}
        est = self.estimate
        self.estimate = ScanEstimate(pts, labels, crops, est.levels, est.surface_version + 1)
        tol = self.config.recomplete_tol
        stale = [n for n, c in crops.items() if n not in est.levels
                 or abs(c.n_level - est.levels[n].n_points) > tol * max(est.levels[n].n_points, 1)]
        return self._complete(stale, draws=self.config.uncertainty_samples, rng=rng)

    def finish(self) -> ScanEstimate:
        """Complete again, from the last surface, every level completed from an earlier
        one (the final shapes use all the data); no posterior draws: each level keeps
        the spread of its previous completion."""
        est = self.estimate
        stale = [n for n in est.crops
                 if n not in est.levels or est.levels[n].surface_version != est.surface_version]
        return self._complete(stale, draws=0, rng=None)

    def _complete(self, names: list[str], draws: int, rng: np.random.Generator | None
                  ) -> ScanEstimate:
        est = self.estimate
        if not names or self.completer is None:
            self.estimate = replace(est, changed=())
            return self.estimate
        partials = [est.points_m[est.crops[n].indices] for n in names]
        outs, spreads = self._run_completer(partials, names, draws, rng)
        levels = dict(est.levels)
        for name, partial, out, spread in zip(names, partials, outs, spreads, strict=True):
            out = np.asarray(out, dtype=np.float64)
            if out.ndim != 2 or out.shape[1] != 3 or not np.isfinite(out).all() or not len(out):
                raise RuntimeError(f"the completer returned an invalid cloud for {name}: "
                                   f"shape {out.shape}")
            prev = est.levels.get(name)
            if spread is None:  # no draws: keep the previous spread where it fits
                spread = (prev.spread_m if prev is not None and len(prev.spread_m) == len(out)
                          else np.zeros(len(out)))
            spread = np.asarray(spread, dtype=np.float64)
            n_level = int(est.crops[name].n_level)
            error_mm, point_error_m = float("nan"), None
            if self.error_model is not None:
                with self.timings.timed("uncertainty"):
                    error_mm, point_mm = self.error_model.predict(partial, out, spread,
                                                                  n_level, name)
                point_error_m = point_mm * 1e-3
            levels[name] = LevelEstimate(name, partial, n_level, out, spread,
                                         Normalization.from_partial(partial),
                                         est.surface_version, error_mm, point_error_m)
        self.estimate = replace(est, levels=levels, changed=tuple(names))
        return self.estimate

    def _run_completer(self, partials: list[np.ndarray], names: list[str], draws: int,
                       rng: np.random.Generator | None) -> tuple[list, list]:
        n_in = int(self.completer.n_in)
        with self.timings.timed("completion"):  # the input resampling is part of the stage
            inputs = [resample(p, n_in, np.random.default_rng(0)) for p in partials]
            if draws:
                # One encoder pass; the draws through the coarse decoder only, from a
                # generator of this pipeline's own (thread-safe, and batchable with other
                # pipelines' levels: see envs.sweep.batching).
                seed = 0 if rng is None else int(rng.integers(2**31))
                gen = torch.Generator().manual_seed(seed)
                return self.completer.complete_with_uncertainty(inputs, names, draws,
                                                                [gen] * len(inputs))
            return self.completer.complete_many(inputs, names), [None] * len(names)

    # ------------------------------------------------------------------ one call
    def scan(self, T_world_probe: np.ndarray, T_world_image: np.ndarray | None = None,
             rng: np.random.Generator | None = None) -> ScanEstimate:
        """A whole scan in one call: add the frames, update, finish."""
        self.add_frames(T_world_probe, T_world_image)
        self.update(rng)
        return self.finish()


def check_stages(completer=None, **predictors) -> None:
    """ValueError unless each given predictor (segmenter, level classifier, oracle) has
    ``predict()`` and the completer is a :class:`completion.completer.Completer`."""
    for name, obj in predictors.items():
        if obj is not None and not callable(getattr(obj, "predict", None)):
            raise ValueError(f"{name} must have a predict() method, got {type(obj).__name__}")
    if completer is not None and not isinstance(completer, Completer):
        raise ValueError(f"completer must have n_in, complete_many() and "
                         f"complete_with_uncertainty() (completion.completer.Completer), got "
                         f"{type(completer).__name__}")


def completed_points(estimate: ScanEstimate) -> tuple[np.ndarray, np.ndarray]:
    """All levels' completed points ((P, 3) world m) and their uncertainty ((P,) m:
    :attr:`LevelEstimate.point_uncertainty_m`)."""
    done = list(estimate.levels.values())
    if not done:
        return np.zeros((0, 3)), np.zeros(0)
    return (np.concatenate([lv.completion_m for lv in done]),
            np.concatenate([lv.point_uncertainty_m for lv in done]))
