"""A privileged teacher on the segment menu: one-step rollout scored by the true CD.

    python -m agents.lookahead --population varied --patients 20 --patient-seed0 280000

At every step :func:`rollout_plan` tries each entry of the menu
(:data:`envs.sweep.menu.MENU` and the stop), finishes the episode from there with the
base rule :func:`linear_on` (the longest plain caudal move of the menu that fits both
the room to the end point's height and the path left, a shorter straight step for the
last bit, a stop at that height; with ``--base fan`` the first of those moves fans
cranially first where the episode has not fanned cranially yet: Linear+fan's rule, though
on the menu's 40 mm steps straight down world y rather than Linear's equal segments
towards the end point), and keeps the entry whose finished episode has the
lowest final mean CD against the true vertebrae (``info["final"]["cd"]``). The env does
not copy its state, so each try replays the episode from its reset: the same patient and
reset seed give the same episode (the command checks it on every patient).

It reads the true shapes, so it is not a baseline a scanner could run. It is a
reference point: a one-step rollout never ends worse than its base rule on a
deterministic env (Bertsekas, *Rollout, Policy Iteration, and Distributed Reinforcement
Learning*, 2020, ch. 2), so its CD beside the baselines' says what a policy on this menu,
at the same budget, gains when it knows the outcome of each next choice. It is not the
best the menu allows (a deeper search can do better, and the base rule is not
Linear+fan, so on a patient the teacher can end above Linear+fan), and its choices are
demonstrations for imitation. The report (``lookahead.json``, ``lookahead.md``) holds per
patient every scan's CD and path and the teacher's menu indices; the teacher's choices
are replayed at the next reset seed (another operator error and tracking noise) beside
the baselines at that seed, to show whether they help as a fixed plan. ``--demos``
also writes ``demos.npz``: the observation before each of the teacher's decisions, the
chosen menu index and every entry's finished CD.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from agents.planner import GreedyPlanner
from agents.reserve import caudal_step_m
from agents.rollout import finite_stats, run_episode, summarise
from agents.run_config import opt, parse
from agents.scripted import FanFirst
from envs.core.io import write_json_atomic, write_npz_atomic, write_text_atomic
from envs.sweep.env import LumbarSweepEnv
from envs.sweep.menu import MENU, menu_actions
from envs.world.patients import SyntheticPatients

#: Arrays of a demo file (``--demos``; read by :mod:`agents.imitate`).
DEMO_KEYS = ("maps", "vector", "action", "tried", "patient")
#: Row names of the teacher and of the runs at the next reset seed.
TEACHER, SEED_TAG = "teacher", ", seed + 1"
#: Fans closer than this (world y, m) with the same tilt sign count as the same fan.
FAN_BIN_M = 0.01
#: The env settings of the evaluation (the shipped policy's): Linear's path as budget.
EVAL_ENV_KWARGS = {"protocol": "linear", "path_cost_per_m": 0.5, "protocol_budget": 1.0}
#: The teacher's base rules (:func:`base_action`).
BASES = ("linear", "fan")


def linear_on(env, table: np.ndarray, tolerance_m: float = 1e-3) -> np.ndarray:
    """The base rule's next (5,) env action on ``env`` (a ``LumbarSweepEnv``, wrapped or
    not): with ``room`` the smaller of the probe's height above the end point (world y,
    m) and the path left, the longest plain caudal move of ``table`` (the menu's (K, 5)
    actions, the stop last) no longer than ``room``, else a straight caudal step of
    ``room``; the stop (``table[-1]``) once ``room`` is under ``tolerance_m``."""
    u = env.unwrapped
    cfg = u.config
    room = min(float(u.xy[1] - u.end_xy[1]), float(u.budget_m - u.path_m))
    if room < tolerance_m:
        return table[-1].copy()
    step = caudal_step_m(room, cfg, table)
    out = table[-1].copy()
    out[:] = (0.0, -step / cfg.max_step_m, -1.0, -1.0, 0.0)
    return out


def base_action(env, table: np.ndarray, taken: list[np.ndarray], base: str = "linear"
                ) -> np.ndarray:
    """The base rule's next (5,) action after the actions ``taken`` so far:
    :func:`linear_on`; with ``base`` "fan", a move of it fans cranially first (the
    tilt of Linear+fan, :class:`agents.scripted.FanFirst`) where no action of ``taken``
    fanned cranially."""
    if base not in BASES:
        raise ValueError(f"base must be one of {BASES}, got {base!r}")
    action = linear_on(env, table)
    if base == "fan" and action[3] < 0 and not any(a[4] > 0 for a in taken):
        action[4] = 1.0
    return action


def replay(env, patient: str, seed: int, prefix: list[np.ndarray], table: np.ndarray,
           start_protocol: str = "linear", observations: list | None = None,
           heights: list | None = None, base: str = "linear"
           ) -> tuple[dict[str, Any], list[np.ndarray]]:
    """Reset ``env`` on ``patient`` with ``seed``, take the (5,) actions of ``prefix``,
    then :func:`base_action` (rule ``base``) until the episode ends. Returns ``(row,
    actions taken)``: the :func:`agents.rollout.summarise` row and every action, the
    prefix's first (fewer than ``prefix`` when the episode ended inside it).
    ``observations``, if a list, gets the observation before each action, ``heights``,
    if a list, the probe's world y (m) before each action."""
    obs, info = env.reset(seed=seed, options={"patient": patient, "protocol": start_protocol})
    taken: list[np.ndarray] = []
    done = False
    while not done:
        t = len(taken)
        action = prefix[t] if t < len(prefix) else base_action(env, table, taken, base)
        if observations is not None:
            observations.append(obs)
        if heights is not None:
            heights.append(float(env.unwrapped.xy[1]))
        obs, _, terminated, truncated, info = env.step(action)
        taken.append(np.asarray(action, dtype=np.float32))
        done = terminated or truncated
    return summarise(info), taken


def _index(table: np.ndarray, action: np.ndarray) -> int:
    """The menu index of ``action``, -1 for a base-rule step outside the menu."""
    hits = np.flatnonzero(np.all(np.abs(table - action[None]) < 1e-6, axis=1))
    return int(hits[0]) if len(hits) else -1


@dataclass
class Plan:
    """One patient's teacher episode: its row, its actions, their menu indices (-1 for a
    base-rule step outside the menu), per decision every entry's finished CD and the
    observation before it; with a followed policy, its pick at each decision and the
    decisions where the teacher's choice replaced it (a repeated fan)."""
    row: dict[str, Any]
    actions: list[np.ndarray]
    indices: list[int]
    tried: list[list[float]]
    episodes: int
    observations: list[Any]
    picks: list[int] = field(default_factory=list)
    overridden: list[int] = field(default_factory=list)


def fan_key(y_m: float, tilt: float, bin_m: float = FAN_BIN_M) -> tuple[int, int]:
    """The place of a fan: its ``bin_m`` bin of world y and the sign of its tilt."""
    return int(np.floor(y_m / bin_m)), int(np.sign(tilt))


def rollout_plan(env, patient: str, seed: int = 0, table: np.ndarray | None = None,
                 start_protocol: str = "linear",
                 follow: Callable[[Any], int] | None = None, base: str = "linear") -> Plan:
    """The one-step rollout teacher on ``patient`` (module docstring). A fan is tried
    only where the plan has not fanned the same way already (:func:`fan_key`: the same
    fan again shows no new bone, only a slightly different partial cloud, and without
    the rule the teacher fanned in place 44 times on one patient for that). Ties go to
    the lower menu index. Costs about (steps x entries x steps) env steps.

    ``follow``, if given, maps the observation before a decision to the menu index that
    is taken instead of the teacher's best (every entry is still tried and scored): the
    episode is then ``follow``'s own, labelled by the teacher at every state it reaches
    (DAgger, Ross et al., AISTATS 2011), except where ``follow`` picks a fan the teacher
    skips as a repeat: there the teacher's best is taken (a policy that fans in place
    again sees the same state again, and a deterministic one loops to the step budget,
    at a replay per entry per step)."""
    u = env.unwrapped
    if table is None:
        table = menu_actions(u.config.max_step_m, u.config.max_tilt_rad, MENU)
    prefix: list[np.ndarray] = []
    tried: list[list[float]] = []
    observations: list[Any] = []
    picks: list[int] = []
    overridden: list[int] = []
    fans: set[tuple[int, int]] = set()
    y = None  # the probe's world y (m) before the next decision; known after one replay
    episodes = 0

    def attempt(k: int) -> tuple[float, tuple]:
        nonlocal y, episodes
        ys: list[float] = []
        seen: list[Any] = []
        row, taken = replay(env, patient, seed, [*prefix, table[k]], table, start_protocol,
                            observations=seen, heights=ys, base=base)
        y = ys[len(prefix)]
        episodes += 1
        cd = row["cd"]
        return (float(cd) if np.isfinite(cd) else float("inf")), (row, taken, ys, seen)

    while True:
        costs, results = [], []
        for k in range(len(table)):
            if y is not None and table[k][4] != 0 and fan_key(y, table[k][4]) in fans:
                costs.append(float("inf"))
                results.append(None)
                continue
            cost, result = attempt(k)
            costs.append(cost)
            results.append(result)
        tried.append(costs)
        obs = next(r for r in results if r is not None)[3][len(prefix)]
        observations.append(obs)
        k = int(np.argmin(costs)) if follow is None else int(follow(obs))
        if not 0 <= k < len(table):
            raise ValueError(f"follow picked menu index {k}; the menu has {len(table)}")
        picks.append(k)
        if results[k] is None:  # a repeated fan the teacher skipped: its best instead
            overridden.append(len(prefix))
            k = int(np.argmin(costs))
        row, taken, ys, _ = results[k]
        if table[k][4] != 0:
            fans.add(fan_key(ys[len(prefix)], table[k][4]))
        prefix.append(table[k].copy())
        if len(taken) <= len(prefix):  # the chosen entry ended the episode
            break
        y = ys[len(prefix)]
    indices = [_index(table, a) for a in taken]
    return Plan(row=row, actions=taken, indices=indices, tried=tried, episodes=episodes,
                observations=observations, picks=picks, overridden=overridden)


def add_demos(demos: dict[str, list], plan: Plan, patient: str) -> None:
    """Append ``plan``'s decisions to ``demos`` (the lists of :data:`DEMO_KEYS`): the
    observation before each, the teacher's best menu index and every entry's finished
    CD (inf: not tried)."""
    for obs, costs in zip(plan.observations, plan.tried, strict=True):
        demos["maps"].append(obs["maps"])
        demos["vector"].append(obs["vector"])
        demos["action"].append(int(np.argmin(costs)))
        demos["tried"].append(costs)
        demos["patient"].append(patient)


def write_demos(path: Path, demos: dict[str, list]) -> None:
    """Write the lists of :func:`add_demos` to ``path`` (.npz, atomically)."""
    write_npz_atomic(path, **{k: np.asarray(demos[k]) for k in DEMO_KEYS})


@dataclass
class LookaheadConfig:
    population: str = opt("varied", "patient population (envs.world.population)")
    patients: int = opt(20, "patients")
    patient_seed0: int = opt(280_000, "first patient seed (280000: the validation patients, "
                                      "neither training nor test)")
    perception: str = opt("oracle", "'oracle' (true masks) or 'learned' (U-Net)")
    seed: int = opt(0, "reset seed of every episode")
    out: str = opt("docs/lookahead", "folder of lookahead.json and lookahead.md")
    demos: bool = opt(False, "also write demos.npz (observations, choices, finished CDs)")
    base: str = opt("linear", "the base rule that finishes each try: 'linear' (caudal "
                              "moves) or 'fan' (Linear+fan's rule: the first move fans "
                              "cranially where the episode has not)")


def _summary(rows: dict[str, list[dict]]) -> list[str]:
    lines = ["| scan | mean CD | median CD | mean path (m) | mean frames |",
             "|---|---|---|---|---|"]
    for name, rs in rows.items():
        m, sd, n = finite_stats([r["cd"] for r in rs])
        med = float(np.median([r["cd"] for r in rs]))
        lines.append(f"| {name} | {m:.2f} +- {sd:.2f} (n={n}) | {med:.2f} | "
                     f"{np.mean([r['path_m'] for r in rs]):.3f} | "
                     f"{np.mean([r['frames'] for r in rs]):.0f} |")
    return lines


def references(env) -> dict[str, Any]:
    """The scans the teacher is held against, by name: the paper's three protocols,
    Linear with a cranial fan first and the greedy planner (the evaluation's baselines)."""
    return {"Linear": "linear", "U-shape": "u_shape", "Zig-Zag": "zigzag",
            "Linear+fan": FanFirst(env), "Planner": GreedyPlanner(env)}


def best_of(*rowsets: list[dict]) -> list[dict]:
    """Per patient, the row of lowest CD among ``rowsets`` (lists of rows in the same
    patient order): the best reference chosen after the fact."""
    return [min(rs, key=lambda r: r["cd"]) for rs in zip(*rowsets, strict=True)]


def gain_of(rows: list[dict], ref: list[dict]) -> dict[str, float]:
    """``rows`` against ``ref`` (same patients, same order): the fraction by which the
    mean CD is lower, the median of the per-patient CD ratios, and on how many patients
    it is lower / higher."""
    a = np.array([r["cd"] for r in rows], dtype=float)
    b = np.array([r["cd"] for r in ref], dtype=float)
    return {"mean_gain": float(1 - a.mean() / b.mean()), "median_ratio": float(np.median(a / b)),
            "lower_on": int(np.sum(a < b)), "higher_on": int(np.sum(a > b))}


def check_scan_args(args, parser) -> None:
    """Exit through ``parser`` naming a bad ``--perception``, ``--patients`` or
    ``--patient-seed0`` (the settings :func:`scan_env` reads)."""
    if args.perception not in ("learned", "oracle"):
        parser.error(f"--perception must be 'learned' or 'oracle', got {args.perception!r}")
    if args.patients < 1 or args.patient_seed0 < 0:
        parser.error(f"--patients must be >= 1 and --patient-seed0 >= 0, got "
                     f"{args.patients} and {args.patient_seed0}")


def scan_env(args) -> tuple[SyntheticPatients, LumbarSweepEnv]:
    """``(source, env)``: ``args.patients`` patients of ``args.population`` from seed
    ``args.patient_seed0`` and the evaluation's env on them (:data:`EVAL_ENV_KWARGS`,
    ``args.perception``), torch on one thread."""
    import torch
    torch.set_num_threads(1)
    source = SyntheticPatients([args.patient_seed0 + i for i in range(args.patients)],
                               population=args.population)
    return source, LumbarSweepEnv(patients=source, perception=args.perception,
                                  **EVAL_ENV_KWARGS)


def main(argv: list[str] | None = None) -> dict:
    args, parser = parse(LookaheadConfig, argv, __doc__.split("\n\n")[0])
    check_scan_args(args, parser)
    if args.base not in BASES:
        parser.error(f"--base must be one of {BASES}, got {args.base!r}")
    source, env = scan_env(args)
    table = menu_actions(env.config.max_step_m, env.config.max_tilt_rad, MENU)
    rows: dict[str, list[dict]] = {}
    patients = []
    demos: dict[str, list] = {k: [] for k in DEMO_KEYS}
    t0 = time.perf_counter()
    for key in source.keys():
        t1 = time.perf_counter()
        plan = rollout_plan(env, key, args.seed, table, base=args.base)
        again, _ = replay(env, key, args.seed, plan.actions, table)
        if again["cd"] != plan.row["cd"]:
            raise RuntimeError(f"{key}: replaying the teacher's actions gave CD "
                               f"{again['cd']} against {plan.row['cd']}: the env is not "
                               f"deterministic given patient and seed")
        # the teacher's menu choices again at the next reset seed (another operator error,
        # other tracking noise and completion samples) beside the references at that seed:
        # a gain that came from picking the luckiest of the menu's completion draws does
        # not carry over
        decided = plan.actions[:len(plan.tried)]
        add_demos(demos, plan, key)
        for seed, tag in ((args.seed, ""), (args.seed + 1, SEED_TAG)):
            for name, ref in references(env).items():
                rows.setdefault(name + tag, []).append(
                    run_episode(env, ref, patient=key, seed=seed, start_protocol="linear"))
        rows.setdefault(TEACHER, []).append(plan.row)
        rows.setdefault(TEACHER + SEED_TAG, []).append(
            replay(env, key, args.seed + 1, decided, table, base=args.base)[0])
        patients.append({"patient": key, "indices": plan.indices, "tried": plan.tried,
                         "episodes": plan.episodes, "cd": {n: rows[n][-1]["cd"] for n in rows},
                         "path_m": {n: rows[n][-1]["path_m"] for n in rows},
                         "cd_levels": {n: [rows[n][-1][f"cd_L{i}"] for i in range(1, 6)]
                                       for n in rows}})
        print(f"{key}: " + ", ".join(f"{n} {rows[n][-1]['cd']:.2f}" for n in rows)
              + f"; teacher's menu {plan.indices}, {plan.episodes} episodes, "
              f"{time.perf_counter() - t1:.0f} s", flush=True)
    names = list(references(env))
    command = "python -m agents.lookahead " + " ".join(sys.argv[1:] if argv is None else argv)
    report = {"command": command, "config": vars(args), "env_kwargs": EVAL_ENV_KWARGS,
              "patients": patients,
              "wall_s": round(time.perf_counter() - t0, 1), "gains": {}}
    for tag in ("", SEED_TAG):
        ours = rows[TEACHER + tag]
        report["gains"][f"against Linear+fan{tag}"] = gain_of(ours, rows["Linear+fan" + tag])
        report["gains"][f"against the best reference{tag}"] = gain_of(
            ours, best_of(*(rows[n + tag] for n in names)))
    out = Path(args.out)
    write_json_atomic(out / "lookahead.json", report)
    if args.demos:
        write_demos(out / "demos.npz", demos)
    text = [f"# One-step rollout teacher: {args.population}, {args.patients} patients from "
            f"seed {args.patient_seed0}, {args.perception} perception, base rule "
            f"{args.base}", "",
            f"Command: `{command}`", "",
            f"Budget: Linear's path (`protocol_budget` 1.0). Wall time {report['wall_s']} s.",
            "", *_summary(rows), "",
            "| comparison | mean CD lower by | median ratio | lower on | higher on |",
            "|---|---|---|---|---|"]
    for k, g in report["gains"].items():
        text.append(f"| {TEACHER} {k} | {100 * g['mean_gain']:.1f} % | "
                    f"{g['median_ratio']:.3f} | {g['lower_on']} | {g['higher_on']} |")
    text += ["", "The best reference is, per patient, the reference with the lowest CD, "
             "chosen after the fact."]
    write_text_atomic(out / "lookahead.md", "\n".join(text))
    print("\n".join(text))
    return report


if __name__ == "__main__":
    main()
