"""Agents: rollout rows, evaluation tables and statistics, the features extractor, and
PPO training with resume through train.py."""

from __future__ import annotations

import csv
import json
from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces
from scipy.stats import wilcoxon
from stable_baselines3 import PPO

import train
from agents import evaluate as ev
from agents.features import SweepFeatures
from agents.rollout import summarise
from agents.scripted import FanFirst
from agents.segments import (
    MENU,
    MOVES_ONLY,
    MenuPolicy,
    SegmentActions,
    menu_actions,
    menu_for,
)
from agents.training import init_policy, train_seeds, worker_seeds
from envs.core.labels import LUMBAR
from envs.sweep.maps import CHANNELS
from envs.sweep.observation import VECTOR_FIELDS, final_figures
from envs.world.patients import CACHE_SIZE
from train import parse_config


def _info(cds, path=0.1):
    nan = float("nan")
    levels = {}
    for lv, cd in zip(LUMBAR, cds, strict=True):
        seen = cd is not None
        levels[lv] = {"seen": seen, "cd": nan if not seen else cd,
                      "emd": nan if not seen else cd / 100, "f1": nan if not seen else 0.2}
    final = {**final_figures(levels), "path_m": path, "scan_time_s": 3.0, "frames": 10,
             "steps": 2, "quality": 0.1, "end_reason": np.array("stop"), "force_max_n": 5.5,
             "return": 0.05}
    return {"patient": np.array("seed-1"), "start_offset": 1, "levels": levels, "final": final}


def test_summarise_counts_unseen_levels_at_the_worst_seen_value():
    row = summarise(_info([10.0, 20.0, None, 30.0, None]))
    assert row["levels_unseen"] == 2
    assert row["cd"] == pytest.approx(np.mean([10, 20, 30, 30, 30]))
    assert row["emd"] == pytest.approx(np.mean([10, 20, 30, 30, 30]) / 100)
    assert row["f1"] == pytest.approx(0.2 * 3 / 5)
    assert row["cd_L3"] is None and row["cd_L4"] == 30.0
    assert row["end_reason"] == "stop" and row["patient"] == "seed-1"
    assert row["start_offset"] == 1
    none = summarise(_info([None] * 5))
    assert np.isnan(none["cd"]) and none["f1"] == 0.0 and none["levels_unseen"] == 5


def _rows(a_cds, b_cds):
    return ([{"policy": "a", "patient": f"p{i}", "cd": v} for i, v in enumerate(a_cds)]
            + [{"policy": "b", "patient": f"p{i}", "cd": v} for i, v in enumerate(b_cds)])


def test_per_level_check_flags_a_level_over_ten_percent_worse():
    rows = []
    for i in range(4):
        base = {f"cd_{lv}": 10.0 for lv in LUMBAR}
        rows.append({"policy": "ppo", "patient": f"p{i}", **base, "cd_L5": 12.0, "cd_L1": 9.0})
        rows.append({"policy": "linear", "patient": f"p{i}", **base, "cd_L1": 20.0})
        rows.append({"policy": "planner", "patient": f"p{i}", **base, "cd_L1": 8.0})
    report: dict = {}
    md = "\n".join(ev.per_level_check(rows, ["linear", "planner"], report))
    assert report["per_level"]["L1"]["best"] == "planner"
    assert report["per_level"]["L1"]["relative"] == pytest.approx(9.0 / 8.0 - 1)
    assert report["per_level"]["L5"]["relative"] == pytest.approx(0.2)
    assert md.count("(> 10 % worse)") == 2  # L1 (+12.5 %) and L5 (+20 %)


def test_ppo_sections_report_each_learned_policy_against_the_baselines_only():
    rows = []
    for i in range(6):
        base = {f"cd_{lv}": 10.0 for lv in LUMBAR}
        for pol, cd in (("linear", 20.0 + i), ("linear_fan", 10.0 + i), ("planner", 12.0 + i),
                        ("ppo", 11.0 + i), ("ppo_reserve", 9.0 + i)):
            rows.append({"policy": pol, "patient": f"p{i}", "cd": cd, "path_m": 0.16,
                         **base, "cd_L5": cd})
    policies = dict.fromkeys(["linear", "ppo", "ppo_reserve", "linear_fan", "planner"])
    report: dict = {}
    md = "\n".join(ev._ppo_sections(rows, policies, "linear", report))
    assert report["per_level"]["L5"]["best"] == "linear_fan"  # not PPO+reserve
    assert report["per_level_ppo_reserve"]["L5"]["best"] == "linear_fan"
    assert report["ppo_reserve_vs_linear_fan_cd"]["mean_a"] == pytest.approx(11.5)
    assert report["ppo_vs_linear_fan_cd"]["mean_a"] == pytest.approx(13.5)
    assert report["hindsight_best"]["best_single"] == "linear_fan"
    assert "### PPO+reserve against Linear with a fan first" in md


def test_hindsight_best_takes_each_patients_lowest_baseline():
    rows = _rows([10.0, 30.0, 20.0], [20.0, 10.0, 20.0])
    rows.append({"policy": "a", "patient": "p3", "cd": 1.0})  # b did not run p3: left out
    rows.append({"policy": "b", "patient": "p4", "cd": float("nan")})
    h = ev.hindsight_best(rows, ["a", "b"])
    assert h["n"] == 3 and h["mean_cd"] == pytest.approx(40.0 / 3.0)
    assert h["best_single"] in ("a", "b") and h["best_single_cd"] == pytest.approx(50.0 / 3.0)
    assert h["relative"] == pytest.approx(40.0 / 50.0 - 1.0)
    assert ev.hindsight_best([], ["a"]) == {"n": 0}


def test_paired_test_matches_scipy_and_the_means():
    rng = np.random.default_rng(0)
    b = rng.uniform(10, 20, 12)
    a = b * rng.uniform(0.6, 0.95, 12)
    t = ev.paired_test(_rows(a, b), "a", "b")
    assert t["n"] == 12
    assert t["relative_change"] == pytest.approx(a.mean() / b.mean() - 1)
    assert t["p_value"] == pytest.approx(wilcoxon(a, b, alternative="less").pvalue)
    assert t["p_value"] < 0.01
    assert ev.paired_test(_rows(b, a), "a", "b")["p_value"] > 0.5


def test_metric_table_bolds_the_best_and_skips_missing_values():
    rows = []
    for pol, scale in (("linear", 1.0), ("zigzag", 2.0)):
        for i in range(3):
            r = summarise(_info([scale * (10 + i)] * 4 + [None]))
            r.update(policy=pol, patient=f"p{i}")
            rows.append(r)
    md = ev.metric_table(rows, ("linear", "zigzag"), "t")
    l2 = next(line for line in md.splitlines() if line.startswith("| L2"))
    assert "**11.00**" in l2 and "22.00" in l2
    assert "| L5 | - | - |" in md
    assert ev.best_protocol(rows, ("linear", "zigzag")) == "linear"


def test_bad_protocol_and_missing_checkpoint_get_clear_errors(tmp_path, capsys):
    with pytest.raises(ValueError, match="unknown protocol 'spiral'"):
        ev.check_protocols(["linear", "spiral"])
    with pytest.raises(FileNotFoundError, match="no PPO checkpoint at"):
        ev.load_policy(tmp_path / "nope.zip")
    with pytest.raises(SystemExit) as exc:
        ev.main(["--protocols", "linear,spiral", "--out", str(tmp_path)])
    assert exc.value.code == 2 and "spiral" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        ev.main(["--policy", str(tmp_path / "missing.zip"), "--out", str(tmp_path)])
    assert "no PPO checkpoint" in capsys.readouterr().err


def test_train_config_rejects_bad_values(tmp_path, capsys):
    for argv, msg in ((["--resume", str(tmp_path / "x.zip")], "no checkpoint"),
                      (["--start-protocol", "spiral"], "start-protocol"),
                      (["--n-envs", "0"], "n-envs"),
                      (["--perception", "magic"], "perception")):
        with pytest.raises(SystemExit):
            parse_config(argv)
        assert msg in capsys.readouterr().err
    cfg = parse_config(["--total-timesteps", "100", "--no-progress-bar"])
    assert cfg.total_timesteps == 100 and not cfg.progress_bar
    assert cfg.argv == ("--total-timesteps", "100", "--no-progress-bar")


def test_features_extractor_fits_the_env_observation(one_torch_thread):
    space = spaces.Dict({"maps": spaces.Box(0, 255, (len(CHANNELS), 96, 48), np.uint8),
                         "vector": spaces.Box(-1, 1, (len(VECTOR_FIELDS),), np.float32)})
    f = SweepFeatures(space)
    out = f({"maps": torch.rand(3, len(CHANNELS), 96, 48),
             "vector": torch.rand(3, len(VECTOR_FIELDS))})
    assert out.shape == (3, f.features_dim) and torch.isfinite(out).all()
    with pytest.raises(ValueError, match="'maps' and 'vector'"):
        SweepFeatures(spaces.Dict({"maps": space["maps"]}))


def test_worker_seeds_are_disjoint_and_fit_the_cache():
    parts = worker_seeds(2)
    assert not set(parts[0]) & set(parts[1])
    assert all(0 < len(p) <= CACHE_SIZE for p in parts)
    with pytest.raises(ValueError, match="n_envs"):
        worker_seeds(100)
    # many training patients: every seed goes to one worker, none twice
    cfg = SimpleNamespace(train_patients=300)
    seeds = train_seeds(cfg)
    assert seeds[0] == 2000 and len(seeds) == 300
    parts = worker_seeds(2, seeds, None)
    assert sorted(parts[0] + parts[1]) == list(seeds)
    with pytest.raises(ValueError, match="train-patients"):
        train_seeds(SimpleNamespace(train_patients=0))


def test_init_policy_names_a_policy_of_other_spaces(tmp_path):
    saved = tmp_path / "cartpole.zip"
    PPO("MlpPolicy", "CartPole-v1", n_steps=8, batch_size=8, device="cpu").save(saved)
    same = PPO("MlpPolicy", "CartPole-v1", n_steps=8, batch_size=8, device="cpu", seed=1)
    init_policy(same, saved)
    src = PPO.load(saved, device="cpu").policy.state_dict()
    assert all(torch.equal(v, same.policy.state_dict()[k]) for k, v in src.items())
    other = PPO("MlpPolicy", "Pendulum-v1", n_steps=8, batch_size=8, device="cpu")
    with pytest.raises(ValueError, match="observation space"):
        init_policy(other, saved)


@pytest.mark.slow
def test_train_then_resume_continues_the_step_count(tmp_path, one_torch_thread):
    """A short oracle run, a resume from its last checkpoint to twice the steps, and a
    new run from its weights (--init)."""
    out = tmp_path / "run"
    common = ["--n-envs", "1", "--n-steps", "8", "--batch-size", "8", "--n-epochs", "1",
              "--eval-every", "100", "--eval-patients", "1", "--eval-perception", "oracle",
              "--checkpoint-every", "8", "--no-progress-bar", "--no-final-eval",
              "--out", str(out)]
    assert train.main(["--total-timesteps", "8", *common]) == 0
    last = out / "checkpoints" / "last.zip"
    assert json.loads(last.with_suffix(".json").read_text())["num_timesteps"] == 8
    # the resume keeps the checkpoint's action set whatever --actions says
    assert train.main(["--total-timesteps", "16", "--resume", str(last), "--actions", "box",
                       *common]) == 0
    meta = json.loads(last.with_suffix(".json").read_text())
    assert meta["num_timesteps"] == 16 and meta["actions"] == "menu"
    assert meta["reserve"] is False
    assert len(list(out.glob("monitor_*.monitor.csv"))) == 2
    assert (out / "best.zip").is_file() and (out / "curve.png").is_file()
    assert len((out / "eval.csv").read_text().splitlines()) >= 3  # header, start, end
    # one throughput row per (re)start, the second starting where the first stopped
    rows = list(csv.DictReader((out / "throughput.csv").open()))
    assert [(int(r["start_step"]), int(r["env_steps"])) for r in rows] == [(0, 8), (8, 8)]
    assert all(float(r["env_steps_per_s"]) > 0 for r in rows)
    # --init: a new run (its own step count) that starts from the checkpoint's weights;
    # at a learning rate of 1e-12 its policy stays the checkpoint's
    other = tmp_path / "init"
    assert train.main(["--total-timesteps", "8", "--init", str(last), "--learning-rate",
                       "1e-12", *common[:-1], str(other)]) == 0
    again = other / "checkpoints" / "last.zip"
    meta = json.loads(again.with_suffix(".json").read_text())
    assert meta["num_timesteps"] == 8 and meta["config"]["init"] == str(last)
    a, b = (PPO.load(f, device="cpu").policy.state_dict() for f in (last, again))
    assert all(torch.allclose(a[k], b[k], atol=1e-6) for k in a)
    with pytest.raises(SystemExit):
        train.main(["--init", str(last), "--resume", str(last), *common])
    with pytest.raises(SystemExit):
        train.main(["--init", str(tmp_path / "none.zip"), *common])


@pytest.mark.slow
def test_evaluate_cli_writes_tables_for_the_protocols(tmp_path, one_torch_thread):
    out = tmp_path / "eval"
    report = ev.main(["--policy", "none", "--protocols", "linear,u_shape", "--patients", "1",
                      "--patient-seed0", "280000", "--perception", "oracle", "--no-phantom",
                      "--refine-patients", "0", "--out", str(out)])
    assert report["best_protocol"] in ("linear", "u_shape")
    for name in ("agents.md", "agents.csv", "agents.png", "agents.json"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0
    md = (out / "agents.md").read_text()
    assert "| L3 |" in md and "Linear" in md and "U-shape" in md and "PPO" not in md
    assert "Linear+fan" in md and "Planner" in md
    rows = {r["policy"]: r for r in csv.DictReader((out / "agents.csv").open())}
    assert set(rows) == {"linear", "u_shape", "linear_fan", "planner"}
    assert {r["patient"] for r in rows.values()} == {"seed-280000"}
    # without a policy's settings the budget is the env's default path (1 m)
    assert 0.0 < float(rows["planner"]["path_m"]) <= 1.0 + 0.012
    # the fan reference is Linear with a cranial fan first: more frames, same budget
    lin, fan = rows["linear"], rows["linear_fan"]
    assert int(fan["frames"]) > int(lin["frames"]) and int(fan["steps"]) == int(lin["steps"])
    assert float(fan["path_m"]) <= float(lin["path_m"]) + 0.012


def test_fan_first_rejects_bad_input():
    class Env:
        unwrapped = None

    with pytest.raises(ValueError, match="protocol"):
        FanFirst(Env(), "spiral")
    with pytest.raises(ValueError, match="tilt"):
        FanFirst(Env(), "linear", tilt=0.0)


def test_segment_menu_maps_indices_to_env_actions():
    table = menu_actions(0.04, np.deg2rad(30.0))
    assert table.shape == (len(MENU) + 1, 5)
    np.testing.assert_allclose(table[0], [0, -1, -1, -1, 0])      # 40 mm caudal, transverse
    np.testing.assert_allclose(table[3], [0, 0.25, -1, -1, 0])    # 10 mm cranial
    np.testing.assert_allclose(table[5], [0, -1, -1, -1, 1])      # fan 30 deg cranial, 40 mm
    np.testing.assert_allclose(table[6], [0, 0, -1, -1, -1])      # fan 30 deg caudal
    np.testing.assert_allclose(table[-1], [0, 0, 0, 1, 0])        # stop
    np.testing.assert_allclose(menu_actions(0.04, np.deg2rad(60.0))[5, 4], 0.5)
    assert (np.abs(table) <= 1).all()
    with pytest.raises(ValueError, match="exceeds max_step_m"):
        menu_actions(0.01)
    with pytest.raises(ValueError, match="exceeds max_tilt_rad"):
        menu_actions(0.04, np.deg2rad(20.0))
    with pytest.raises(ValueError, match="orientation"):
        menu_actions(0.04, menu=[(0.0, 0.01, "oblique", 0.0)])
    assert menu_for(len(MENU) + 1) == MENU and menu_for(6) == MOVES_ONLY
    with pytest.raises(ValueError, match="no segment menu has 3 actions"):
        menu_for(3)

    class StubEnv(gym.Env):  # what the wrapper reads of a LumbarSweepEnv
        max_step_m = 0.04
        max_tilt_rad = float(np.deg2rad(30.0))
        action_space = spaces.Box(-1, 1, (5,), np.float32)
        observation_space = spaces.Box(0, 1, (1,))

    w = SegmentActions(StubEnv())
    assert w.action_space == spaces.Discrete(len(MENU) + 1)
    np.testing.assert_allclose(w.action(np.int64(1)), table[1])
    with pytest.raises(ValueError, match="menu action"):
        w.action(len(MENU) + 1)

    class Fixed:
        def __init__(self, n):
            self.action_space = spaces.Discrete(n)

        def predict(self, obs, deterministic=True):
            return np.int64(5), None

    action, _ = MenuPolicy(Fixed(len(MENU) + 1), 0.04).predict({})
    np.testing.assert_allclose(action, table[5])
    action, _ = MenuPolicy(Fixed(6), 0.04).predict({})     # a policy from before the fan
    np.testing.assert_allclose(action, table[-1])            # index 5 was its stop


def test_seeds_compare_reads_an_evaluation_table_and_pools_the_gains(tmp_path):
    from agents import seeds

    base = []
    for i in range(6):
        base += [{"patient": f"seed-{300000 + i}", "policy": "linear", "cd": 10.0 + i},
                 {"patient": f"seed-{300000 + i}", "policy": "linear_fan", "cd": 8.0 + i},
                 {"patient": f"seed-{300000 + i}", "policy": "ppo", "cd": 1.0},
                 {"patient": f"seed-{300000 + i}", "policy": "ppo_reserve", "cd": 0.5}]
    ev.write_csv([{**r, "end_reason": "stop", "cd_L1": ""} for r in base],
                 tmp_path / "agents.csv")
    rows = seeds.read_rows(tmp_path / "agents.csv")
    assert rows[0]["cd"] == 10.0 and np.isnan(rows[0]["cd_L1"]) and rows[0]["end_reason"] == "stop"
    pol = {f"ppo_{k}": [{"patient": f"seed-{300000 + i}", "cd": (8.0 + i) * f}
                        for i in range(6)] for k, f in enumerate((0.9, 0.8))}
    rep = seeds.compare(pol, rows)
    # the learned policies of the table are not baselines
    assert rep["best_baseline"] == "linear_fan" and rep["baselines"] == ["linear", "linear_fan"]
    assert rep["policies"]["ppo_0"]["vs_best"]["relative_change"] == pytest.approx(-0.1)
    assert rep["gain_mean"] == pytest.approx(-0.15)
    assert rep["gain_sd"] == pytest.approx(np.std([-0.1, -0.2], ddof=1))
    with pytest.raises(ValueError, match="no evaluation table"):
        seeds.read_rows(tmp_path / "missing.csv")


def test_seeds_take_the_baseline_runs_first_patient_seed(tmp_path, capsys):
    from agents import seeds

    run = tmp_path / "val"
    rows = [{"patient": f"varied-{280000 + i}", "policy": "linear", "cd": 5.0, "end_reason": "stop"}
            for i in (0, 1)]
    ev.write_csv(rows, run / "agents.csv")
    (run / "config.toml").write_text('patients = 2\npatient_seed0 = 280001\n'
                                     'population = "varied"\n')
    with pytest.raises(SystemExit):  # 280000-280001 in the table, 280001-280002 configured
        seeds.main(["--policies", str(ev.POLICY_FILE), "--baselines", str(run),
                    "--out", str(tmp_path / "out")])
    assert "evaluation patients 280001.." in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_seeds_read_a_runs_validation_curve(tmp_path):
    from agents import seeds

    run = tmp_path / "run"
    run.mkdir()
    (run / "eval.csv").write_text("timesteps,cd,quality\n2,20.5,0.1\n2050,7.5,0.6\n")
    c = seeds.read_curve(run / "best.zip")
    assert c["timesteps"].tolist() == [2.0, 2050.0] and c["cd"][1] == 7.5
    assert seeds.read_curve(tmp_path / "elsewhere" / "best.zip") is None
    seeds.curves_figure({"ppo_0": c}, tmp_path / "curves.png")
    assert (tmp_path / "curves.png").stat().st_size > 1000
