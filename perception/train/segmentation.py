"""Train the bone-segmentation U-Net on simulated frames; write weights/bone_unet.pt.

    python -m perception.train.segmentation [--steps 6000] [--train-patients 40] ...
    python -m perception.train.segmentation --env-frames-per-patient 150 \
        --init weights/bone_unet.pt --steps 1200     # fine-tune for both probes

Frames come from ``perception.train.data.segmentation_frames`` (freehand-like poses over
synthetic patients and gel phantoms, true masks from the simulator), cached outside the
repo. With ``--env-frames-per-patient``, every batch is half frames of the default
probe (256 x 256, cropped) and half whole frames of the sweep environment's probe
(:func:`envs.world.ultrasound.env_probe`, 128 x 128), so one network serves both; the
held-out scores are given per probe. Training seeds are 0..N-1 and held-out seeds
start at 100000, so the scores in the manifest are on patients never seen in
training. Seeded and resumable: rerunning the same command continues from the last
checkpoint in the cache folder.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from envs.core.io import cache_dir, save_figure, update_manifest, write_json_atomic
from envs.world.ultrasound import SIMULATOR_VERSION, CurvilinearProbe, env_probe
from perception.segmentation import (
    WEIGHTS_FILE,
    WEIGHTS_NAME,
    BoneSegmenter,
    dice_bce_loss,
    dice_score,
    mean_surface_distance,
)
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
from perception.unet import UNet

HELD_OUT_SEED0 = 100_000
MODULE = "perception.train.segmentation"


@dataclass
class Args:
    steps: int = 6000
    batch: int = 16
    crop: int = 128  # training window (px), 0 for whole frames; inference runs on whole frames
    lr: float = 2e-3
    base: int = 8
    train_patients: int = 40
    val_patients: int = 6
    frames_per_patient: int = 150
    env_frames_per_patient: int = 0  # frames per patient at the env probe (0: none)
    init: str = ""  # weights to start from (fine-tuning), e.g. weights/bone_unet.pt
    source: str = "sim"  # "sim" (the simulator) or "synthetic" (procedural toy frames)
    seed: int = 0
    threads: int = 0
    max_minutes: float = float("inf")
    ckpt_every: int = 200
    out: Path = WEIGHTS_FILE
    figure: Path = WEIGHTS_FILE.with_name(f"{WEIGHTS_NAME}_heldout.png")
    no_manifest: bool = False
    no_randomise: bool = False  # no domain randomisation of the scanner settings
    eval_only: bool = False  # score the weights at --out on the held-out frames, add to manifest


def parse_args(argv: list[str] | None = None) -> Args:
    a = parse_dataclass_args(Args, argv, __doc__.splitlines()[0])
    if a.source not in ("sim", "synthetic"):
        raise ValueError(f"--source must be 'sim' or 'synthetic', got {a.source!r}")
    if a.crop < 0 or a.crop % 16:
        raise ValueError(f"--crop must be 0 or a positive multiple of 16, got {a.crop}")
    if a.steps < 1 or a.batch < 1 or a.train_patients < 1 or a.val_patients < 1:
        raise ValueError("--steps, --batch, --train-patients and --val-patients must be >= 1")
    return a


def patient_frames(seed: int, a: Args, env: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """(images, masks) of one patient seed, from the cache when already made; ``env``:
    at the sweep environment's probe (``--env-frames-per-patient`` frames)."""
    n = a.env_frames_per_patient if env else a.frames_per_patient

    def make() -> dict[str, np.ndarray]:
        if a.source == "sim":
            im, m = data.segmentation_frames(seed, n, probe=env_probe() if env else None,
                                             randomise=not a.no_randomise)
        else:
            im, m = data.synthetic_frames(np.random.default_rng([seed, 2]), n)
        return {"images": im, "masks": np.packbits(m, axis=-1), "width": np.array(m.shape[-1])}

    sim = f"_sim{SIMULATOR_VERSION}" if a.source == "sim" else ""
    dr = "_fixed" if a.no_randomise else ""
    name = f"{a.source}_{seed}_{n}{'_env' if env else ''}{sim}{dr}.npz"
    f = cached_arrays(cache_dir("segmentation") / name, make)
    masks = np.unpackbits(f["masks"], axis=-1, count=int(f["width"])).astype(bool)
    return f["images"], masks


def load_set(seeds: range, a: Args, desc: str, env: bool = False
             ) -> tuple[np.ndarray, np.ndarray]:
    ims, ms = [], []
    for s in tqdm(seeds, desc=desc, unit="patient"):
        im, m = patient_frames(s, a, env)
        ims.append(im)
        ms.append(m)
    return np.concatenate(ims), np.concatenate(ms)


def pixel_spacing_m(a: Args, env: bool = False) -> tuple[float, float]:
    """(row, column) pixel size in metres of the simulator's probe image (``env``: the
    sweep environment's probe)."""
    if a.source == "synthetic":
        return (5e-4, 5e-4)
    T = np.asarray((env_probe() if env else CurvilinearProbe()).T_probe_image)
    return (float(np.linalg.norm(T[:3, 1])), float(np.linalg.norm(T[:3, 0])))


def evaluate(seg: BoneSegmenter, images: np.ndarray, masks: np.ndarray,
             spacing: tuple[float, float]) -> dict[str, float]:
    """Dice (pooled over frames, and mean per frame with bone) and mean surface distance."""
    pred = seg.predict(images)
    with_bone = masks.reshape(len(masks), -1).any(axis=1)
    per = [dice_score(p, t) for p, t in zip(pred[with_bone], masks[with_bone], strict=True)]
    msd = [mean_surface_distance(p, t, spacing) for p, t in
           zip(pred[with_bone], masks[with_bone], strict=True)]
    msd_f = np.asarray(msd)
    return {"dice_pooled": dice_score(pred, masks),
            "dice_mean_per_frame": float(np.mean(per)) if per else float("nan"),
            "msd_mm_median": float(np.median(msd_f) * 1e3) if len(msd_f) else float("nan"),
            "msd_mm_mean_finite": float(np.mean(msd_f[np.isfinite(msd_f)]) * 1e3)
            if np.isfinite(msd_f).any() else float("nan"),
            "frames_missed_entirely": int(np.sum(~np.isfinite(msd_f))),
            "frames": int(len(images)), "frames_with_bone": int(with_bone.sum())}


def pad_to_multiple(images: np.ndarray, masks: np.ndarray, multiple: int = 16
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Zero-pad frames (bottom, right) to sizes the U-Net's four poolings divide."""
    ph, pw = (-images.shape[1]) % multiple, (-images.shape[2]) % multiple
    if ph or pw:
        images = np.pad(images, ((0, 0), (0, ph), (0, pw)))
        masks = np.pad(masks, ((0, 0), (0, ph), (0, pw)))
    return images, masks


def heldout_figure(path: Path, images: np.ndarray, pred: np.ndarray, truth: np.ndarray) -> None:
    """A PNG grid: one column per frame; rows frame, prediction, truth."""
    import matplotlib  # optional: matplotlib, loaded only for the figure

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(images)
    fig, axes = plt.subplots(3, n, figsize=(2.2 * n, 6.6), squeeze=False)
    for j in range(n):
        for i, (img, title) in enumerate(((images[j], "frame"), (pred[j], "U-Net"),
                                          (truth[j], "truth"))):
            axes[i, j].imshow(img, cmap="gray", interpolation="nearest")
            axes[i, j].set_axis_off()
            if j == 0:
                axes[i, j].set_title(title, loc="left", fontsize=9)
    fig.tight_layout()
    save_figure(fig, path, dpi=80)


def held_out(a: Args) -> tuple[tuple[np.ndarray, np.ndarray], tuple | None]:
    """The held-out (images, masks), and those at the env probe (None without
    ``--env-frames-per-patient``)."""
    seeds = range(HELD_OUT_SEED0, HELD_OUT_SEED0 + a.val_patients)
    val = load_set(seeds, a, "held-out frames")
    env_val = (load_set(seeds, a, "held-out frames (env probe)", env=True)
               if a.env_frames_per_patient else None)
    return val, env_val


def score(seg: BoneSegmenter, a: Args, val: tuple, env_val: tuple | None) -> dict:
    """Held-out scores of ``seg`` (see :func:`evaluate`), the env probe's under
    ``"env_probe"``."""
    scores = evaluate(seg, *val, pixel_spacing_m(a))
    if env_val is not None:
        scores["env_probe"] = evaluate(seg, *env_val, pixel_spacing_m(a, env=True))
    return scores


def evaluate_only(a: Args, argv: list[str] | None = None) -> dict:
    """Score the weights at ``a.out`` on the held-out frames of the current world and add
    the scores to their manifest entry (``rescored``, by world version)."""
    seg = BoneSegmenter.pretrained(a.out, device="cpu")
    scores = score(seg, a, *held_out(a))
    if not a.no_manifest:
        record_rescore(WEIGHTS_NAME, a.out.name, scores, command_line(MODULE, argv))
    print(scores)
    return scores


def main(argv: list[str] | None = None) -> dict:
    a = parse_args(argv)
    rng = seed_run(a.seed, a.threads)
    if a.eval_only:
        return evaluate_only(a, argv)
    train_x, train_y = load_set(range(a.train_patients), a, "train frames")
    (val_x, val_y), env_val = held_out(a)
    train_x, train_y = pad_to_multiple(train_x, train_y)
    env_sets = None
    if a.env_frames_per_patient:
        env_sets = pad_to_multiple(*load_set(range(a.train_patients), a,
                                             "train frames (env probe)", env=True))

    init_from = init_provenance(a.init, WEIGHTS_FILE, WEIGHTS_NAME)
    model = (BoneSegmenter.pretrained(a.init, device="cpu").model.train() if a.init
             else UNet(base=a.base))
    opt = torch.optim.AdamW(model.parameters(), lr=a.lr, weight_decay=1e-4)
    key = {k: str(v) for k, v in asdict(a).items()
           if k in ("batch", "crop", "lr", "base", "train_patients", "frames_per_patient", "source",
                    "seed", "steps", "env_frames_per_patient", "init", "no_randomise")}
    key["simulator"] = str(SIMULATOR_VERSION)
    tag = "_env" if a.env_frames_per_patient else ""
    state_path = cache_dir("segmentation") / f"state_{a.source}_{a.seed}{tag}.pt"

    def draw(images: np.ndarray, masks: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
        idx = rng.integers(0, len(images), n)
        x, y = data.augment_frames(images[idx], masks[idx], rng)
        if a.crop and min(x.shape[1:]) > a.crop:
            x, y = data.random_crops(x, y, a.crop, rng)
        return x, y

    def batch_loss() -> torch.Tensor:
        if env_sets is None:
            x, y = draw(train_x, train_y, a.batch)
        else:  # half of each probe; whole env frames when they match the crop
            x0, y0 = draw(train_x, train_y, a.batch - a.batch // 2)
            x1, y1 = draw(*env_sets, a.batch // 2)
            if x0.shape[1:] != x1.shape[1:]:
                raise ValueError(f"--crop {a.crop} must equal the env frame size "
                                 f"{x1.shape[1:]} to mix the probes in one batch")
            x, y = np.concatenate([x0, x1]), np.concatenate([y0, y1])
        x = torch.from_numpy(x).float().div_(255)[:, None]
        y = torch.from_numpy(y).float()[:, None]
        return dice_bce_loss(model(x), y)

    step, losses, train_time = run_steps(
        model, opt, batch_loss, steps=a.steps, lr=a.lr, max_minutes=a.max_minutes,
        ckpt_every=a.ckpt_every, state_path=state_path, rng=rng, key=key, desc="train U-Net")
    seg = BoneSegmenter(model.eval(), device="cpu")
    scores = score(seg, a, (val_x, val_y), env_val)
    pick = np.linspace(0, len(val_x) - 1, 8).astype(int)
    heldout_figure(a.figure, val_x[pick], seg.predict(val_x[pick]), val_y[pick])
    report = {"file": str(a.out.name), "command": command_line(MODULE, argv), "source": a.source,
              "train_seeds": [0, a.train_patients - 1],
              "held_out_seeds": [HELD_OUT_SEED0, HELD_OUT_SEED0 + a.val_patients - 1],
              "frames_train": int(len(train_x)), "steps_done": step, "steps": a.steps,
              "train_time_s": round(train_time, 1), "torch_threads": torch.get_num_threads(),
              "loss_first_20": float(np.mean(losses[:20])) if losses else None,
              "loss_last_20": float(np.mean(losses[-20:])) if losses else None,
              "held_out": scores, "figure": str(a.figure.name),
              "config": model.config, "init": a.init or None, "init_from": init_from}
    seg.save(a.out, scores=scores)
    if not a.no_manifest:
        update_manifest(WEIGHTS_NAME, report)
    write_json_atomic(cache_dir("segmentation") / f"report_{a.source}_{a.seed}.json", report)
    print({k: report[k] for k in ("steps_done", "loss_first_20", "loss_last_20", "held_out")})
    return report


if __name__ == "__main__":
    main()
