"""Train the vertebra-level PointNet; write weights/level_pointnet.pt.

    python -m perception.train.levels [--source chain] [--steps 4000] ...

Clouds come from ``perception.train.data``: ``chain`` runs scripted sweeps through the
simulator, the true bone masks, compounding and surface extraction (the points the
env's pipeline produces); ``chain_unet`` uses the shipped U-Net's masks instead;
``raycast`` uses clean ultrasound-aware ray casts of the meshes; ``env`` runs the
env itself (force-controlled robot, fans in place, the partial cloud after every step;
:func:`perception.train.data.env_samples`); ``env_varied`` the same on the ``varied``
population (curves, deep backs, starts palpated an interspace off: scans that do not
begin at L1); ``env_sacrum`` varied patients scanned by Linear carried on over the
sacrum (the protocols stop at L5-S1, so the other sources hardly ever show the sacrum);
each env source with ``_learned`` (``env_varied_learned``) runs the env's learned chain
(U-Net masks) instead of oracle masks, so the clouds carry the U-Net's false echoes;
``toy_raycast`` ray-casts toy spines (smoke runs only). Sources combine
with ``+`` (``chain+env``; ``mixed`` is ``chain+raycast``).
Each point is labelled by its nearest bone within the level oracle's 4 mm: 1..5
(L1..L5), 6 the sacrum, 0 other (T12, L6, none near). Training seeds are 0..N-1,
held-out seeds start at 100000; the manifest gets held-out per-point accuracy, the
confusion matrix and the level-shift rate (:func:`level_shift`) on each
``--eval-source`` (default: the training sources, ``chain`` for ``mixed``). ``--init``
fine-tunes shipped weights (weights from before the sacrum class get its output,
started as a copy of "other"); ``--eval-only`` scores the weights at ``--out`` on more
sources (e.g. ``chain_unet``) and adds them to their manifest entry. Seeded and resumable.
"""

from __future__ import annotations

import hashlib
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from completion.synthetic import toy_spine
from envs.core.io import cache_dir, update_manifest, write_json_atomic
from envs.world.anatomy import sample_spine
from envs.world.ultrasound import SIMULATOR_VERSION
from perception.levels import (
    CLASS_NAMES,
    N_CLASSES,
    OTHER,
    SACRUM,
    WEIGHTS_FILE,
    WEIGHTS_NAME,
    LevelClassifier,
    normalize_points,
)
from perception.pointnet import PointNetSeg
from perception.segmentation import WEIGHTS_FILE as SEGMENTER_WEIGHTS
from perception.segmentation import BoneSegmenter
from perception.train import data
from perception.train.common import (
    cached_arrays,
    command_line,
    init_provenance,
    parse_dataclass_args,
    record_rescore,
    run_steps,
    seed_run,
)

HELD_OUT_SEED0 = 100_000
MODULE = "perception.train.levels"
#: Env sources: the env's own clouds with oracle masks; each also comes with
#: :data:`LEARNED_SUFFIX`, the clouds of the env's learned chain (U-Net masks: its false
#: echoes, skin-level ones included, labelled other as they lie off the bone).
ENV_SOURCES = ("env", "env_varied", "env_sacrum")
LEARNED_SUFFIX = "_learned"
SOURCES = ("chain", "chain_unet", "raycast", *ENV_SOURCES,
           *(s + LEARNED_SUFFIX for s in ENV_SOURCES), "toy_raycast")
#: Scans per patient of the ``env_sacrum`` source (varied patients, each reset its own
#: start): Linear carried on over the sacrum, so that the sacrum is seen in the clouds.
SACRUM_SCANS = ("linear_caudal", "linear_caudal")
#: Version of the point labels in the cached clouds (2: the sacrum its own class, and
#: the oracle's 4 mm limit instead of 2 mm).
LABEL_VERSION = 2
#: Least points of a true level in a cloud for :func:`level_shift` to judge it.
SHIFT_MIN_POINTS = 100
#: Named combinations of :data:`SOURCES`.
ALIASES = {"mixed": "chain+raycast"}


@dataclass
class Args:
    steps: int = 4000
    batch: int = 8
    lr: float = 1e-3
    n_points: int = 4096
    train_patients: int = 40
    val_patients: int = 6
    sweeps_per_pattern: int = 2
    source: str = "chain"
    eval_source: str = ""  # default: the training sources ("chain" for "mixed")
    env_random_scans: int = 3  # random scans per patient of the "env" source
    cranial_cut: float = 0.0  # chance that a training cloud showing the sacrum is cut at the top
    sacrum_weight: float = 1.0  # weight of the sacrum class in the cross-entropy (others 1)
    init: str = ""  # weights to start from (fine-tuning), e.g. weights/level_pointnet.pt
    seed: int = 0
    threads: int = 0
    max_minutes: float = float("inf")
    ckpt_every: int = 200
    out: Path = WEIGHTS_FILE
    no_manifest: bool = False
    eval_only: bool = False  # score the weights at --out on --eval-source, add to manifest


def split_sources(spec: str, flag: str = "--source") -> tuple[str, ...]:
    """The sources of ``spec`` (``"chain+env"``, an alias of :data:`ALIASES`)."""
    parts = tuple(ALIASES.get(spec, spec).split("+"))
    for p in parts:
        if p not in SOURCES:
            raise ValueError(f"{flag} must be one of {SOURCES} (joined with '+') or "
                             f"{sorted(ALIASES)}, got {spec!r} (unknown {p!r})")
    if len(set(parts)) != len(parts):
        raise ValueError(f"{flag} names a source twice: {spec!r}")
    return parts


def parse_args(argv: list[str] | None = None) -> Args:
    a = parse_dataclass_args(Args, argv, __doc__.splitlines()[0])
    split_sources(a.source)
    if not a.eval_source:
        a.eval_source = "chain" if a.source == "mixed" else a.source
    split_sources(a.eval_source, "--eval-source")
    if not 0.0 <= a.cranial_cut <= 1.0:
        raise ValueError(f"--cranial-cut must be in [0, 1], got {a.cranial_cut}")
    if not (np.isfinite(a.sacrum_weight) and a.sacrum_weight > 0):
        raise ValueError(f"--sacrum-weight must be positive, got {a.sacrum_weight}")
    if min(a.steps, a.batch, a.n_points, a.train_patients, a.val_patients,
           a.sweeps_per_pattern) < 1 or a.env_random_scans < 0:
        raise ValueError("--steps, --batch, --n-points, --train-patients, --val-patients and "
                         "--sweeps-per-pattern must be >= 1, --env-random-scans >= 0")
    if a.init and not Path(a.init).is_file():
        raise ValueError(f"--init: no weights at {a.init}")
    return a


def env_scans(a: Args) -> tuple[str, ...]:
    """The scans of the ``env`` source per patient: every scripted one of
    :data:`perception.train.data.ENV_SCANS` and ``a.env_random_scans`` random ones."""
    scripted = tuple(s for s in data.ENV_SCANS if s not in ("random", "linear_caudal"))
    return scripted + ("random",) * a.env_random_scans


def _make_clouds(seed: int, source: str, a: Args) -> dict[str, np.ndarray]:
    rng = np.random.default_rng([seed, 3])
    clouds, classes = [], []
    base = source.removesuffix(LEARNED_SUFFIX)
    if base in ENV_SOURCES:
        scans = SACRUM_SCANS if base == "env_sacrum" else env_scans(a)
        samples = data.env_samples(
            seed, rng, scans, a.n_points, population="typical" if base == "env" else "varied",
            perception="learned" if source.endswith(LEARNED_SUFFIX) else "oracle")
        clouds, classes = [p for p, _ in samples], [c for _, c in samples]
    elif source in ("raycast", "toy_raycast"):
        if source == "raycast":
            spine = sample_spine(seed)
        else:
            spine = toy_spine(seed)
        for _ in range(len(data.SWEEP_PATTERNS) * a.sweeps_per_pattern):
            p, c = data.raycast_sample(spine, rng, a.n_points)
            clouds.append(p)
            classes.append(c)
    else:
        segmenter = None
        if source == "chain_unet":
            segmenter = BoneSegmenter.pretrained()
        phantom = data.make_phantom(seed)
        for pattern in data.SWEEP_PATTERNS:
            for _ in range(a.sweeps_per_pattern):
                p, c = data.chain_sample(phantom, pattern, rng, a.n_points, segmenter)
                clouds.append(p)
                classes.append(c)
    sizes = np.array([len(p) for p in clouds])
    return {"points": np.concatenate(clouds).astype(np.float32),
            "classes": np.concatenate(classes).astype(np.int8), "sizes": sizes}


def _unet_tag(source: str) -> str:
    """Cache-key part of the sources whose clouds come from the U-Net's masks: the
    first 8 hex digits of the SHA-256 of its weights, so that a retrained U-Net makes
    new clouds ("" for the other sources)."""
    if source != "chain_unet" and not source.endswith(LEARNED_SUFFIX):
        return ""
    return "_unet" + hashlib.sha256(SEGMENTER_WEIGHTS.read_bytes()).hexdigest()[:8]


def patient_clouds(seed: int, source: str, a: Args) -> list[tuple[np.ndarray, np.ndarray]]:
    """The labelled clouds of one patient seed (cached outside the repo)."""
    per = (f"{len(SACRUM_SCANS)}c" if source.startswith("env_sacrum")
           else f"{len(env_scans(a)) - a.env_random_scans}p{a.env_random_scans}r"
           if source.startswith("env") else a.sweeps_per_pattern)
    sim = "" if "raycast" in source else f"_sim{SIMULATOR_VERSION}"
    name = f"{source}_{seed}_{per}_{a.n_points}{sim}{_unet_tag(source)}_lab{LABEL_VERSION}.npz"
    f = cached_arrays(cache_dir("levels") / name,
                      lambda: _make_clouds(seed, source, a))
    bounds = np.concatenate([[0], np.cumsum(f["sizes"])])
    return [(f["points"][s:e].astype(np.float64), f["classes"][s:e].astype(np.int64))
            for s, e in zip(bounds[:-1], bounds[1:], strict=True) if e - s >= 64]


def load_set(seeds: range, sources: tuple[str, ...], a: Args, desc: str):
    out = []
    for s in tqdm(seeds, desc=desc, unit="patient"):
        for src in sources:
            out += patient_clouds(s, src, a)
    return out


def batch_tensors(clouds, idx, n: int, rng: np.random.Generator, augment: bool,
                  cranial_cut: float = 0.0):
    """A batch of ``n``-point clouds (network input) and their classes. With
    ``augment``, each cloud gets a random pose (:func:`perception.train.data.augment_cloud`)
    and, with probability ``cranial_cut``, its cranial end cut off when it shows the
    sacrum: a scan begun below L1 that can still be counted up from the sacrum (a cut
    cloud without that anchor would teach a guess)."""
    xs, ys = [], []
    for i in idx:
        pts, cls = clouds[i]
        if augment:
            anchored = np.count_nonzero(cls == SACRUM) >= SHIFT_MIN_POINTS
            pts, keep = data.augment_cloud(pts, rng,
                                           cranial_cut_p=cranial_cut if anchored else 0.0)
            cls = cls[keep]
        pick = rng.choice(len(pts), n, replace=len(pts) < n)
        xs.append(normalize_points(pts[pick]))
        ys.append(cls[pick])
    return torch.from_numpy(np.stack(xs)), torch.from_numpy(np.stack(ys))


def level_shift(classes: np.ndarray, pred: np.ndarray,
                min_points: int = SHIFT_MIN_POINTS) -> tuple[int, int]:
    """(levels judged, levels misassigned) of one cloud: a true lumbar level with at
    least ``min_points`` points is misassigned when the most common lumbar label
    predicted on its points is another level (the failure that moves a completion a
    whole vertebra: a cloud counted from the wrong end). Points predicted other or
    sacrum do not vote."""
    judged = wrong = 0
    for level in range(1, SACRUM):
        votes = pred[classes == level]
        if len(votes) < min_points:
            continue
        counts = np.bincount(votes, minlength=SACRUM)[1:SACRUM]
        judged += 1
        wrong += bool(counts.any() and int(counts.argmax()) + 1 != level)
    return judged, wrong


def evaluate(clf: LevelClassifier, clouds) -> dict:
    """Per-point accuracy, the confusion matrix (rows true, columns predicted, in
    :data:`CLASS_NAMES`), and the level shift (:func:`level_shift`): the fraction of
    judged levels misassigned and of clouds with two or more misassigned."""
    conf = np.zeros((N_CLASSES, N_CLASSES), dtype=np.int64)
    per_cloud, judged, wrong, shifted = [], 0, 0, 0
    for pts, cls in clouds:
        pred = clf.predict_classes(pts)
        np.add.at(conf, (cls, pred), 1)
        per_cloud.append(float(np.mean(pred == cls)))
        j, w = level_shift(cls, pred)
        judged, wrong, shifted = judged + j, wrong + w, shifted + (w >= 2)
    total = conf.sum()
    recall = conf.diagonal() / np.maximum(conf.sum(axis=1), 1)
    return {"accuracy": float(conf.trace() / max(total, 1)),
            "accuracy_per_cloud_min": float(min(per_cloud)) if per_cloud else float("nan"),
            "recall": dict(zip(CLASS_NAMES, recall.round(4).tolist(), strict=True)),
            "sacrum_as_l5": float(conf[SACRUM, SACRUM - 1] / max(conf[SACRUM].sum(), 1)),
            "levels_misassigned": float(wrong / max(judged, 1)),
            "clouds_shifted": float(shifted / max(len(clouds), 1)),
            "confusion_matrix": {"classes": list(CLASS_NAMES), "rows_true_cols_pred":
                                 conf.tolist()},
            "clouds": len(clouds), "points": int(total)}


def held_out_sets(a: Args) -> dict[str, list]:
    """The held-out clouds of every ``--eval-source``, by source."""
    seeds = range(HELD_OUT_SEED0, HELD_OUT_SEED0 + a.val_patients)
    return {src: load_set(seeds, (src,), a, f"held-out clouds ({src})")
            for src in split_sources(a.eval_source, "--eval-source")}


def evaluate_only(a: Args, argv: list[str] | None = None) -> dict:
    """Score the weights at ``a.out`` on the held-out clouds of every ``--eval-source``
    and add the scores to their manifest entry (``rescored``, by world version)."""
    clf = LevelClassifier.pretrained(a.out, device="cpu")
    by_source = {src: evaluate(clf, clouds) for src, clouds in held_out_sets(a).items()}
    if not a.no_manifest:
        record_rescore(WEIGHTS_NAME, a.out.name, by_source, command_line(MODULE, argv))
    for src, s in by_source.items():
        print(src, {k: round(s[k], 4) for k in ("accuracy", "levels_misassigned",
                                                "clouds_shifted", "sacrum_as_l5")},
              {"recall": s["recall"]})
    return by_source


def class_weights(sacrum_weight: float = 1.0) -> torch.Tensor:
    """(N_CLASSES,) cross-entropy weights: 1 for every class, ``sacrum_weight`` for the
    sacrum (which the scans show least and the network most often calls L5)."""
    w = torch.ones(N_CLASSES)
    w[SACRUM] = float(sacrum_weight)
    return w


def main(argv: list[str] | None = None) -> dict:
    a = parse_args(argv)
    rng = seed_run(a.seed, a.threads)
    if a.eval_only:
        return evaluate_only(a, argv)
    sources = split_sources(a.source)
    train = load_set(range(a.train_patients), sources, a, "train clouds")
    val = held_out_sets(a)
    if not train or not all(val.values()):
        raise RuntimeError("no usable clouds (the sweeps saw too little bone)")

    init_from = init_provenance(a.init, WEIGHTS_FILE, WEIGHTS_NAME)
    model = (LevelClassifier.pretrained(a.init, device="cpu").model.with_classes(
        N_CLASSES, copy_from=OTHER).train() if a.init else PointNetSeg(n_classes=N_CLASSES))
    opt = torch.optim.AdamW(model.parameters(), lr=a.lr, weight_decay=1e-4)
    key = {k: str(v) for k, v in asdict(a).items()
           if k in ("steps", "batch", "lr", "n_points", "train_patients", "sweeps_per_pattern",
                    "source", "seed", "init", "env_random_scans", "cranial_cut")}
    if a.sacrum_weight != 1.0:  # keeps the resume key of runs from before the option
        key["sacrum_weight"] = str(a.sacrum_weight)
    key["simulator"] = str(SIMULATOR_VERSION)
    key["labels"] = str(LABEL_VERSION)
    state_path = cache_dir("levels") / f"state_{a.source}_{a.seed}.pt"

    weight = class_weights(a.sacrum_weight)

    def batch_loss() -> torch.Tensor:
        x, y = batch_tensors(train, rng.integers(0, len(train), a.batch), a.n_points, rng, True,
                             a.cranial_cut)
        return F.cross_entropy(model(x).reshape(-1, N_CLASSES), y.reshape(-1), weight=weight)

    step, losses, train_time = run_steps(
        model, opt, batch_loss, steps=a.steps, lr=a.lr, max_minutes=a.max_minutes,
        ckpt_every=a.ckpt_every, state_path=state_path, rng=rng, key=key, desc="train PointNet")
    clf = LevelClassifier(model.eval(), device="cpu")
    by_source = {src: evaluate(clf, clouds) for src, clouds in val.items()}
    scores = next(iter(by_source.values()))
    report = {"file": str(a.out.name), "command": command_line(MODULE, argv), "source": a.source,
              "eval_source": a.eval_source, "train_seeds": [0, a.train_patients - 1],
              "held_out_seeds": [HELD_OUT_SEED0, HELD_OUT_SEED0 + a.val_patients - 1],
              "train_clouds": len(train), "steps_done": step, "steps": a.steps,
              "train_time_s": round(train_time, 1), "torch_threads": torch.get_num_threads(),
              "loss_first_20": float(np.mean(losses[:20])) if losses else None,
              "loss_last_20": float(np.mean(losses[-20:])) if losses else None,
              "sacrum_weight": a.sacrum_weight, "held_out": scores, "config": model.config,
              "init": a.init or None, "init_from": init_from}
    if len(by_source) > 1:
        report["held_out_by_source"] = by_source
    clf.save(a.out, scores={k: v for k, v in scores.items() if k != "confusion_matrix"})
    if not a.no_manifest:
        update_manifest(WEIGHTS_NAME, report)
    write_json_atomic(cache_dir("levels") / f"report_{a.source}_{a.seed}.json", report)
    print({k: report[k] for k in ("steps_done", "loss_first_20", "loss_last_20")},
          {k: scores[k] for k in ("accuracy", "recall")})
    return report


if __name__ == "__main__":
    main()
