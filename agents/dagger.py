"""The teacher's labels on the states a menu policy reaches (one DAgger round).

    python -m agents.dagger --policy weights/ppo_sweep.zip --population varied \\
        --patients 20 --patient-seed0 2000 --out DIR
    python -m agents.imitate --demos TEACHER/demos.npz,DIR/demos.npz --out runs/imitate

A policy cloned from the teacher's own episodes (:mod:`agents.imitate`) meets states the
teacher never visited once it errs, and there its errors compound (Ross, Gordon &
Bagnell, "A reduction of imitation learning and structured prediction to no-regret
online learning", AISTATS 2011). This command runs ``--policy`` (deterministic) on each
patient and, at every one of its decisions, has the teacher of :mod:`agents.lookahead`
try every menu entry from that state and finish the scan by the base rule: the
policy's path, the teacher's labels. Where the policy picks a fan the teacher skips as a
repeat, the teacher's best is taken instead (:func:`agents.lookahead.rollout_plan`).
``demos.npz`` has the keys of the teacher's demos (``action`` is the teacher's best
entry, not the policy's pick), so the two aggregate in :mod:`agents.imitate`; it is
rewritten after every patient, so a killed run keeps what it labelled. ``dagger.json``
holds per patient the scan's CD, the policy's picks, where they were replaced, the
teacher's best finished CD at each decision and the regret of each pick (the pick's
finished CD minus the best; nan for a replaced pick). An episode with no replaced pick
is checked against a plain run of the policy, any other against a replay of its actions
(the same CD).
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from agents.evaluate import load_policy
from agents.lookahead import (
    DEMO_KEYS,
    EVAL_ENV_KWARGS,
    add_demos,
    check_scan_args,
    replay,
    rollout_plan,
    scan_env,
    write_demos,
)
from agents.rollout import run_episode
from agents.run_config import opt, parse
from agents.segments import MenuPolicy
from envs.core.io import write_json_atomic


@dataclass
class DaggerConfig:
    policy: Path = opt(Path("weights/ppo_sweep.zip"), "menu PPO checkpoint to follow")
    population: str = opt("varied", "patient population (envs.world.population)")
    patients: int = opt(20, "patients")
    patient_seed0: int = opt(2000, "first patient seed (2000: training patients)")
    perception: str = opt("oracle", "'oracle' (true masks) or 'learned' (U-Net)")
    seed: int = opt(0, "reset seed of every episode")
    out: Path = opt(Path("runs/dagger"), "folder of demos.npz and dagger.json")


def pick_regret(tried: list[list[float]], picks: list[int]) -> list[float]:
    """Per decision, the finished CD of the picked entry minus the best entry's (nan
    where the pick was not scored: a repeated fan the teacher skips)."""
    out = []
    for costs, k in zip(tried, picks, strict=True):
        c = np.asarray(costs, dtype=float)
        out.append(float(c[k] - c.min()) if np.isfinite(c[k]) else float("nan"))
    return out


def summary(patients: list[dict], best: list[int]) -> dict[str, Any]:
    """The round's figures from the per-patient records of :func:`main` and the
    teacher's best entry at each decision (in the same order): decisions, the mean CD of
    the policy's scans, the mean of the teacher's best finished CD at the first decision,
    the mean regret of the policy's scored picks and how often it picked the best."""
    regrets = np.array([r for p in patients for r in p["regret"]], dtype=float)
    picks = np.array([k for p in patients for k in p["picks"]])
    if len(picks) != len(best):
        raise ValueError(f"{len(picks)} picks against {len(best)} teacher's choices")
    return {"decisions": int(len(picks)),
            "mean_policy_cd": float(np.mean([p["cd"] for p in patients])),
            "mean_best_first": float(np.mean([p["best_next"][0] for p in patients])),
            "mean_regret": float(np.nanmean(regrets)) if np.isfinite(regrets).any() else None,
            "agreement": float(np.mean(picks == np.asarray(best)))}


def main(argv: list[str] | None = None) -> dict:
    args, parser = parse(DaggerConfig, argv, __doc__.split("\n\n")[0])
    check_scan_args(args, parser)
    try:
        policy, meta = load_policy(args.policy)
    except FileNotFoundError as exc:
        parser.error(str(exc))
    if not isinstance(policy, MenuPolicy):
        parser.error(f"--policy: {args.policy} is not a menu policy (sidecar 'actions' is "
                     f"{meta.get('actions')!r}); the teacher labels menu entries")
    source, env = scan_env(args)
    table = policy.table

    def follow(obs) -> int:
        return int(policy.model.predict(obs, deterministic=True)[0])

    demos: dict[str, list] = {k: [] for k in DEMO_KEYS}
    patients = []
    out = Path(args.out)
    t0 = time.perf_counter()
    for key in source.keys():
        t1 = time.perf_counter()
        plan = rollout_plan(env, key, args.seed, table, follow=follow)
        # without a replaced pick the episode is the policy's own: a plain run repeats it
        again = (run_episode(env, policy, patient=key, seed=args.seed, start_protocol="linear")
                 if not plan.overridden else replay(env, key, args.seed, plan.actions, table)[0])
        if again["cd"] != plan.row["cd"]:
            raise RuntimeError(f"{key}: the followed episode ended at CD {plan.row['cd']}, "
                               f"its rerun at {again['cd']}: the env is not deterministic "
                               f"given patient and seed")
        add_demos(demos, plan, key)
        regrets = pick_regret(plan.tried, plan.picks)
        best = [float(np.min(c)) for c in plan.tried]
        patients.append({"patient": key, "cd": plan.row["cd"], "path_m": plan.row["path_m"],
                         "picks": plan.picks, "overridden": plan.overridden,
                         "best_next": best, "regret": regrets, "tried": plan.tried,
                         "episodes": plan.episodes})
        print(f"{key}: CD {plan.row['cd']:.2f}, policy's picks {plan.picks} (teacher's "
              f"instead at {plan.overridden}), teacher's best at the first decision "
              f"{best[0]:.2f}, regrets [{', '.join(f'{r:.2f}' for r in regrets)}], "
              f"{plan.episodes} episodes, {time.perf_counter() - t1:.0f} s", flush=True)
        write_demos(out / "demos.npz", demos)  # after every patient: a killed run keeps them
    command = "python -m agents.dagger " + " ".join(sys.argv[1:] if argv is None else argv)
    report = summary(patients, demos["action"])
    report.update(command=command, config=vars(args), env_kwargs=EVAL_ENV_KWARGS,
                  policy_sidecar_command=meta.get("command"),
                  wall_s=round(time.perf_counter() - t0, 1), patients=patients)
    write_json_atomic(out / "dagger.json", report)
    print({k: report[k] for k in ("decisions", "mean_policy_cd", "mean_best_first",
                                  "mean_regret", "agreement", "wall_s")})
    return report


if __name__ == "__main__":
    main()
