"""Ray scale-out on a local 2-CPU cluster started inside the tests: evaluation episodes as
tasks (rows equal to the local run's, failures reported), PPO rollouts from env actors
(a killed actor is replaced, training keeps its step count and resumes on the cluster)."""

from __future__ import annotations

import csv
import json
from functools import partial

import numpy as np
import pytest

ray = pytest.importorskip("ray")

from agents import evaluate as ev  # noqa: E402
from agents.ray_eval import EvaluationError, evaluate_on_ray  # noqa: E402
from agents.ray_vec_env import RayVecEnv  # noqa: E402
from envs.world.patients import SyntheticPatients  # noqa: E402
from train import main as train_main  # noqa: E402

pytestmark = [pytest.mark.slow, pytest.mark.timeout(900)]

#: Small, fast env settings for the cluster tests.
SMALL = {"n_surface_points": 1024, "uncertainty_samples": 0, "max_steps": 4,
         "map_shape": (48, 36), "compound_spacing_m": 2e-3}


@pytest.fixture(scope="module")
def cluster():
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


def _rows(path):
    with open(path) as f:
        return [{k: v for k, v in r.items() if k not in ("wall_s",)} for r in csv.DictReader(f)]


def test_evaluation_on_ray_gives_the_local_rows(cluster, tmp_path):
    argv = ["--patients", "2", "--protocols", "linear", "--policy", "none", "--perception",
            "oracle", "--no-phantom", "--refine-patients", "0"]
    local = ev.main([*argv, "--out", str(tmp_path / "local")])
    on_ray = ev.main([*argv, "--ray", "auto", "--out", str(tmp_path / "ray")])
    got, want = _rows(tmp_path / "ray" / "agents.csv"), _rows(tmp_path / "local" / "agents.csv")
    assert len(want) == 2 * 3  # Linear, Linear+fan, the planner on 2 patients
    assert got == want
    assert on_ray["best_protocol"] == local["best_protocol"] == "linear"


def test_failed_episodes_are_retried_then_reported_by_patient_and_policy(cluster):
    source = SyntheticPatients([300_000])
    build = partial(ev.build_eval, source, "oracle", SMALL, ("linear",), None, False)
    with pytest.raises(EvaluationError) as err:
        evaluate_on_ray(build, ["seed-300000", "seed-nope"], ["linear"], progress=False)
    assert [(p, n) for p, n, _ in err.value.failures] == [("seed-nope", "linear")]
    assert "unknown patient" in str(err.value)


def test_training_on_ray_replaces_a_killed_actor_and_keeps_the_step_count(cluster, tmp_path,
                                                                         monkeypatch):
    """Two env actors; one is killed during a rollout: its episodes end there as
    truncated, Ray restarts it with fresh envs, and training reaches its step count; a
    resume from the checkpoint continues it."""
    step_wait, seen = RayVecEnv.step_wait, {"calls": 0, "after_kill": None}

    def killing_step_wait(self):
        seen["calls"] += 1
        if seen["calls"] == 3:
            ray.kill(self.workers[1], no_restart=False)
        out = step_wait(self)
        if self.restarts and seen["after_kill"] is None:
            seen["after_kill"] = out
        return out

    monkeypatch.setattr(RayVecEnv, "step_wait", killing_step_wait)
    out = tmp_path / "run"
    common = ["--ray", "auto", "--n-envs", "2", "--workers", "2", "--n-steps", "8",
              "--batch-size", "8", "--n-epochs", "1", "--eval-every", "100000",
              "--eval-patients", "1", "--eval-perception", "oracle", "--checkpoint-every",
              "16", "--no-final-eval", "--no-progress-bar", "--out", str(out)]
    assert train_main(["--total-timesteps", "32", *common]) == 0
    obs, rewards, dones, infos = seen["after_kill"]
    assert dones[1] and infos[1]["worker_restarted"] and infos[1]["TimeLimit.truncated"]
    assert set(infos[1]["terminal_observation"]) == {"maps", "vector"}
    assert np.isfinite(rewards).all() and "worker_restarted" not in infos[0]
    last = out / "checkpoints" / "last.zip"
    meta = json.loads(last.with_suffix(".json").read_text())
    assert meta["num_timesteps"] == 32  # the step count goes on through the restart
    # and a resume on the cluster continues from the checkpoint
    assert train_main(["--total-timesteps", "48", "--resume", str(last), *common]) == 0
    assert json.loads(last.with_suffix(".json").read_text())["num_timesteps"] == 48
    assert len(list(out.glob("monitor_*.monitor.csv"))) == 2
