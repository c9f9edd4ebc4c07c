"""PPO of several training seeds against the baselines of one evaluation run.

    python -m agents.seeds --policies weights/ppo_sweep.zip runs/s1/best.zip runs/s2/best.zip \\
        --baselines docs/agents --out results/seeds

``--baselines`` is the folder of an :mod:`agents.evaluate` run (its ``agents.csv`` and
``config.toml``). Each policy is run on that run's patients, population, perception and
reset seed; the baselines' rows are read back, not run again (their episodes are
deterministic: the same patient and seed give the same scan). Per policy: its mean CD,
the best baseline by mean CD, the relative change against it with a one-sided Wilcoxon
test, and the per-patient hindsight best of the baselines; over the policies: the
gain's mean +- SD. Outputs in ``--out`` (atomically): ``seeds.md``, ``seeds.json``,
``seeds.csv`` (the policies' rows, named ``ppo_<i>``) and ``curves.png``, the validation
curves of the runs whose folder (the policy's) still holds the ``eval.csv`` that
``train.py`` writes.
"""

from __future__ import annotations

import argparse
import csv
import sys
import time
from pathlib import Path

import numpy as np
import torch

from agents.evaluate import (
    EVAL_SEED0,
    LEARNED,
    NAMES,
    EvalConfig,
    evaluate,
    hindsight_best,
    load_policy,
    make_env,
    paired_test,
    policy_meta,
    stages_of,
    write_csv,
)
from agents.reserve import EndReserve
from agents.run_config import read_config
from envs.core.io import display_path, save_figure, write_json_atomic, write_text_atomic
from envs.world.patients import SyntheticPatients

#: Columns of ``agents.csv`` kept as text; every other column is read as a number.
_TEXT = {"patient", "policy", "end_reason"}


def read_rows(path: Path) -> list[dict]:
    """The rows of an ``agents.csv`` with their numbers as floats (empty cells NaN)."""
    if not path.exists():
        raise ValueError(f"no evaluation table at {path} (run python -m agents.evaluate)")
    with open(path, newline="") as f:
        return [{k: (v if k in _TEXT else (float(v) if v != "" else float("nan")))
                 for k, v in r.items()} for r in csv.DictReader(f)]


def compare(policy_rows: dict[str, list[dict]], base_rows: list[dict]) -> dict:
    """Each policy's rows against the baselines' (all of ``base_rows``' policies other
    than the learned ones, :data:`agents.evaluate.LEARNED`): per policy the paired test
    against the best baseline by mean CD and against each baseline, then the mean and SD
    of the relative change over policies."""
    baselines = sorted({r["policy"] for r in base_rows} - set(LEARNED))
    if not baselines:
        raise ValueError("the baseline table holds no baseline policy")
    means = {b: float(np.nanmean([r["cd"] for r in base_rows if r["policy"] == b]))
             for b in baselines}
    best = min(means, key=means.get)
    out: dict = {"baselines": baselines, "best_baseline": best, "policies": {}}
    for name, rows in policy_rows.items():
        patients = {r["patient"] for r in rows}
        base = [r for r in base_rows if r["patient"] in patients
                and r["policy"] not in LEARNED]
        mine = [{**r, "policy": "ppo"} for r in rows]
        both = base + mine
        out["policies"][name] = {
            "vs_best": paired_test(both, "ppo", best),
            "vs": {b: paired_test(both, "ppo", b)["relative_change"] for b in baselines},
            "hindsight_best": hindsight_best(base, baselines)}
    gains = [p["vs_best"]["relative_change"] for p in out["policies"].values()]
    out["gain_mean"] = float(np.mean(gains))
    out["gain_sd"] = float(np.std(gains, ddof=1)) if len(gains) > 1 else float("nan")
    return out


def read_curve(policy: Path) -> dict[str, np.ndarray] | None:
    """The validation curve (``eval.csv`` columns as arrays) of the training run whose
    folder holds ``policy``; None when the run folder has none."""
    path = Path(policy).parent / "eval.csv"
    if not path.exists():
        return None
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    return {k: np.array([float(r[k]) for r in rows]) for k in rows[0]} if rows else None


def curves_figure(curves: dict[str, dict[str, np.ndarray]], path: Path) -> None:
    """Validation CD and quality against training steps, one line per run."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.2))
    for name, c in curves.items():
        axes[0].plot(c["timesteps"], c["cd"], marker="o", label=name)
        axes[1].plot(c["timesteps"], c["quality"], marker="o", label=name)
    axes[0].set_yscale("log")
    for ax, label in zip(axes, ("validation mean CD (log)", "validation quality"), strict=True):
        ax.set_xlabel("PPO env steps")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[1].legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, path, dpi=110)


def markdown(report: dict, command: str) -> str:
    best = NAMES.get(report["best_baseline"], report["best_baseline"])
    lines = ["# PPO over training seeds against the baselines", "", f"Command: `{command}`", "",
             f"Baselines from `{report['baselines_run']}` ({report['population']} population, "
             f"{report['perception']} perception); best by mean CD: {best}.", "",
             f"| policy | file | mean CD | {best} | vs it | one-sided p | "
             + " | ".join(f"vs {NAMES.get(b, b)}" for b in report["baselines"]) + " |",
             "|---|---|---|---|---|---|" + "---|" * len(report["baselines"])]
    for name, p in report["policies"].items():
        t = p["vs_best"]
        lines.append(f"| {name} | `{report['files'][name]}` | {t['mean_a']:.2f} | "
                     f"{t['mean_b']:.2f} | {100 * t['relative_change']:+.1f} % | "
                     f"{t['p_value']:.3g} | "
                     + " | ".join(f"{100 * p['vs'][b]:+.1f} %" for b in report["baselines"])
                     + " |")
    h = next(iter(report["policies"].values()))["hindsight_best"]
    lines += ["", f"Gain against {best} over the {len(report['policies'])} policies: "
              f"{100 * report['gain_mean']:+.1f} +- {100 * report['gain_sd']:.1f} % "
              "(mean +- SD; negative is better).", ""]
    if h.get("n"):
        lines += [f"Hindsight best of the baselines per patient: mean CD {h['mean_cd']:.2f} "
                  f"({100 * h['relative']:+.1f} % against {best}).", ""]
    lines.append(f"Wall time {report['wall_s']:.0f} s.")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--policies", type=Path, nargs="+", required=True,
                    help="PPO checkpoints (.zip), one per training seed")
    ap.add_argument("--baselines", type=Path, required=True,
                    help="folder of an agents.evaluate run (agents.csv, config.toml)")
    ap.add_argument("--patients", type=int, default=None,
                    help="only the first N of the run's patients (a quick check)")
    ap.add_argument("--reserve", action="store_true",
                    help="run each policy under agents.reserve.EndReserve (never spending "
                         "the path it needs to reach the end point)")
    ap.add_argument("--out", type=Path, default=Path("results/seeds"))
    args = ap.parse_args(argv)
    if args.patients is not None and args.patients < 1:
        ap.error(f"--patients must be >= 1, got {args.patients}")
    for p in args.policies:
        if not p.exists():
            ap.error(f"no policy checkpoint at {p}")
    try:
        base_rows = read_rows(args.baselines / "agents.csv")
        cfg = read_config_of(args.baselines)
    except ValueError as exc:
        ap.error(str(exc))
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    def by_seed(key: str) -> int:  # "seed-300012" / "varied-300012" -> 300012
        return int(key.rsplit("-", 1)[1])

    keys = sorted({r["patient"] for r in base_rows}, key=by_seed)
    seed0 = int(cfg.get("patient_seed0", EVAL_SEED0))
    source = SyntheticPatients([seed0 + i for i in range(cfg.get("patients", 50))],
                               population=cfg.get("population", "typical"))
    if sorted(source.keys(), key=by_seed) != keys:
        ap.error(f"the patients of {args.baselines} are not the evaluation patients "
                 f"{seed0}.. of its config")
    keys = keys[:args.patients]
    perception = cfg.get("perception", "learned")
    policy_rows, files, stages = {}, {}, None
    for i, path in enumerate(args.policies):
        meta = policy_meta(path)
        env = make_env(source, perception, meta.get("env_kwargs", {}), **(stages or {}))
        stages = stages_of(env)
        name = f"ppo_{i}"
        policy = load_policy(path)[0]
        if args.reserve:
            policy = EndReserve(policy, env)
        rows = evaluate(env, {name: policy}, keys, int(cfg.get("seed", 0)),
                        meta.get("start_protocol", "linear"))
        policy_rows[name], files[name] = rows, display_path(path)
        env.close()
    report = compare(policy_rows, base_rows)
    report.update(files=files, baselines_run=str(args.baselines),
                  population=cfg.get("population", "typical"), perception=perception,
                  wall_s=round(time.perf_counter() - t0, 1))
    command = " ".join(["python -m agents.seeds",
                        *(display_path(a) if Path(a).exists() else a
                          for a in (sys.argv[1:] if argv is None else argv))])
    report["command"] = command
    args.out.mkdir(parents=True, exist_ok=True)
    write_csv([r for rows in policy_rows.values() for r in rows], args.out / "seeds.csv")
    curves = {n: c for n, p in zip(policy_rows, args.policies, strict=True)
              if (c := read_curve(p)) is not None}
    if curves:
        curves_figure(curves, args.out / "curves.png")
        report["curves"] = sorted(curves)
    write_json_atomic(args.out / "seeds.json", report)
    text = markdown(report, command)
    write_text_atomic(args.out / "seeds.md", text)
    print(text)
    return report


def read_config_of(folder: Path) -> dict:
    """The settings of the :mod:`agents.evaluate` run in ``folder`` (its config.toml)."""
    path = folder / "config.toml"
    if not path.exists():
        raise ValueError(f"no config.toml in {folder} (the folder of an agents.evaluate run)")
    return read_config(EvalConfig, path)


if __name__ == "__main__":
    main()
