"""The greedy next-best-segment planner (agents.planner) on hand-made observations."""

from types import SimpleNamespace

import numpy as np
import pytest

from agents.planner import GreedyPlanner, PlannerSettings
from envs.sweep.menu import MENU
from envs.sweep.observation import VECTOR_FIELDS

REGION = np.array([[-0.07, -0.14], [0.07, 0.14]])
H, W = 96, 48


def _env(path_m=0.0, budget_m=0.3):
    cfg = SimpleNamespace(max_step_m=0.04, max_tilt_rad=np.deg2rad(30.0))
    env = SimpleNamespace(config=cfg, patient=SimpleNamespace(region_m=REGION),
                          budget_m=budget_m, path_m=path_m, steps=0)
    env.unwrapped = env
    return env


def _obs(probe_y=0.0, covered=(), uncertain=(), points=(1, 1, 1, 1, 1), start_y=0.1,
         end_y=-0.1):
    """Maps with rows of world y in ``covered`` (lo, hi) ranges imaged and rows in
    ``uncertain`` ranges at full uncertainty (elsewhere the lowest)."""
    maps = np.zeros((4, H, W), np.uint8)
    centres = REGION[1, 1] - (np.arange(H) + 0.5) * 0.28 / H
    maps[3] = 1
    for lo, hi in covered:
        maps[0][(centres >= lo) & (centres <= hi)] = 255
    for lo, hi in uncertain:
        maps[3][(centres >= lo) & (centres <= hi)] = 255
    vec = np.zeros(len(VECTOR_FIELDS), np.float32)
    f = {n: i for i, n in enumerate(VECTOR_FIELDS)}
    vec[f["probe_y"]] = probe_y / 0.14
    vec[f["start_y"]], vec[f["end_y"]] = start_y / 0.14, end_y / 0.14
    for lv, n in zip(("L1", "L2", "L3", "L4", "L5"), points, strict=True):
        vec[f[f"points_{lv}"]] = n
    return {"maps": maps, "vector": vec}


def _entry(action, planner):
    return int(np.flatnonzero(np.all(planner.table == action, axis=1))[0])


def test_goes_where_the_shape_is_uncertain():
    pl = GreedyPlanner(_env())
    everything = [(-0.14, 0.14)]
    up = _obs(covered=everything, uncertain=[(0.0, 0.03)])
    k = _entry(pl.predict(up)[0], pl)
    assert k < len(MENU) and MENU[k][1] > 0  # a cranial move
    down = _obs(covered=everything, uncertain=[(-0.05, 0.0)])
    k = _entry(pl.predict(down)[0], pl)
    assert k < len(MENU) and (MENU[k][1] < 0 or MENU[k][3] < 0)  # caudal (move or fan)


def test_explores_beyond_the_operator_points_whatever_the_levels_show():
    """A start palpated an interspace off leaves L1 outside the operator's points, and
    the classifier's counts cannot tell at first: the stretch beyond is always worth
    imaging, with points on L1 or without."""
    covered = [(-0.1, 0.1)]  # the operator's stretch is done
    centres = REGION[1, 1] - (np.arange(H) + 0.5) * 0.28 / H
    beyond = (centres > 0.105) & (centres < 0.14)
    below = (centres < -0.105) & (centres > -0.14)
    wide = GreedyPlanner(_env(), PlannerSettings(explore_m=0.04, unseen_gain=1.0))
    narrow = GreedyPlanner(_env(), PlannerSettings(explore_m=0.0, unseen_gain=1.0))
    for points in ((1, 1, 1, 1, 1), (0, 1, 1, 1, 0)):
        obs = _obs(probe_y=0.1, covered=covered, points=points)
        g, g0 = wide.row_gain(obs), narrow.row_gain(obs)
        assert np.all(g[beyond] > g0[beyond] + 0.5) and np.all(g[below] > g0[below] + 0.5)
    np.testing.assert_array_equal(
        wide.row_gain(_obs(probe_y=0.1, covered=covered)),
        wide.row_gain(_obs(probe_y=0.1, covered=covered, points=(0, 1, 1, 1, 0))))
    k = _entry(wide.predict(_obs(probe_y=0.1, covered=covered))[0], wide)
    assert MENU[k][1] > 0 or MENU[k][3] > 0  # cranial: a move or a cranial fan


def test_stops_when_nothing_is_left_or_the_budget_is_spent():
    pl = GreedyPlanner(_env(), PlannerSettings(stop_gain=50.0))
    done = _obs(covered=[(-0.14, 0.14)])
    assert pl.predict(done)[0][3] == 1.0  # the stop entry
    env = _env(path_m=0.3 - 0.005)
    broke = GreedyPlanner(env)
    obs = _obs(uncertain=[(-0.14, 0.14)])
    assert np.all(~np.isfinite(broke.scores(obs)))  # no menu entry it can pay for
    rest = broke.predict(obs)[0]  # the stretch to the end point is not imaged:
    assert rest[3] != 1.0 and rest[1] * 0.04 == pytest.approx(-0.005, abs=1e-6)  # 5 mm
    spent = GreedyPlanner(_env(path_m=0.3 - 0.0005))
    assert spent.predict(obs)[0][3] == 1.0  # under a millimetre left: stop


def test_keeps_the_path_to_the_end_point_and_fans_once():
    # 0.12 m left, the stretch down to y = -0.1 not imaged: from y = 0 a cranial move
    # would leave too little path to get there, a caudal one does not
    env = _env(path_m=0.18)
    pl = GreedyPlanner(env, PlannerSettings(slack_m=0.0))
    obs = _obs(probe_y=0.0, covered=[(0.0, 0.14)], uncertain=[(0.0, 0.02)], end_y=-0.1)
    sc = pl.scores(obs)
    assert not np.isfinite(sc[4]) and np.isfinite(sc[0])
    # with the whole back imaged, a fan in place is taken once per cell and direction
    env2 = _env(path_m=0.0)
    pl2 = GreedyPlanner(env2, PlannerSettings(stop_gain=0.0, fan_cost_m=0.001))
    obs2 = _obs(probe_y=0.0, covered=[(-0.14, 0.14)], uncertain=[(-0.03, 0.0)])
    k = _entry(pl2.predict(obs2)[0], pl2)
    assert MENU[k][1] == 0 and MENU[k][3] < 0  # the caudal fan in place, nearly free
    env2.steps = 1
    assert not np.isfinite(pl2.scores(obs2)[k])  # not again here
    assert _entry(pl2.predict(obs2)[0], pl2) != k


def test_bad_settings_are_named():
    with pytest.raises(ValueError, match="fan_cost_m"):
        PlannerSettings(fan_cost_m=-1.0)


def test_planner_runs_an_episode_and_its_path_is_traced(tiny_env_kwargs, tmp_path):
    """On a real (tiny) env: the planner's episode ends, keeps to the budget, and the
    rollout's trace has the reset point and one point per step; the path figure's panel
    draws it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from agents.path_figure import draw_patient, patient_title
    from agents.rollout import run_episode
    from envs.sweep.env import LumbarSweepEnv

    env = LumbarSweepEnv(**{**tiny_env_kwargs("oracle"), "protocol_budget": 1.0})
    try:
        trace: list = []
        row = run_episode(env, GreedyPlanner(env), patient="seed-0", seed=0,
                          start_protocol="linear", trace=trace)
        assert len(trace) == row["steps"] + 1
        assert row["path_m"] <= env.budget_m + 0.012
        start = np.array(trace[0][:2])
        assert np.allclose(start, env.start_xy, atol=0.01)
        fig, ax = plt.subplots()
        draw_patient(ax, env.patient, {"planner": trace},
                     patient_title("seed-0", "typical", row["start_offset"]))
        assert "straight" in ax.get_title() and len(ax.lines) >= 2
        plt.close(fig)
    finally:
        env.close()


@pytest.mark.parametrize("item, named", [("bogus=1,2", "bogus"), ("fan_cost_m=", "fan_cost_m"),
                                         ("fan_cost_m=a,b", "fan_cost_m")])
def test_a_bad_grid_is_named(item, named, capsys):
    from agents.planner import main

    with pytest.raises(SystemExit):
        main(["--grid", item])
    assert named in capsys.readouterr().err


def test_does_not_stop_while_l5_has_no_points():
    """Nothing worth its path by the gains, but L5 unseen: it goes on, and when the menu's
    shortest move is over the path left, it spends the rest of the path caudally."""
    pl = GreedyPlanner(_env(), PlannerSettings(stop_gain=1e9))
    done = _obs(covered=[(-0.14, 0.14)], points=(1, 1, 1, 1, 0))
    assert pl.predict(done)[0][3] != 1.0  # not the stop entry
    assert pl.predict(_obs(covered=[(-0.14, 0.14)]))[0][3] == 1.0  # all seen: stops
    env = _env(path_m=0.3 - 0.006)  # 6 mm left, the shortest move is 10 mm
    pl = GreedyPlanner(env)
    obs = _obs(probe_y=-0.05, covered=[(-0.14, 0.14)], points=(1, 1, 1, 1, 0))
    action = pl.predict(obs)[0]
    env.steps = 1
    for _ in range(3):  # the free fans first, once each
        if action[4] == 0.0:
            break
        action = pl.predict(obs)[0]
    assert action[3] != 1.0 and action[4] == 0.0
    assert action[1] * 0.04 == pytest.approx(-0.006, abs=1e-6)  # dy (m): the path left
    seen = GreedyPlanner(env, PlannerSettings(stop_gain=1e9))
    assert seen.predict(_obs(probe_y=-0.05, covered=[(-0.14, 0.14)]))[0][3] == 1.0
