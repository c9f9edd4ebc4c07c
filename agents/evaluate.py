"""Evaluate the scripted protocols and the PPO policy on the same held-out patients and
write the paper's tables.

    python -m agents.evaluate                        # 50 held-out patients + the gel phantom
    python -m agents.evaluate --patients 4 --policy runs/ppo/best.zip --out results/quick
    python -m agents.evaluate --config results/quick/config.toml   # the same again

Every policy runs on the same patients with the same reset seed, through the learned
perception chain (U-Net, PointNet, completion network) unless ``--perception oracle``.
Outputs in ``--out`` (written atomically):

- ``agents.md`` / ``agents.csv`` / ``agents.png``: per level and on average CD, EMD, F1
  (paper units), path length, scan time and frames, mean +- SD over patients, with a
  paired Wilcoxon test of PPO against the best protocol (by mean CD), and a bar chart.
- ``table_i.md``: the paper's Table I layout, the three protocols on the gel phantom.
- ``table_ii.md``: the paper's Table II layout, the population network (US) against
  the network refined on each patient's CT (Ref., :func:`completion.refine.finetune_patient`),
  on ``--refine-patients`` held-out patients scanned with the Linear protocol.

Patients: synthetic seeds from :data:`EVAL_SEED0` upwards, which no network of the
project was trained or selected on (U-Net and PointNet held-out sets start at 100000,
completion uses 0-1199, PPO trains on :data:`TRAIN_SEEDS`).
"""

from __future__ import annotations

import csv
import io
import json
import sys
import time
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import torch
from scipy.stats import wilcoxon
from stable_baselines3 import PPO

from agents.planner import GreedyPlanner
from agents.ray_cluster import connect
from agents.ray_eval import evaluate_on_ray
from agents.reserve import EndReserve
from agents.rollout import METRICS, finite_stats, named_episode, run_episode
from agents.run_config import opt, parse, write_config
from agents.scripted import PROTOCOLS, FanFirst
from agents.segments import MenuPolicy, env_scale_of
from completion.refine import finetune_patient
from envs.core.io import (
    WEIGHTS_DIR,
    display_path,
    save_figure,
    write_json_atomic,
    write_text_atomic,
)
from envs.core.labels import LUMBAR
from envs.sweep.env import LumbarSweepEnv
from envs.world.patients import GelPhantom, SyntheticPatients
from envs.world.population import (
    POPULATIONS,
    get_population,
    habitus_skin_to_lamina_m,
    scoliosis_draw,
)

#: First seed of the held-out evaluation patients.
EVAL_SEED0 = 300_000
#: First seed of the validation patients on which training keeps its best policy (no
#: network is trained on them, and they are not the evaluation patients).
VAL_SEED0 = 250_000
#: Seeds of the PPO training patients.
TRAIN_SEEDS = tuple(range(2000, 2016))
#: The shipped policy.
POLICY_FILE = WEIGHTS_DIR / "ppo_sweep.zip"
#: Column names of the tables (``us`` / ``ref``: Table II's population and refined network).
NAMES = {"linear": "Linear", "u_shape": "U-shape", "zigzag": "Zig-Zag", "ppo": "PPO",
         "ppo_reserve": "PPO+reserve", "linear_fan": "Linear+fan", "planner": "Planner",
         "us": "US", "ref": "Ref."}
#: The learned policies of the tables: PPO, and PPO under :class:`agents.reserve.EndReserve`.
LEARNED = ("ppo", "ppo_reserve")


def _display_path(path: Path) -> str:
    """``path`` as the reports show it (:func:`envs.core.io.display_path`, relative to
    the repository when inside it)."""
    return display_path(path, POLICY_FILE.parents[1])


def policy_meta(path: Path | str) -> dict[str, Any]:
    """The sidecar JSON of the PPO checkpoint at ``path`` ({} without one).

    Raises:
        FileNotFoundError: naming the file and the command that makes it.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no PPO checkpoint at {path}; train one with `python train.py` "
                                f"(it writes runs/ppo/best.zip; `--ship` copies it to "
                                f"{POLICY_FILE})")
    meta_path = path.with_suffix(".json")
    return json.loads(meta_path.read_text()) if meta_path.is_file() else {}


def load_policy(path: Path | str):
    """``(policy, meta)``: the stable-baselines3 PPO at ``path`` and its sidecar JSON
    (``<path>.json``: env settings, start protocol and action set of its training). A
    policy trained on the segment menu (``meta["actions"] == "menu"``) comes wrapped in
    :class:`agents.segments.MenuPolicy`, so that it drives the env's own actions.

    Raises:
        FileNotFoundError: naming the file and the command that makes it.
    """
    meta = policy_meta(path)
    model = PPO.load(path, device="cpu")
    if meta.get("actions") == "menu":
        return MenuPolicy(model, *env_scale_of(meta.get("env_kwargs", {}))), meta
    return model, meta


def check_protocols(names) -> tuple[str, ...]:
    """The protocol names, or a ValueError naming the unknown one."""
    out = tuple(n.strip() for n in names if n.strip())
    for n in out:
        if n not in PROTOCOLS:
            raise ValueError(f"unknown protocol {n!r}; choose from {PROTOCOLS}")
    return out


def evaluate(env, policies: dict[str, Any], patients: list[str], seed: int = 0,
             start_protocol: str = "linear", progress: bool = True) -> list[dict]:
    """One row per (patient, policy) (see :func:`agents.rollout.run_episode`); each
    policy runs on each patient with the same reset seed."""
    rows = []
    for i, key in enumerate(patients):
        for name, pol in policies.items():
            row = named_episode(env, pol, name, patient=key, seed=seed,
                                start_protocol=start_protocol)
            rows.append(row)
            if progress:
                print(f"[{i + 1}/{len(patients)}] {key} {NAMES.get(name, name):8s} "
                      f"CD {row['cd']:8.2f}  F1 {row['f1']:.3f}  path {row['path_m']:.3f} m  "
                      f"({row['wall_s']:.1f} s)", flush=True)
    return rows


def _stat(rows: list[dict], policy: str, key: str) -> tuple[float, float, int]:
    """:func:`agents.rollout.finite_stats` of ``key`` over ``policy``'s rows (a scan that
    saw no level has no CD; it is counted as unseen)."""
    return finite_stats([r[key] for r in rows if r["policy"] == policy])


def best_protocol(rows: list[dict], protocols) -> str:
    """The protocol of lowest mean CD (over patients of the five-level mean)."""
    return min(protocols, key=lambda p: _stat(rows, p, "cd")[0])


def paired_test(rows: list[dict], a: str, b: str, key: str = "cd") -> dict[str, float]:
    """Wilcoxon signed-rank test (one-sided: ``a`` lower than ``b``) of ``key`` over the
    patients both policies ran on; also the mean relative change of ``a`` vs ``b``."""
    va = {r["patient"]: r[key] for r in rows if r["policy"] == a}
    vb = {r["patient"]: r[key] for r in rows if r["policy"] == b}
    common = sorted(set(va) & set(vb))
    x = np.array([va[k] for k in common])
    y = np.array([vb[k] for k in common])
    out = {"n": len(common), "mean_a": float(x.mean()), "mean_b": float(y.mean()),
           "relative_change": float(x.mean() / y.mean() - 1.0)}
    out["p_value"] = (float(wilcoxon(x, y, alternative="less").pvalue)
                      if len(common) >= 2 and np.any(x != y) else float("nan"))
    return out


def _fmt(mean: float, sd: float | None = None, digits: int = 2) -> str:
    if not np.isfinite(mean):
        return "-"
    return f"{mean:.{digits}f}" if sd is None else f"{mean:.{digits}f} ± {sd:.{digits}f}"


def metric_table(rows: list[dict], policies, title: str) -> str:
    """Markdown: one row per level and the average, CD | EMD | F1 blocks with one column
    per policy (the paper's Table I layout), mean over patients (± SD on the average);
    the best value of each block in bold."""
    names = [NAMES.get(p, p) for p in policies]
    head = "| Vertebra | " + " | ".join(f"{m.upper()} {n}" for m in METRICS for n in names) + " |"
    lines = [f"### {title}", "", head, "|---" * (1 + len(METRICS) * len(policies)) + "|"]
    for lv in (*LUMBAR, None):
        cells = []
        for m in METRICS:
            key = m if lv is None else f"{m}_{lv}"
            stats = [_stat(rows, p, key) for p in policies]
            means = [s[0] for s in stats]
            finite = [v for v in means if np.isfinite(v)]
            best = (max if m == "f1" else min)(finite) if finite else None
            for mean, sd, _ in stats:
                digits = 2 if m == "cd" else 3
                txt = _fmt(mean, sd if lv is None else None, digits)
                cells.append(f"**{txt}**" if best is not None and mean == best
                             and len(policies) > 1 else txt)
        lines.append(f"| {lv or '**Average**'} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def scan_table(rows: list[dict], policies) -> str:
    """Markdown: path length, scan time, frames, unseen levels, mean ± SD per policy."""
    lines = ["| Policy | path (m) | scan time (s) | frames | levels unseen | steps |",
             "|---|---|---|---|---|---|"]
    for p in policies:
        cells = [_fmt(*_stat(rows, p, k)[:2], digits=d) for k, d in
                 (("path_m", 3), ("scan_time_s", 1), ("frames", 0), ("levels_unseen", 2),
                  ("steps", 1))]
        lines.append(f"| {NAMES.get(p, p)} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def bar_chart(rows: list[dict], policies, path: Path) -> None:
    """PNG: mean CD per level (and average) per policy, with SD error bars."""
    import matplotlib  # optional: matplotlib, only for this figure

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = [*LUMBAR, "Average"]
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    width = 0.8 / max(len(policies), 1)
    for ax, m in zip(axes, METRICS, strict=True):
        for j, p in enumerate(policies):
            stats = [_stat(rows, p, m if g == "Average" else f"{m}_{g}") for g in groups]
            ax.bar(np.arange(len(groups)) + (j - (len(policies) - 1) / 2) * width,
                   [s[0] for s in stats], width, yerr=[s[1] for s in stats], capsize=2,
                   label=NAMES.get(p, p))
        ax.set_xticks(np.arange(len(groups)), groups)
        ax.set_title(f"{m.upper()} ({'higher' if m == 'f1' else 'lower'} is better)")
        if m == "cd":
            ax.set_yscale("log")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, path, dpi=90)


def write_csv(rows: list[dict], path: Path) -> None:
    keys = list(dict.fromkeys(k for r in rows for k in r))
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=keys)
    w.writeheader()
    w.writerows(rows)
    write_text_atomic(path, buf.getvalue())


def make_env(patients, perception: str, env_kwargs: dict | None = None, **stages):
    """The evaluation env (a plain ``LumbarSweepEnv``); ``stages`` are networks to share
    (``segmenter``, ``level_classifier``, ``completer``), loaded when not given."""
    return LumbarSweepEnv(patients=patients, perception=perception, **(env_kwargs or {}),
                          **stages)


def build_eval(source, perception: str, env_kwargs: dict, protocols: tuple[str, ...],
               policy_path: str | None, fan_reference: bool, stages: dict | None = None,
               planner: bool = False, reserve: bool = False
               ) -> tuple[LumbarSweepEnv, dict[str, Any]]:
    """The evaluation env over ``source`` and its policies by name: the ``protocols``,
    ``"ppo"`` (the checkpoint at ``policy_path``, if any), ``"ppo_reserve"`` (the same
    under :class:`agents.reserve.EndReserve`, with ``reserve``), ``"linear_fan"``
    (:class:`agents.scripted.FanFirst`, with ``fan_reference``) and ``"planner"``
    (:class:`agents.planner.GreedyPlanner`, with ``planner``). A Ray worker calls it
    once per evaluation (:mod:`agents.ray_eval`)."""
    env = make_env(source, perception, env_kwargs, **(stages or {}))
    makers = {"ppo": lambda: load_policy(policy_path)[0],
              "ppo_reserve": lambda: EndReserve(load_policy(policy_path)[0], env),
              "linear_fan": lambda: FanFirst(env), "planner": lambda: GreedyPlanner(env)}
    return env, {n: makers[n]() if n in makers else n
                 for n in policy_names(protocols, policy_path, fan_reference, planner, reserve)}


def policy_names(protocols: tuple[str, ...], policy_path: str | None,
                 fan_reference: bool, planner: bool = False, reserve: bool = False
                 ) -> list[str]:
    """The names of :func:`build_eval`'s policies, in table order."""
    learned = ["ppo", *(["ppo_reserve"] if reserve else [])] if policy_path is not None else []
    return [*protocols, *learned, *(["linear_fan"] if fan_reference else []),
            *(["planner"] if planner else [])]


def run_rows(args, source, protocols: tuple[str, ...], env_kwargs: dict, start: str,
             policy_path: str | None, fan_reference: bool, stages: dict | None = None
             ) -> tuple[LumbarSweepEnv | None, list[str], list[dict]]:
    """``(local env or None, policy names, rows)`` of every (patient, policy) of
    ``source``: in this process, or as Ray tasks with ``args.ray``."""
    build = partial(build_eval, source, args.perception, env_kwargs, protocols, policy_path,
                    fan_reference, planner=args.planner, reserve=args.reserve)
    if args.ray:
        names = policy_names(protocols, policy_path, fan_reference, args.planner, args.reserve)
        return None, names, evaluate_on_ray(build, source.keys(), names, args.seed, start)
    env, policies = build(stages=stages)
    return env, list(policies), evaluate(env, policies, source.keys(), args.seed, start)


def stages_of(env) -> dict[str, Any]:
    """The networks of ``env``, for :func:`make_env` to reuse instead of loading again."""
    return {"segmenter": env.segmenter, "level_classifier": env.level_classifier,
            "completer": env.completer}


def table_ii(n_patients: int, perception: str, seed: int, env_kwargs: dict | None,
             epochs: int = 10, views: int = 8, stages: dict | None = None
             ) -> tuple[str, list[dict]]:
    """Population network (US) vs patient-refined network (Ref.) on ``n_patients``
    held-out patients, each scanned with the Linear protocol, same seed; ``stages``:
    the networks to use (see :func:`make_env`)."""
    source = SyntheticPatients([EVAL_SEED0 + i for i in range(n_patients)])
    base = make_env(source, perception, env_kwargs, **(stages or {}))
    population = base.completer
    rows = []
    for key in source.keys():
        row = run_episode(base, "linear", patient=key, seed=seed)
        rows.append({**row, "policy": "us"})
        t0 = time.perf_counter()
        refined = finetune_patient(population, source.get(key).phantom, epochs=epochs,
                                   views=views, seed=seed)
        ref_env = make_env(source, perception, env_kwargs,
                           **{**stages_of(base), "completer": refined})
        row = run_episode(ref_env, "linear", patient=key, seed=seed)
        rows.append({**row, "policy": "ref", "refine_s": time.perf_counter() - t0})
        print(f"table II {key}: CD US {rows[-2]['cd']:.2f} -> Ref. {rows[-1]['cd']:.2f}",
              flush=True)
    text = metric_table(rows, ("ref", "us"),
                        f"Table II: population (US) vs patient-refined (Ref.) network, "
                        f"{n_patients} held-out patients, Linear scan")
    return text, rows


@dataclass
class EvalConfig:
    """The settings of an evaluation; each field is a ``--kebab-case`` flag and a key of
    the output folder's ``config.toml``."""

    policy: Path = opt(POLICY_FILE, "PPO checkpoint (.zip); 'none' evaluates the protocols only")
    protocols: str = opt(",".join(PROTOCOLS), "comma-separated scripted protocols")
    patients: int = opt(50, "held-out synthetic patients")
    patient_seed0: int = opt(EVAL_SEED0, "seed of the first patient (the default set is held "
                                         "out from every training; other seeds make a "
                                         "validation set)")
    population: str = opt("typical", "patient population of the held-out patients "
                                     "(envs.world.population: 'typical' or 'varied')",
                          choices=tuple(POPULATIONS))
    perception: str = opt("learned", "'learned' (U-Net, PointNet, completion) or 'oracle'",
                          choices=("learned", "oracle"))
    phantom: bool = opt(True, "also scan the gel phantom (Table I)")
    refine_patients: int = opt(3, "held-out patients of Table II (0: skip)")
    fan_reference: bool = opt(True, "also run Linear with a cranial fan first "
                                    "(agents.scripted.FanFirst), a reference beside the "
                                    "paper's protocols")
    planner: bool = opt(True, "also run the greedy next-best-segment planner "
                              "(agents.planner.GreedyPlanner), a non-learned adaptive "
                              "reference")
    reserve: bool = opt(True, "also run the PPO policy shielded so that it never spends the "
                              "path it needs to reach the end point "
                              "(agents.reserve.EndReserve)")
    seed: int = opt(0, "reset seed of every episode")
    ray: str | None = opt(None, "run every (patient, policy) episode as a Ray task on the "
                                "cluster at this address ('auto', 'local' or HOST:PORT; "
                                "agents.ray_cluster); Table II stays in this process")
    out: Path = opt(Path("results/agents"), "output folder")


#: Drawn skin-to-lamina depth (m) from which a patient counts as deep.
DEEP_M = 0.055


def patient_groups(rows: list[dict], population: str) -> dict[str, list[str]]:
    """The patients of ``rows`` by subgroup: ``scoliotic`` (a lumbar curve),
    ``deep`` (drawn skin-to-lamina >= :data:`DEEP_M`), ``start_off`` (the operator
    palpated the start an interspace off, in every policy's episode: the reset seed
    is shared) and ``typical`` (none of these). A patient may be in several."""
    pop = get_population(population)
    out: dict[str, list[str]] = {g: [] for g in ("typical", "scoliotic", "deep", "start_off")}
    offsets: dict[str, set] = {}
    for r in rows:
        offsets.setdefault(r["patient"], set()).add(int(r.get("start_offset", 0)))
    for key, offs in offsets.items():
        seed = SyntheticPatients.seed_of(key)
        tags = []
        if scoliosis_draw(pop, seed) is not None:
            tags.append("scoliotic")
        depth = habitus_skin_to_lamina_m(pop, seed)
        if depth is not None and depth >= DEEP_M:
            tags.append("deep")
        if offs != {0}:
            tags.append("start_off")
        for t in tags or ["typical"]:
            out[t].append(key)
    return out


def subgroup_table(rows: list[dict], policies, groups: dict[str, list[str]]) -> list[str]:
    """Markdown: mean CD per subgroup and policy (empty when all are typical)."""
    if all(not v for g, v in groups.items() if g != "typical"):
        return []
    head = ["| subgroup | n | " + " | ".join(NAMES.get(p, p) for p in policies) + " |",
            "|---|---|" + "---|" * len(policies)]
    lines = ["### Mean CD by subgroup", ""] + head
    for g, keys in groups.items():
        if not keys:
            continue
        cells = []
        for p in policies:
            v = [r["cd"] for r in rows if r["policy"] == p and r["patient"] in keys]
            cells.append(_fmt(*finite_stats(v)[:2]))
        lines.append(f"| {g} | {len(keys)} | " + " | ".join(cells) + " |")
    return [*lines, ""]


def per_level_check(rows: list[dict], baselines: list[str], report: dict,
                    policy: str = "ppo") -> list[str]:
    """Markdown: per level, ``policy``'s mean CD against the best baseline's for that
    level (``report["per_level"]``, or ``report["per_level_<policy>"]`` for another
    policy than PPO; a level where it is over 10 % worse is flagged)."""
    label = NAMES.get(policy, policy)
    lines = [f"### {label} per level against the best baseline of each level", "",
             f"| level | {label} | best baseline | its CD | {label} vs it |",
             "|---|---|---|---|---|"]
    out = {}
    for lv in LUMBAR:
        k = f"cd_{lv}"
        ppo = _stat(rows, policy, k)[0]
        best = min(baselines, key=lambda p: _stat(rows, p, k)[0])
        ref = _stat(rows, best, k)[0]
        rel = ppo / ref - 1.0
        out[lv] = {"ppo": ppo, "best": best, "best_cd": ref, "relative": rel}
        flag = " **(> 10 % worse)**" if rel > 0.10 else ""
        lines.append(f"| {lv} | {ppo:.2f} | {NAMES.get(best, best)} | {ref:.2f} | "
                     f"{100 * rel:+.1f} %{flag} |")
    report["per_level" if policy == "ppo" else f"per_level_{policy}"] = out
    return [*lines, ""]


def hindsight_best(rows: list[dict], baselines: list[str]) -> dict[str, float]:
    """The best baseline of each patient chosen after the fact (the lowest CD among
    ``baselines`` per patient): an upper bound on what choosing among them per patient
    could gain. Mean CD over the patients every baseline ran on, and against the best
    single baseline by mean."""
    by: dict[str, dict[str, float]] = {}
    for r in rows:
        if r["policy"] in baselines and np.isfinite(r["cd"]):
            by.setdefault(r["patient"], {})[r["policy"]] = r["cd"]
    full = [v for v in by.values() if len(v) == len(baselines)]
    if not full:
        return {"n": 0}
    means = {b: float(np.mean([v[b] for v in full])) for b in baselines}
    best = min(means, key=means.get)
    oracle = float(np.mean([min(v.values()) for v in full]))
    return {"n": len(full), "mean_cd": oracle, "best_single": best,
            "best_single_cd": means[best], "relative": oracle / means[best] - 1.0}


def _ppo_sections(rows: list[dict], policies, best: str | None, report: dict) -> list[str]:
    """Markdown on each learned policy (:data:`LEARNED`) against the best protocol, per
    level, and against Linear with a fan first and the planner; the tests go into
    ``report`` (keys ``ppo_vs_<baseline>_<key>`` for PPO, ``ppo_reserve_vs_...`` for
    the shielded one)."""
    md = []
    learned = [p for p in LEARNED if p in policies]
    baselines = [p for p in policies if p not in LEARNED]
    for pol in learned:
        label = NAMES[pol]
        if best is not None:
            for key in ("cd", "path_m"):
                report[f"{pol}_vs_{best}_{key}"] = paired_test(rows, pol, best, key)
            t = report[f"{pol}_vs_{best}_cd"]
            md += [f"### {label} against the best protocol", "",
                   f"Best protocol by mean CD: {NAMES[best]}. {label} mean CD "
                   f"{t['mean_a']:.2f} vs {t['mean_b']:.2f} "
                   f"({100 * t['relative_change']:+.1f} %), Wilcoxon one-sided p = "
                   f"{t['p_value']:.3g} over {t['n']} patients; path "
                   f"{report[f'{pol}_vs_{best}_path_m']['mean_a']:.3f} vs "
                   f"{report[f'{pol}_vs_{best}_path_m']['mean_b']:.3f} m.", ""]
        if baselines:
            md += per_level_check(rows, baselines, report, pol)
    if learned and baselines:
        h = report["hindsight_best"] = hindsight_best(rows, baselines)
        if h["n"]:
            md += ["### Headroom: the best baseline of each patient, chosen after the fact", "",
                   f"Mean CD {h['mean_cd']:.2f} over {h['n']} patients against "
                   f"{h['best_single_cd']:.2f} for the best single baseline "
                   f"({NAMES.get(h['best_single'], h['best_single'])}): "
                   f"{100 * h['relative']:+.1f} %. Choosing among the baselines per patient "
                   f"cannot gain more than that.", ""]
    shielded = [r for r in rows if r["policy"] == "ppo_reserve" and "overrides" in r]
    if shielded:
        replaced, steps = (sum(r[k] for r in shielded) for k in ("overrides", "steps"))
        share = report["ppo_reserve_overridden_share"] = replaced / max(1, steps)
        md += [f"The reserve replaced {100 * share:.0f} % of the actions of "
               f"{NAMES['ppo_reserve']} ({replaced} of {steps} steps): where it does, the "
               "policy does not choose the move.", ""]
    for pol in learned:
        for ref, title in (("linear_fan", "Linear with a fan first (scripted reference)"),
                           ("planner", "the greedy planner (non-learned adaptive reference)")):
            if ref in policies:
                t = report[f"{pol}_vs_{ref}_cd"] = paired_test(rows, pol, ref)
                md += [f"### {NAMES[pol]} against {title}", "",
                       f"{NAMES[pol]} mean CD {t['mean_a']:.2f} vs {t['mean_b']:.2f} "
                       f"({100 * t['relative_change']:+.1f} %), Wilcoxon one-sided p = "
                       f"{t['p_value']:.3g} over {t['n']} patients.", ""]
    return md


def _extra_tables(args, protocols, env, env_kwargs: dict, report: dict) -> None:
    """Table I (the protocols on the gel phantom) and Table II (population against
    refined network), as ``args`` asks; their paths go into ``report``."""
    if args.phantom and protocols:
        stages = stages_of(env) if env is not None else None
        _, _, ph_rows = run_rows(args, GelPhantom(), protocols, env_kwargs, "linear", None,
                                 False, stages)
        write_text_atomic(args.out / "table_i.md", metric_table(
            ph_rows, protocols, "Table I: the three protocols on the gel phantom") + "\n"
            + scan_table(ph_rows, protocols))
        write_csv(ph_rows, args.out / "table_i.csv")
        report["table_i"] = str(args.out / "table_i.md")
    if args.refine_patients:
        text, t2_rows = table_ii(args.refine_patients, args.perception, args.seed, env_kwargs,
                                 stages=stages_of(env) if env is not None else None)
        write_text_atomic(args.out / "table_ii.md", text)
        write_csv(t2_rows, args.out / "table_ii.csv")
        report["table_ii"] = str(args.out / "table_ii.md")


def main(argv: list[str] | None = None) -> dict:
    args, parser = parse(EvalConfig, argv, __doc__.split("\n\n")[0])
    if args.perception not in ("learned", "oracle"):
        parser.error(f"--perception must be 'learned' or 'oracle', got {args.perception!r}")
    try:
        protocols = check_protocols(args.protocols.split(","))
    except ValueError as exc:
        parser.error(str(exc))
    if args.patients < 1 or args.refine_patients < 0 or args.patient_seed0 < 0:
        parser.error(f"--patients must be >= 1, --refine-patients and --patient-seed0 >= 0, "
                     f"got {args.patients}, {args.refine_patients} and {args.patient_seed0}")
    torch.set_num_threads(1)
    t_start = time.perf_counter()
    meta: dict[str, Any] = {}
    policy_path = None if str(args.policy).lower() == "none" else str(args.policy)
    if policy_path is not None:
        try:
            meta = policy_meta(policy_path)
        except FileNotFoundError as exc:
            parser.error(str(exc))
    env_kwargs = meta.get("env_kwargs", {})
    start = meta.get("start_protocol", "linear")
    if args.ray:
        connect(args.ray)
    source = SyntheticPatients([args.patient_seed0 + i for i in range(args.patients)],
                               population=args.population)
    env, names, rows = run_rows(args, source, protocols, env_kwargs, start, policy_path,
                                args.fan_reference)
    policies = dict.fromkeys(names)
    best = best_protocol(rows, protocols) if protocols else None
    groups = patient_groups(rows, args.population)
    report: dict[str, Any] = {"patients": source.keys(), "perception": args.perception,
                              "population": args.population, "subgroups": groups,
                              "policy": _display_path(args.policy) if "ppo" in policies else None,
                              "best_protocol": best}
    md = [f"# Scan policies on {args.patients} held-out patients ({args.perception} perception)",
          "", "Command: `" + " ".join(["python -m agents.evaluate",
                                        *(sys.argv[1:] if argv is None else argv)]) + "`", "",
          metric_table(rows, names, "Completion quality (paper units), mean over patients"),
          "### Scans", "", scan_table(rows, names),
          *subgroup_table(rows, names, groups), *_ppo_sections(rows, policies, best, report)]
    args.out.mkdir(parents=True, exist_ok=True)
    write_config(args, args.out / "config.toml", "python -m agents.evaluate")
    write_csv(rows, args.out / "agents.csv")
    bar_chart(rows, names, args.out / "agents.png")
    _extra_tables(args, protocols, env, env_kwargs, report)
    report["wall_s"] = round(time.perf_counter() - t_start, 1)
    md.append(f"Wall time {report['wall_s']:.0f} s.")
    write_text_atomic(args.out / "agents.md", "\n".join(md) + "\n")
    write_json_atomic(args.out / "agents.json", report)
    print("\n".join(md))
    return report


if __name__ == "__main__":
    main()
