"""Per-level evaluation of the completion network against the two baselines.

``python -m completion.train.evaluate [--spines 20] [--out results/completion]`` completes the
ray-cast partials of held-out spines (test seeds 0-99, never used in training), scores
the network, the partial itself and the ICP-fitted mean-shape template with the paper's
metrics (and mm), and writes ``completion_eval.json``, a Markdown table and one PNG per
level (partial red, completion blue, truth green). ``--chain N`` scores the same on
partials made by the simulated imaging chain (:mod:`completion.train.chain`) of N held-out
spines. ``--refine N`` adds the paper's Table II: N further held-out patients, before /
after :func:`completion.refine.finetune_patient`.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from completion.baselines import MeanShapeTemplate, partial_as_prediction
from completion.dataset import (
    LEVELS,
    TEST_SEEDS,
    TRAIN_SEED0,
    PairDataset,
    make_pairs,
    spine_for_seed,
)
from completion.metrics import Normalization, all_metrics, split_metrics
from completion.model import ShapeCompleter
from completion.refine import finetune_patient
from completion.train.chain import chain_pairs
from envs.core.io import (
    read_manifest,
    save_figure,
    update_manifest,
    write_json_atomic,
    write_text_atomic,
)

METHODS = ("network", "partial", "template")
KEYS = ("cd", "emd", "f1", "cd_mm", "emd_mm", "f1_mm")


def template_from_training(n_spines: int = 20, source: str = "auto") -> MeanShapeTemplate:
    """Mean shapes per level from the complete clouds of the first training spines."""
    return PairDataset(range(TRAIN_SEED0, TRAIN_SEED0 + n_spines), source=source
                       ).mean_shapes(n_spines)


def evaluate_dataset(model: ShapeCompleter, ds: PairDataset, template: MeanShapeTemplate | None,
                     emd_points: int = 1024, keep_clouds: bool = False) -> list[dict]:
    """One row per (pair, method) with every metric, plus arch / body CD and F1."""
    rows = []
    for start in range(0, len(ds), 5):
        idx = list(range(start, min(start + 5, len(ds))))
        partials = [ds.world(i, "partial") for i in idx]
        levels = [LEVELS[int(ds.data["level"][i])] for i in idx]
        completed = model.complete_many(partials, levels)
        for j, i in enumerate(idx):
            truth = ds.world(i, "complete")
            norm = Normalization(ds.data["center_m"][i], float(ds.data["scale_per_m"][i]))
            preds = {"network": completed[j], "partial": partial_as_prediction(partials[j])}
            if template is not None:
                preds["template"] = template.fit_to(partials[j], levels[j])
            for method, pred in preds.items():
                row = {"seed": int(ds.seed[i]), "level": levels[j], "method": method,
                       **all_metrics(pred, truth, norm, emd_points)}
                arch = ds.data["arch"][i]
                if arch.any() and (~arch).any():
                    for region, m in split_metrics(pred, truth, norm, arch, 256).items():
                        row.update({f"{region}_{k}": m[k] for k in ("cd", "f1", "cd_mm")})
                if keep_clouds:
                    row["clouds"] = (partials[j], pred, truth)
                rows.append(row)
    return rows


def summarize(rows: list[dict]) -> dict[str, dict[str, dict[str, float]]]:
    """level (and "mean") -> method -> mean of each metric."""
    out: dict[str, dict[str, dict[str, float]]] = {}
    for lv in [*LEVELS, "mean"]:
        for method in METHODS:
            sel = [r for r in rows if r["method"] == method and (lv == "mean" or r["level"] == lv)]
            if not sel:
                continue
            keys = [k for k in sel[0] if k not in ("seed", "level", "method", "clouds")]
            out.setdefault(lv, {})[method] = {
                k: float(np.mean([r[k] for r in sel if k in r])) for k in keys} | {"n": len(sel)}
    return out


def markdown_table(summary: dict, methods=METHODS) -> str:
    """Per-level table: CD (x1e4), EMD, F1 in paper units, then RMS CD and F1 in mm."""
    head = "| Level | " + " | ".join(
        f"{k} {m}" for k in ("CD", "EMD", "F1", "CD mm", "F1@1mm") for m in methods) + " |"
    lines = [head, "|" + "---|" * (1 + 5 * len(methods))]
    for lv, per in summary.items():
        cells = []
        for k, fmt in (("cd", "{:.2f}"), ("emd", "{:.3f}"), ("f1", "{:.2f}"),
                       ("cd_mm", "{:.2f}"), ("f1_mm", "{:.2f}")):
            cells += [fmt.format(per[m][k]) if m in per else "-" for m in methods]
        lines.append(f"| {lv} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plot_completion(partial: np.ndarray, completion: np.ndarray, truth: np.ndarray,
                    path: Path | str, title: str = "") -> Path:
    """PNG of partial (red), completion (blue) and truth (green), two views, mm."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    c = truth.mean(0)
    fig = plt.figure(figsize=(10, 5))
    for k, (elev, azim) in enumerate(((20, -60), (0, 0))):  # oblique, sagittal
        ax = fig.add_subplot(1, 2, k + 1, projection="3d")
        for pts, col, lab in ((truth, "green", "truth"), (completion, "blue", "completion"),
                              (partial, "red", "partial")):
            q = (pts - c) * 1000
            ax.scatter(q[:, 0], q[:, 1], q[:, 2], s=0.5, c=col, label=lab, alpha=0.6)
        ax.view_init(elev=elev, azim=azim)
        ax.set_xlabel("x mm")
        ax.set_ylabel("y mm")
        ax.set_zlabel("z mm")
        ax.set_box_aspect((1, 1, 1))
    fig.axes[0].legend(loc="upper left", markerscale=10)
    fig.suptitle(title)
    path = Path(path)
    save_figure(fig, path, dpi=90)
    return path


def refinement_rows(model: ShapeCompleter, patient_seeds, epochs: int = 10, views: int = 8,
                    eval_views: int = 2, source: str = "auto",
                    score_on: str = "raycast") -> list[dict]:
    """Table II rows: each held-out patient scored before ("US") and after ("Ref.").

    Fine-tuning uses ray-cast pairs of the patient's CT; the scored partials come from
    other random ray-cast sweeps (``score_on="raycast"``) or from the simulated chain's
    Linear scan (``"chain"``).
    """
    if score_on not in ("raycast", "chain"):
        raise ValueError(f"score_on must be 'raycast' or 'chain', got {score_on!r}")
    rows = []
    for seed in patient_seeds:
        spine = spine_for_seed(int(seed), source)
        if score_on == "chain":
            test_pairs = chain_pairs(int(seed), n_in=model.config.n_in, source=source)
        else:
            test_pairs = make_pairs(spine.meshes, spine.landmarks,
                                    np.random.default_rng([int(seed), 99]), eval_views,
                                    model.config.n_in)
        test = PairDataset.from_arrays(test_pairs)
        test.seed[:] = int(seed)
        train_pairs = make_pairs(spine.meshes, spine.landmarks,
                                 np.random.default_rng([int(seed), 11]), views,
                                 model.config.n_in)
        refined = finetune_patient(model, None, epochs=epochs, pairs=train_pairs, seed=int(seed))
        for name, m in (("US", model), ("Ref.", refined)):
            for r in evaluate_dataset(m, test, None):
                if r["method"] == "network":
                    rows.append({**r, "method": name})
    return rows


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--weights", type=Path, default=None, help="checkpoint (default: shipped)")
    p.add_argument("--spines", type=int, default=20, help="held-out test spines (seeds 0..N-1)")
    p.add_argument("--template-spines", type=int, default=20)
    p.add_argument("--source", choices=("auto", "anatomy", "toy"), default="auto")
    p.add_argument("--chain", type=int, default=0,
                   help="held-out spines also scored on partials from the simulated chain")
    p.add_argument("--refine", type=int, default=0, help="held-out patients for Table II")
    p.add_argument("--refine-epochs", type=int, default=10)
    p.add_argument("--refine-on", choices=("raycast", "chain"), default="chain",
                   help="partials the refinement is scored on")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--out", type=Path, default=Path("results") / "completion")
    p.add_argument("--no-manifest", dest="manifest", action="store_false",
                   help="do not record the held-out means in weights/manifest.json")
    a = p.parse_args(argv)
    if not 1 <= a.spines <= len(TEST_SEEDS):
        raise ValueError(f"--spines must be in 1..{len(TEST_SEEDS)}, got {a.spines}")
    import torch

    torch.set_num_threads(a.threads)
    model = ShapeCompleter.pretrained(a.weights)
    ds = PairDataset(TEST_SEEDS[: a.spines], views=1, source=a.source, progress=True)
    template = template_from_training(a.template_spines, a.source)
    rows = evaluate_dataset(model, ds, template, keep_clouds=True)
    summary = summarize(rows)
    report = {"test_seeds": [0, a.spines - 1], "summary": summary}
    md = "## Ray-cast partials, held-out spines\n\n" + markdown_table(summary)
    for lv in LEVELS:
        row = next((r for r in rows if r["level"] == lv and r["method"] == "network"), None)
        if row is not None:
            plot_completion(*row["clouds"], a.out / f"completion_{lv}.png",
                            f"{lv} seed {row['seed']}: CD {row['cd']:.1f}, F1 {row['f1']:.2f}")
    if a.chain:
        chain = [chain_pairs(int(s), source=a.source) for s in TEST_SEEDS[: a.chain]]
        cds = PairDataset.from_arrays({k: np.concatenate([c[k] for c in chain])
                                       for k in chain[0]})
        cds.seed = np.concatenate([np.full(len(c["level"]), s) for s, c in
                                   zip(TEST_SEEDS, chain, strict=False)])
        chain_summary = summarize(evaluate_dataset(model, cds, template))
        report["chain"] = chain_summary
        md += ("\n\n## Partials from the simulated chain (oracle masks and levels), "
               "held-out spines\n\n" + markdown_table(chain_summary))
    if a.refine:
        ref = refinement_rows(model, TEST_SEEDS[a.spines: a.spines + a.refine], a.refine_epochs,
                              source=a.source, score_on=a.refine_on)
        report["refinement"] = _refine_summary(ref)
        md += (f"\n\n## Patient refinement, {a.refine} held-out patients, scored on "
               f"{a.refine_on} partials (Table II format)\n\n" + _refine_table(ref))
    if a.weights is None and a.manifest:
        _record_in_manifest(report)
    write_json_atomic(a.out / "completion_eval.json", report)
    write_text_atomic(a.out / "completion_eval.md", md + "\n")
    print(md)
    return report


def _record_in_manifest(report: dict) -> None:
    """Add the held-out means of the shipped network to its manifest entry."""
    entry = read_manifest().get("completion")
    if entry is None:
        return
    entry = {k: v for k, v in entry.items() if k != "created"}
    held = {"test_seeds": report["test_seeds"],
            "raycast": {m: {k: round(v, 4) for k, v in vals.items() if k in KEYS}
                        for m, vals in report["summary"]["mean"].items()}}
    if "chain" in report:
        held["chain"] = {m: {k: round(v, 4) for k, v in vals.items() if k in KEYS}
                         for m, vals in report["chain"]["mean"].items()}
    if "refinement" in report:
        held["refinement"] = report["refinement"].get("mean")
    update_manifest("completion", {**entry, "held_out": held})


def _refine_summary(rows: list[dict]) -> dict:
    out: dict = {}
    for lv in [*LEVELS, "mean"]:
        for m in ("Ref.", "US"):
            sel = [r for r in rows if r["method"] == m and (lv == "mean" or r["level"] == lv)]
            if sel:
                out.setdefault(lv, {})[m] = {k: float(np.mean([r[k] for r in sel])) for k in KEYS}
    return out


def _refine_table(rows: list[dict]) -> str:
    s = _refine_summary(rows)
    lines = ["| Vertebra | CD Ref. | CD US | EMD Ref. | EMD US | F1 Ref. | F1 US |",
             "|---|---|---|---|---|---|---|"]
    for lv, per in s.items():
        if "Ref." in per and "US" in per:
            lines.append(f"| {lv} | " + " | ".join(
                f"{per[m][k]:.{d}f}" for k, d in (("cd", 2), ("emd", 3), ("f1", 2))
                for m in ("Ref.", "US")) + " |")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(0 if main() else 1)
