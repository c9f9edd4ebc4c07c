"""Calibrate the completion uncertainty: scan held-out patients, fit the error model,
score it on unseen ones, write the reliability diagram.

    python -m agents.calibrate                       # fit on 24 patients, score on 12
    python -m agents.calibrate --train-patients 4 --test-patients 2 --out results/cal

Every patient is scanned with Linear, Zig-Zag and a random walk of the segment menu
(:mod:`envs.sweep.menu`; seeded, the stop kept out of the first two steps) through the
learned chain. After every step, each completed level gives a record: the features of
:mod:`completion.uncertainty` (no ground truth), its actual RMS Chamfer error
(``cd_mm``), and, after the second step and at the end, 128 of its completed points with
their actual distance to the true surface. :class:`completion.uncertainty.ErrorModel`
is fitted on the training patients (seeds from :data:`TRAIN_SEED0`) and scored on the
test patients (from :data:`TEST_SEED0`): per level the Spearman correlation of predicted
and actual error mid-scan (after the second step) and at the end, and the mean of
predicted / actual; per point the AUROC of the predicted error for points off by more
than 2 mm; the same for the network's raw posterior spread, for comparison. Outputs in
``--out``: ``calibration.json``, ``calibration.md``, ``reliability.png``; ``--ship``
writes the fit to ``weights/uncertainty.json`` and its scores to the manifest.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import torch
from scipy.stats import spearmanr

from completion.uncertainty import (
    ERROR_MODEL_FILE,
    ErrorModel,
    describe,
    level_features,
    point_features,
)
from envs.core.io import (
    save_figure,
    update_manifest,
    write_json_atomic,
    write_npz_atomic,
    write_text_atomic,
)
from envs.sweep.env import LumbarSweepEnv
from envs.sweep.menu import menu_actions
from envs.world.patients import SyntheticPatients

#: First seeds of the calibration patients (no network was trained or selected on them).
TRAIN_SEED0, TEST_SEED0 = 260_000, 270_000
POLICIES = ("linear", "zigzag", "random")
POINTS_PER_LEVEL = 128
#: A completed point off by more than this (mm) counts as wrong (the AUROC's label).
WRONG_MM = 2.0

_ENV: dict = {}


def _env() -> LumbarSweepEnv:
    """This worker's env (learned chain; patients given per episode)."""
    if "env" not in _ENV:
        torch.set_num_threads(1)
        _ENV["env"] = LumbarSweepEnv(patients=SyntheticPatients([0]), perception="learned",
                                     protocol="linear", error_model=False)
    return _ENV["env"]


def scan_records(seed: int, policy: str) -> dict[str, np.ndarray]:
    """Records of one episode on patient ``seed`` under ``policy`` (see module doc)."""
    env = _env()
    env.source = SyntheticPatients([seed])
    rng = np.random.default_rng(seed)
    _, info = env.reset(seed=seed, options={"protocol": "zigzag" if policy == "zigzag"
                                            else "linear"})
    table = menu_actions(env.config.max_step_m, env.config.max_tilt_rad)
    scripted = None if policy == "random" else env.scripted_actions(policy)
    lv_rows, pt_rows, done, t = [], [], False, 0
    while not done:
        if scripted is not None:
            action = scripted[min(t, len(scripted) - 1)]
        else:
            action = table[rng.integers(len(table) - (1 if t < 2 else 0))]
        _, _, term, trunc, info = env.step(action)
        done, t = term or trunc, t + 1
        for name, lv in env.estimate.levels.items():
            g = describe(lv.partial_m, lv.completion_m, lv.spread_m)
            stage = 2 if done else (1 if t == 2 else 0)  # 2 final, 1 after step 2, 0 other
            lv_rows.append([seed, POLICIES.index(policy), t, stage, lv.spread_mm,
                            env.scores[name]["cd_mm"], *level_features(g, lv.n_points, name)])
            if stage:
                err = env.patient.truth_tree[name].query(lv.completion_m)[0] * 1e3
                pick = rng.choice(len(err), min(POINTS_PER_LEVEL, len(err)), replace=False)
                x = point_features(g, lv.n_points)[pick]
                pt_rows += [[seed, stage, g["spread_mm"][i], err[i], *xi]
                            for i, xi in zip(pick, x, strict=True)]
    return {"levels": np.array(lv_rows, dtype=np.float64),
            "points": np.array(pt_rows, dtype=np.float64)}


def collect(seeds: list[int], workers: int) -> dict[str, np.ndarray]:
    """Records of every (patient, policy), over ``workers`` processes."""
    jobs = [(s, p) for s in seeds for p in POLICIES]
    with ProcessPoolExecutor(workers, mp_context=mp.get_context("forkserver")) as pool:
        parts = list(pool.map(scan_records, *zip(*jobs, strict=True)))
    return {k: np.concatenate([p[k] for p in parts if len(p[k])]) for k in ("levels", "points")}


# ---------------------------------------------------------------------- scores
#: Columns of the level records before the features.
L_SEED, L_POLICY, L_STEP, L_STAGE, L_SPREAD, L_ERR, L_X = range(7)
P_SEED, P_STAGE, P_SPREAD, P_ERR, P_X = range(5)


def auroc(score: np.ndarray, label: np.ndarray) -> float:
    """Area under the ROC curve of ``score`` for the positive ``label`` (ties halved)."""
    from scipy.stats import rankdata

    pos, neg = int(label.sum()), int((~label).sum())
    if pos == 0 or neg == 0:
        return float("nan")
    ranks = rankdata(score)
    return float((ranks[label].sum() - pos * (pos + 1) / 2) / (pos * neg))


def scores(model: ErrorModel, rec: dict[str, np.ndarray]) -> dict:
    """Per level (mid-scan, final, all steps) and per point, of the model and of the raw
    spread."""
    lv, pt = rec["levels"], rec["points"]
    pred = model.level_error_mm(lv[:, L_X:])
    out = {}
    for name, sel in (("mid", lv[:, L_STAGE] == 1), ("final", lv[:, L_STAGE] == 2),
                      ("all", np.ones(len(lv), bool))):
        act = lv[sel, L_ERR]
        out[name] = {"levels": int(sel.sum()),
                     "spearman": float(spearmanr(pred[sel], act).statistic),
                     "spearman_raw_spread": float(spearmanr(lv[sel, L_SPREAD], act).statistic),
                     "mean_pred_over_actual": float(np.mean(pred[sel] / act)),
                     "median_pred_mm": float(np.median(pred[sel])),
                     "median_actual_mm": float(np.median(act)),
                     "median_raw_spread_mm": float(np.median(lv[sel, L_SPREAD]))}
    wrong = pt[:, P_ERR] > WRONG_MM
    ppred = model.point_error_mm(pt[:, P_X:])
    out["points"] = {"points": len(pt), "wrong_fraction": float(wrong.mean()),
                     "auroc": auroc(ppred, wrong), "auroc_raw_spread": auroc(pt[:, P_SPREAD],
                                                                             wrong),
                     "mean_pred_over_mean_actual": float(ppred.mean() / pt[:, P_ERR].mean())}
    return out


def reliability(model: ErrorModel, rec: dict[str, np.ndarray], path: Path) -> list[dict]:
    """PNG: actual against predicted error, per level (dots, binned means) and per point
    (binned means); returns the level bins."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    lv, pt = rec["levels"], rec["points"]
    pred, act = model.level_error_mm(lv[:, L_X:]), lv[:, L_ERR]
    edges = np.quantile(pred, np.linspace(0, 1, 9))
    bins = []
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        sel = (pred >= lo) & (pred <= hi)
        bins.append({"pred_lo_mm": float(lo), "pred_hi_mm": float(hi), "n": int(sel.sum()),
                     "mean_pred_mm": float(pred[sel].mean()),
                     "mean_actual_mm": float(act[sel].mean())})
    fig, ax = plt.subplots(1, 2, figsize=(10, 4.2))
    for stage, colour, label in ((0, "0.7", "mid-scan"), (1, "C0", "after step 2"),
                                 (2, "C3", "final")):
        sel = lv[:, L_STAGE] == stage
        ax[0].scatter(pred[sel], act[sel], s=6, c=colour, label=label, alpha=0.6)
    ax[0].plot([b["mean_pred_mm"] for b in bins], [b["mean_actual_mm"] for b in bins], "k-o",
               label="binned mean")
    top = float(max(pred.max(), act.max()))
    for a in ax:
        a.plot([0.1, top], [0.1, top], "k--", lw=0.8)
        a.set(xscale="log", yscale="log", xlabel="predicted error (mm)",
              ylabel="actual error (mm)")
    ax[0].set_title("per level: RMS Chamfer")
    ax[0].legend(fontsize=7)
    ppred = model.point_error_mm(pt[:, P_X:])
    pe = np.quantile(ppred, np.linspace(0, 1, 11))
    mids = [(ppred[(ppred >= a) & (ppred <= b)].mean(), pt[(ppred >= a) & (ppred <= b),
             P_ERR].mean()) for a, b in zip(pe[:-1], pe[1:], strict=True)]
    ax[1].plot(*zip(*mids, strict=True), "k-o")
    ax[1].set_title("per point: distance to the true surface (deciles)")
    fig.tight_layout()
    save_figure(fig, path, dpi=100)
    return bins


def _table(train: dict, test: dict) -> str:
    lines = ["| Set | Stage | levels | Spearman (model) | Spearman (raw spread) | mean pred/actual "
             "| median pred (mm) | median actual (mm) |", "|---|---|---|---|---|---|---|---|"]
    for set_name, sc in (("train", train), ("test", test)):
        for stage in ("mid", "final", "all"):
            s = sc[stage]
            lines.append(f"| {set_name} | {stage} | {s['levels']} | {s['spearman']:.3f} | "
                         f"{s['spearman_raw_spread']:.3f} | {s['mean_pred_over_actual']:.3f} | "
                         f"{s['median_pred_mm']:.2f} | {s['median_actual_mm']:.2f} |")
    lines += ["", "| Set | points | off > 2 mm | AUROC (model) | AUROC (raw spread) |",
              "|---|---|---|---|---|"]
    for set_name, sc in (("train", train), ("test", test)):
        p = sc["points"]
        lines.append(f"| {set_name} | {p['points']} | {p['wrong_fraction']:.3f} | "
                     f"{p['auroc']:.3f} | {p['auroc_raw_spread']:.3f} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--train-patients", type=int, default=24)
    ap.add_argument("--test-patients", type=int, default=12)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", type=Path, default=Path("results/calibration"))
    ap.add_argument("--records", type=Path, default=None,
                    help="fit and score the records.npz of an earlier run instead of scanning")
    ap.add_argument("--ship", action="store_true",
                    help=f"write the fit to {ERROR_MODEL_FILE.name} and its scores to the "
                    f"manifest")
    args = ap.parse_args(argv)
    if args.train_patients < 1 or args.test_patients < 1 or args.workers < 1:
        ap.error("--train-patients, --test-patients and --workers must be >= 1")
    t0 = time.perf_counter()
    if args.records is not None:
        saved = np.load(args.records)
        train, test = ({k: saved[f"{part}_{k}"] for k in ("levels", "points")}
                       for part in ("train", "test"))
    else:
        train = collect([TRAIN_SEED0 + i for i in range(args.train_patients)], args.workers)
        test = collect([TEST_SEED0 + i for i in range(args.test_patients)], args.workers)
    model = ErrorModel.fit(train["levels"][:, L_X:], train["levels"][:, L_ERR],
                           train["points"][:, P_X:], train["points"][:, P_ERR])
    seeds = {part: sorted({int(s) for s in rec["levels"][:, L_SEED]})
             for part, rec in (("train", train), ("test", test))}
    report = {"command": "python -m agents.calibrate " + " ".join(
                  sys.argv[1:] if argv is None else argv),
              "train_seeds": [seeds["train"][0], seeds["train"][-1]],
              "test_seeds": [seeds["test"][0], seeds["test"][-1]],
              "train": scores(model, train), "test": scores(model, test),
              "model": {"level_weights": model.level_weights,
                        "point_weights": model.point_weights,
                        "level_scale": model.level_scale, "point_scale": model.point_scale}}
    args.out.mkdir(parents=True, exist_ok=True)
    report["reliability_bins_test"] = reliability(model, test, args.out / "reliability.png")
    report["wall_s"] = round(time.perf_counter() - t0, 1)
    write_npz_atomic(args.out / "records.npz", **{f"train_{k}": v for k, v in train.items()},
                     **{f"test_{k}": v for k, v in test.items()})
    write_json_atomic(args.out / "calibration.json", report)
    md = ["# Completion uncertainty: calibration", "", f"Command: `{report['command']}`", "",
          _table(report["train"], report["test"]), f"Wall time {report['wall_s']:.0f} s."]
    write_text_atomic(args.out / "calibration.md", "\n".join(md) + "\n")
    print("\n".join(md))
    if args.ship:
        model.save(ERROR_MODEL_FILE, command=report["command"], test=report["test"])
        update_manifest("uncertainty", {"file": ERROR_MODEL_FILE.name,
                                        "command": report["command"],
                                        "train_seeds": report["train_seeds"],
                                        "test_seeds": report["test_seeds"],
                                        "test": report["test"], "wall_s": report["wall_s"]})
    return report


if __name__ == "__main__":
    main()
