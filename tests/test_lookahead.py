"""The rollout teacher (agents.lookahead) on a small deterministic scan whose best plan is
known, its base rule on hand-set positions, and the teacher labelling a followed
policy's states (agents.dagger)."""

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from agents import dagger
from agents.dagger import pick_regret, summary
from agents.lookahead import (
    DEMO_KEYS,
    Plan,
    add_demos,
    base_action,
    best_of,
    fan_key,
    gain_of,
    linear_on,
    replay,
    rollout_plan,
)
from envs.core.io import write_json_atomic
from envs.core.labels import LUMBAR
from envs.sweep.menu import MENU, menu_actions

STEP, TILT = 0.04, np.deg2rad(30.0)
TABLE = menu_actions(STEP, TILT, MENU)
FAN_PATH = 0.003  # path (m) a fan's face slides


class ToyScan:
    """A probe going down world y from 0.1 m to an end point at 0 m, on a budget of
    0.1 m. The final CD is 10, minus 3 for a cranial fan as the first action, minus 1 for
    every caudal fan (repeats included), plus 100 per metre the probe stops short of the
    end, plus 0.2 per cranial move: so the best plan fans cranially first and then fans
    caudally wherever it may."""

    def __init__(self) -> None:
        self.config = SimpleNamespace(max_step_m=STEP, max_tilt_rad=TILT, stop_threshold=0.0,
                                      min_move_m=1e-3)
        self.unwrapped = self
        self.episodes = 0

    def reset(self, seed=None, options=None):
        self.xy, self.end_xy = np.array([0.0, 0.1]), np.array([0.0, 0.0])
        self.budget_m, self.path_m, self.steps, self.cd = 0.1, 0.0, 0, 10.0
        self.seed, self.episodes = seed, self.episodes + 1
        return {"t": 0}, {}

    def step(self, a):
        a = np.asarray(a, dtype=np.float64)
        first, self.steps = self.steps == 0, self.steps + 1
        terminated = bool(a[3] > self.config.stop_threshold)
        if not terminated:
            if a[4] > 0 and first:
                self.cd -= 3.0
            elif a[4] < 0:
                self.cd -= 1.0
            if a[4] != 0:
                self.path_m += FAN_PATH
            self.cd += 0.2 * float(a[1] > 0)
            d = a[:2] * STEP
            length = min(float(np.linalg.norm(d)), max(self.budget_m - self.path_m, 0.0))
            if length > 0:
                d = d / np.linalg.norm(d) * length
            self.xy, self.path_m = self.xy + d, self.path_m + length
        truncated = not terminated and self.budget_m - self.path_m < self.config.min_move_m
        info = {}
        if terminated or truncated:
            cd = self.cd + 100.0 * max(float(self.xy[1] - self.end_xy[1]), 0.0)
            final = {f"{m}_{lv}": cd for m in ("cd", "emd", "f1") for lv in LUMBAR}
            final.update(cd=cd, emd=cd, f1=0.5, levels_unseen=0, path_m=self.path_m,
                         scan_time_s=float(self.steps), frames=self.steps, steps=self.steps,
                         quality=0.0, end_reason="stop" if terminated else "path_budget",
                         force_max_n=5.0)
            info = {"final": final, "patient": "toy", "start_offset": 0}
        return {"t": self.steps}, 0.0, terminated, truncated, info


def _at(y, budget=1.0, path=0.0, end=0.0):
    cfg = SimpleNamespace(max_step_m=STEP, stop_threshold=0.0)
    env = SimpleNamespace(xy=np.array([0.0, y]), end_xy=np.array([0.0, end]), budget_m=budget,
                          path_m=path, config=cfg)
    env.unwrapped = env
    return env


def test_linear_on_takes_the_longest_caudal_move_that_fits_then_the_rest_then_stops():
    assert linear_on(_at(0.10), TABLE)[1] == pytest.approx(-1.0)  # 40 mm
    assert linear_on(_at(0.03), TABLE)[1] == pytest.approx(-0.5)  # 20 mm of 30 left
    assert linear_on(_at(0.10, budget=0.015), TABLE)[1] == pytest.approx(-0.25)  # path left
    rest = linear_on(_at(0.004), TABLE)  # 4 mm: shorter than every move of the menu
    assert rest[1] == pytest.approx(-0.1) and rest[3] < 0 and rest[4] == 0
    np.testing.assert_array_equal(linear_on(_at(0.0005), TABLE), TABLE[-1])  # at the end
    np.testing.assert_array_equal(linear_on(_at(0.05, budget=0.3, path=0.2995), TABLE),
                                  TABLE[-1])  # no path left


def test_replay_is_the_prefix_then_the_base_rule_and_repeats_itself():
    env = ToyScan()
    row, taken = replay(env, "toy", 0, [TABLE[6]], TABLE, heights=(ys := []))
    assert np.allclose(taken[0], TABLE[6]) and ys[0] == pytest.approx(0.1)
    assert [float(a[1]) for a in taken[1:]] == pytest.approx([-1.0, -1.0, -0.25, -0.175])
    assert row["cd"] == pytest.approx(9.0 + 100 * 0.003)  # one caudal fan, 3 mm short
    assert replay(env, "toy", 0, [TABLE[6]], TABLE)[0]["cd"] == row["cd"]


def test_the_fan_base_rule_fans_cranially_once_then_is_linear_and_names_a_bad_rule():
    env = _at(0.10)
    first = base_action(env, TABLE, [], "fan")
    np.testing.assert_array_equal(first[:4], linear_on(env, TABLE)[:4])
    assert first[4] == 1.0  # Linear+fan's tilt on the first move
    assert base_action(env, TABLE, [TABLE[6]], "fan")[4] == 1.0  # a caudal fan is not it
    assert base_action(env, TABLE, [TABLE[5]], "fan")[4] == 0.0  # fanned cranially already
    assert base_action(env, TABLE, [], "linear")[4] == 0.0
    np.testing.assert_array_equal(base_action(_at(0.0005), TABLE, [], "fan"), TABLE[-1])
    with pytest.raises(ValueError, match="'spiral'"):
        base_action(env, TABLE, [], "spiral")
    # on the toy scan, the fan base's plain replay is the cranial fan first: CD 3 lower,
    # less the 3 mm of path the fan's face slides (the end is then 3 mm short)
    toy = ToyScan()
    fan_row, taken = replay(toy, "toy", 0, [], TABLE, base="fan")
    assert taken[0][4] == 1.0 and all(a[4] == 0 for a in taken[1:])
    assert fan_row["cd"] == pytest.approx(replay(toy, "toy", 0, [], TABLE)[0]["cd"] - 3.0
                                           + 100 * FAN_PATH)


def test_rollout_finds_the_best_plan_and_never_repeats_a_fan_in_place():
    env = ToyScan()
    base, _ = replay(env, "toy", 0, [], TABLE)
    plan = rollout_plan(env, "toy", 0, TABLE)
    assert plan.row["cd"] < base["cd"] == pytest.approx(10.0)
    assert plan.indices[0] == 5  # the cranial fan first: 3 better than anything else
    ys: list[float] = []
    again, _ = replay(env, "toy", 0, plan.actions, TABLE, heights=ys)
    assert again["cd"] == plan.row["cd"]
    keys = [fan_key(y, a[4]) for y, a in zip(ys, plan.actions, strict=True) if a[4] != 0]
    assert len(keys) == len(set(keys)) > 2  # caudal fans in several places, each once
    assert all(np.isfinite(c).any() for c in plan.tried)
    assert plan.episodes == env.episodes - 2  # one replay per untried-fan entry per step


def test_gain_and_best_reference_are_per_patient():
    a = [{"cd": 4.0}, {"cd": 6.0}]
    b = [{"cd": 5.0}, {"cd": 5.0}]
    c = [{"cd": 8.0}, {"cd": 3.0}]
    assert [r["cd"] for r in best_of(b, c)] == [5.0, 3.0]
    g = gain_of(a, best_of(b, c))
    assert g["mean_gain"] == pytest.approx(1 - 10 / 8)
    assert g["median_ratio"] == pytest.approx(np.median([0.8, 2.0]))
    assert (g["lower_on"], g["higher_on"]) == (1, 1)
    with pytest.raises(ValueError):
        best_of(b, c[:1])


def test_following_a_policy_takes_its_picks_and_keeps_the_teachers_labels():
    env = ToyScan()
    plan = rollout_plan(env, "toy", 0, TABLE, follow=lambda obs: 0)  # always 40 mm down
    assert plan.indices == plan.picks == [0, 0, 0]  # 0.1 m: 40 + 40 + the last 20 mm
    assert plan.overridden == []
    assert [o["t"] for o in plan.observations] == [0, 1, 2]
    assert int(np.argmin(plan.tried[0])) == 5  # the teacher would have fanned first
    assert plan.row["cd"] == replay(env, "toy", 0, [TABLE[0]] * 3, TABLE)[0]["cd"]
    demos = {k: [] for k in DEMO_KEYS}
    add_demos(demos, Plan(row=plan.row, actions=plan.actions, indices=plan.indices,
                          tried=plan.tried, episodes=plan.episodes,
                          observations=[{"maps": o["t"], "vector": -o["t"]}
                                        for o in plan.observations]), "toy")
    assert demos["action"] == [int(np.argmin(c)) for c in plan.tried] and demos["action"][0] == 5
    assert demos["maps"] == [0, 1, 2] and demos["patient"] == ["toy"] * 3
    regret = pick_regret(plan.tried, plan.indices)
    assert regret[0] == pytest.approx(plan.tried[0][0] - plan.tried[0][5]) and regret[0] > 0


def test_a_followed_repeated_fan_is_replaced_by_the_teachers_best_and_a_bad_pick_named():
    env = ToyScan()
    plan = rollout_plan(env, "toy", 0, TABLE, follow=lambda obs: 6)  # fan in place, always
    assert set(plan.picks) == {6} and len(plan.picks) == len(plan.tried) > 2
    # replaced exactly where the teacher skipped the fan as a repeat (the next fan in place,
    # after the teacher's move, is a new place)
    assert plan.indices[0] == 6 and plan.tried[1][6] == np.inf
    assert plan.overridden == [t for t, c in enumerate(plan.tried) if c[6] == np.inf]
    for t in plan.overridden:
        assert plan.indices[t] == int(np.argmin(plan.tried[t])) != 6
    assert np.isnan(pick_regret(plan.tried, plan.picks)[1])
    assert replay(env, "toy", 0, plan.actions, TABLE)[0]["cd"] == plan.row["cd"]
    with pytest.raises(ValueError, match="menu index 9"):
        rollout_plan(env, "toy", 0, TABLE, follow=lambda obs: 9)


def test_dagger_command_names_bad_input(tmp_path, capsys):
    for argv, match in ((["--perception", "sonar"], "'sonar'"),
                        (["--patients", "0"], "got 0"),
                        (["--policy", str(tmp_path / "none.zip")], "no PPO checkpoint")):
        with pytest.raises(SystemExit):
            dagger.main([*argv, "--out", str(tmp_path / "out")])
        assert match in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_dagger_summary_is_json_and_counts_only_scored_picks(tmp_path):
    patients = [{"cd": 6.0, "picks": [5, 0], "best_next": [5.0, 5.5], "regret": [0.0, 1.0]},
                {"cd": 8.0, "picks": [6, 6], "best_next": [7.0, 7.0], "regret": [2.0, np.nan]}]
    s = summary(patients, [5, 1, 0, 0])
    assert s == {"decisions": 4, "mean_policy_cd": 7.0, "mean_best_first": 6.0,
                 "mean_regret": 1.0, "agreement": 0.25}
    write_json_atomic(tmp_path / "d.json", {**s, "config": {"out": Path("x")}})
    assert '"out": "x"' in (tmp_path / "d.json").read_text()
    with pytest.raises(ValueError, match="3 picks"):
        summary(patients[:1] + [{**patients[1], "picks": [6]}], [5, 1, 0, 0])
