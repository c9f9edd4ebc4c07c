"""Training pairs (ray-cast partial, complete surface) from synthetic spines, cached on disk.

Seeds split (never mixed): training spines use seeds ``TRAIN_SEED0`` (1000) upwards,
validation (best-checkpoint choice) ``VAL_SEEDS`` (900-949), held-out test ``TEST_SEEDS``
(0-99). Spines come from ``envs.world.anatomy.sample_spine`` when it is importable and
otherwise from :func:`completion.synthetic.toy_spine` (``source="auto"``).

Each seed's pairs are cached as one ``.npz`` under ``$ROBOUS_CACHE/completion``
(default ``~/.cache/robous/completion``), outside the repository. Clouds in the cache
are normalised per pair (paper units, centred on the raw partial's centroid); the
centre (metres) and scale (units per metre) are stored to go back to the world.
"""

from __future__ import annotations

import warnings

import numpy as np
import torch
from torch.utils.data import Dataset

from completion.baselines import MeanShapeTemplate
from completion.metrics import Normalization, arch_mask
from completion.partial import raycast_partials, resample
from completion.synthetic import toy_spine
from envs.core.geometry import sample_complete
from envs.core.io import atomic_path, cache_dir
from envs.core.labels import LUMBAR
from envs.world.anatomy import sample_spine

LEVELS = LUMBAR  #: the levels the network completes (envs.core.labels.LUMBAR)
TRAIN_SEED0 = 1000
VAL_SEEDS = tuple(range(900, 950))
TEST_SEEDS = tuple(range(100))
MIN_PARTIAL_POINTS = 64
CACHE_VERSION = 1
#: Marching-cubes spacing of ``sample_spine`` meshes for training and test pairs (metres):
#: 1 mm builds a spine several times faster than the 0.5 mm default; 4096-point samples
#: of the two meshes of one vertebra are 0.9 mm RMS Chamfer apart (mostly sampling).
DATA_SPACING_M = 1e-3


def spine_source() -> str:
    """What ``source="auto"`` means: ``"anatomy"``, the procedural spines of
    :func:`envs.world.anatomy.sample_spine` (``"toy"`` is the primitive spine of
    :mod:`completion.synthetic`, for tests)."""
    return "anatomy"


def spine_for_seed(seed: int, source: str = "auto", spacing_m: float = DATA_SPACING_M):
    """The :class:`envs.world.anatomy.Spine` of ``seed`` from ``source`` (auto / anatomy / toy).

    ``spacing_m`` is the marching-cubes spacing of ``sample_spine`` (metres).
    """
    if source not in ("auto", "anatomy", "toy"):
        raise ValueError(f"source must be 'auto', 'anatomy' or 'toy', got {source!r}")
    if source == "auto":
        source = spine_source()
    if source == "anatomy":
        return sample_spine(int(seed), spacing_m=spacing_m)
    return toy_spine(int(seed))


def make_pairs(meshes: dict, landmarks: dict, rng: np.random.Generator, views: int = 2,
               n_in: int = 2048, n_truth: int = 4096, back_surface=None,
               levels: tuple[str, ...] = LEVELS, **raycast_kw) -> dict[str, np.ndarray]:
    """Pairs of one spine: ``views`` random ray-cast sweeps, every seen level of ``levels``.

    Returns the arrays of :func:`pairs_from_partials`.
    """
    if views < 1:
        raise ValueError(f"views must be >= 1, got {views}")
    partials = [raycast_partials(meshes, levels, rng, back_surface=back_surface, **raycast_kw)
                for _ in range(views)]
    return pairs_from_partials(partials, meshes, landmarks, rng, n_in, n_truth)


def pairs_from_partials(partials: list[dict[str, np.ndarray]], meshes: dict, landmarks: dict,
                        rng: np.random.Generator, n_in: int = 2048,
                        n_truth: int = 4096) -> dict[str, np.ndarray]:
    """Pair each partial (world metres, per view and level) with its level's complete cloud.

    Returns arrays: ``partial`` (P, n_in, 3) and ``complete`` (P, n_truth, 3) in units,
    ``partial_raw_count`` (P,), ``level`` (P,) 0..4, ``center_m`` (P, 3),
    ``scale_per_m`` (P,), ``arch`` (P, n_truth) bool (truth point on the arch).
    Partials with fewer than ``MIN_PARTIAL_POINTS`` points are skipped.
    """
    levels = sorted({lv for view in partials for lv in view}, key=LEVELS.index)
    truth = {lv: sample_complete(meshes[lv], n_truth, seed=int(rng.integers(2**31)))
             for lv in levels}
    arch = {}
    for lv in levels:
        b, la = landmarks.get(f"{lv}/body_center"), landmarks.get(f"{lv}/lamina_center")
        arch[lv] = (arch_mask(truth[lv], b, la) if b is not None and la is not None
                    else np.zeros(n_truth, bool))
    out: dict[str, list] = {k: [] for k in ("partial", "complete", "partial_raw_count", "level",
                                            "center_m", "scale_per_m", "arch")}
    for view in partials:
        for lv in levels:
            p = view.get(lv)
            if p is None or len(p) < MIN_PARTIAL_POINTS:
                continue
            norm = Normalization.from_partial(p)
            out["partial"].append(norm.apply(resample(p, n_in, rng)).astype(np.float32))
            out["complete"].append(norm.apply(truth[lv]).astype(np.float32))
            out["partial_raw_count"].append(len(p))
            out["level"].append(LEVELS.index(lv))
            out["center_m"].append(norm.center_m)
            out["scale_per_m"].append(norm.scale_per_m)
            out["arch"].append(arch[lv])
    if not out["level"]:
        raise ValueError("no level was seen by the sweeps")
    return {k: np.asarray(v) for k, v in out.items()}


def load_or_make(seed: int, views: int = 2, source: str = "auto", n_in: int = 2048,
                 n_truth: int = 4096) -> dict[str, np.ndarray]:
    """The cached pairs of spine ``seed`` (made and cached on first use)."""
    src = spine_source() if source == "auto" else source
    tag = f"{src}{DATA_SPACING_M * 1e3:g}mm" if src == "anatomy" else src
    folder = cache_dir("completion") / f"v{CACHE_VERSION}_{tag}_v{views}_{n_in}_{n_truth}"
    path = folder / f"{seed}.npz"
    if path.exists():
        try:
            with np.load(path) as f:
                return {k: f[k] for k in f.files}
        except (OSError, ValueError, EOFError):
            warnings.warn(f"cache file {path} is unreadable; remaking it", stacklevel=2)
    spine = spine_for_seed(seed, src)
    rng = np.random.default_rng([int(seed), 7])
    data = make_pairs(spine.meshes, spine.landmarks, rng, views, n_in, n_truth)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, **data)
    return data


class PairDataset(Dataset):
    """Torch dataset of cached pairs over ``seeds`` (see :func:`load_or_make`).

    Items: ``(partial (n_in, 3), complete (n_truth_sub, 3), level (), template
    (n_coarse, 3))`` float32 / int64 tensors in units; ``template`` is the level's mean
    shape fitted to the partial (set by :meth:`attach_templates` before use).
    ``truth_points`` draws a random subset of the truth per item (fewer points make the
    training Chamfer cheaper); ``mirror`` flips world x at random (the anatomy is
    left-right symmetric).
    """

    def __init__(self, seeds, views: int = 2, source: str = "auto", n_in: int = 2048,
                 n_truth: int = 4096, truth_points: int | None = None, mirror: bool = False,
                 progress: bool = False):
        seeds = list(seeds)
        if not seeds:
            raise ValueError("seeds is empty")
        it = seeds
        if progress:
            from tqdm import tqdm

            it = tqdm(seeds, desc="pairs", unit="spine")
        parts = [load_or_make(s, views, source, n_in, n_truth) for s in it]
        self.data = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
        self.seed = np.concatenate([np.full(len(p["level"]), s) for s, p in zip(seeds, parts,
                                                                               strict=True)])
        self.truth_points = truth_points
        self.mirror = mirror

    @classmethod
    def from_arrays(cls, data: dict[str, np.ndarray], truth_points: int | None = None,
                    mirror: bool = False) -> PairDataset:
        """A dataset over pairs already made (the dict of :func:`make_pairs`)."""
        if "level" not in data or len(data["level"]) == 0:
            raise ValueError("data holds no pairs")
        self = cls.__new__(cls)
        self.data = data
        self.seed = np.full(len(data["level"]), -1)
        self.truth_points = truth_points
        self.mirror = mirror
        return self

    def attach_templates(self, model) -> None:
        """Fit ``model``'s mean shapes to every partial (``model.fit_templates_units``)."""
        d = self.data
        d["template"] = model.fit_templates_units(d["partial"], d["level"], d["center_m"],
                                                  d["scale_per_m"])

    def mean_shapes(self, max_spines: int = 20):
        """:class:`MeanShapeTemplate` of the complete clouds of the first ``max_spines``
        spines (one truth per spine and level, whatever the views)."""
        clouds: dict[str, list[np.ndarray]] = {lv: [] for lv in LEVELS}
        seen: set[tuple[int, int]] = set()
        spines = list(dict.fromkeys(int(s) for s in self.seed))[:max_spines]
        for i in range(len(self)):
            key = (int(self.seed[i]), int(self.data["level"][i]))
            if key[0] in spines and key not in seen:
                seen.add(key)
                clouds[LEVELS[key[1]]].append(self.world(i, "complete"))
        return MeanShapeTemplate.fit({k: v for k, v in clouds.items() if v})

    def __len__(self) -> int:
        return len(self.data["level"])

    def __getitem__(self, i: int):
        if "template" not in self.data:
            raise RuntimeError("call attach_templates(model) before reading items")
        partial = self.data["partial"][i]
        complete = self.data["complete"][i]
        template = self.data["template"][i]
        if self.truth_points is not None and self.truth_points < len(complete):
            # torch's generator: seeded by torch.manual_seed and saved with a run.
            complete = complete[torch.randperm(len(complete))[: self.truth_points].numpy()]
        if self.mirror and float(torch.rand(())) < 0.5:
            flip = np.array([-1.0, 1.0, 1.0], dtype=np.float32)
            partial, complete, template = partial * flip, complete * flip, template * flip
        return (torch.from_numpy(np.ascontiguousarray(partial, dtype=np.float32)),
                torch.from_numpy(np.ascontiguousarray(complete, dtype=np.float32)),
                torch.tensor(int(self.data["level"][i])),
                torch.from_numpy(np.ascontiguousarray(template, dtype=np.float32)))

    def world(self, i: int, key: str = "complete") -> np.ndarray:
        """Cloud ``key`` of pair ``i`` back in world metres."""
        return self.data[key][i] / self.data["scale_per_m"][i] + self.data["center_m"][i]
