"""Every package imports, the CLI answers --help, the shared contracts hold."""

from __future__ import annotations

import importlib
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from benchmarks._common import env_var, median_time, write_report
from envs.core import labels
from envs.core.io import WeightsError, atomic_path, load_weights, save_weights, write_npz_atomic
from envs.world.phantom import Phantom

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.parametrize("name", ["envs", "agents", "perception", "completion", "train",
                                  "envs.core.labels", "envs.world.phantom", "envs.world.anatomy",
                                  "envs.core.io", "benchmarks._common"])
def test_imports(name):
    importlib.import_module(name)


@pytest.mark.slow  # runs train.py in a subprocess
def test_train_help():
    out = subprocess.run([sys.executable, str(ROOT / "train.py"), "--help"],
                         capture_output=True, text=True, check=True, cwd=ROOT)
    assert "--total-timesteps" in out.stdout and "--resume" in out.stdout


@pytest.mark.slow  # runs train.py in a subprocess
def test_train_rejects_bad_flags():
    out = subprocess.run([sys.executable, str(ROOT / "train.py"), "--perception", "psychic"],
                         capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 2 and "'psychic'" in out.stderr


def test_label_table_is_verse_compatible():
    assert [labels.LEVEL_LABELS[f"L{k}"] for k in range(1, 6)] == [20, 21, 22, 23, 24]
    assert labels.LEVEL_LABELS["S"] == 26 and labels.LEVEL_LABELS["T12"] == 19
    assert labels.is_bone(22) and not labels.is_bone(labels.MUSCLE)
    assert len(set(labels.NAMES)) == len(labels.NAMES)


def test_phantom_geometry_roundtrip():
    vol = np.zeros((4, 5, 6), np.uint8)
    vol[1, 2, 3] = 22
    ph = Phantom(vol, 0.001, (0.1, -0.2, 0.0))
    p = ph.index_to_world([1, 2, 3])
    np.testing.assert_allclose(ph.world_to_index(p), [1, 2, 3])
    assert ph.label_at(p) == 22
    assert ph.label_at(np.array([10.0, 0, 0])) == 0  # outside -> AIR
    np.testing.assert_allclose(ph.extent_m[1], [0.103, -0.196, 0.005])


@pytest.mark.parametrize("kwargs, match", [
    ({"labels": np.zeros((2, 2)), "spacing_m": 0.001, "origin_m": (0, 0, 0)}, "3-D"),
    ({"labels": np.zeros((2, 2, 2), float), "spacing_m": 0.001, "origin_m": (0, 0, 0)}, "integer"),
    ({"labels": np.zeros((2, 2, 2), int), "spacing_m": 0.0, "origin_m": (0, 0, 0)}, "spacing_m"),
    ({"labels": np.zeros((2, 2, 2), int), "spacing_m": 0.001, "origin_m": (0, np.nan, 0)},
     "origin_m"),
])
def test_phantom_rejects_bad_input(kwargs, match):
    with pytest.raises(ValueError, match=match):
        Phantom(**kwargs)


def test_benchmark_report(tmp_path):
    t = median_time(lambda: sum(range(1000)), repeats=3)
    path = write_report("unit", {"t_s": t}, tmp_path)
    rep = json.loads(path.read_text())
    assert rep["figures"]["t_s"] == t and rep["machine"]["cpu_count"] >= 1
    assert rep["machine"]["torch"] and rep["machine"]["mujoco"]
    assert not list(tmp_path.glob("*.tmp"))


def test_atomic_write_leaves_nothing_on_failure(tmp_path):
    target = tmp_path / "x.bin"
    with pytest.raises(RuntimeError), atomic_path(target) as tmp:
        tmp.write_bytes(b"half")
        raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []


def test_npz_write_round_trips_and_leaves_no_temporary_file(tmp_path):
    a, names = np.arange(12.0).reshape(3, 4), np.array(["p0", "p1"])
    write_npz_atomic(tmp_path / "d.npz", a=a, names=names)
    with np.load(tmp_path / "d.npz") as f:
        np.testing.assert_array_equal(f["a"], a)
        assert list(f["names"]) == ["p0", "p1"]
    assert [p.name for p in tmp_path.iterdir()] == ["d.npz"]


def test_weights_errors_name_file_and_command(tmp_path):
    missing = tmp_path / "nope.pt"
    with pytest.raises(WeightsError, match="nope.pt.*python -m x.train"):
        load_weights(missing, "python -m x.train")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(WeightsError, match="corrupt.*python -m x.train"):
        load_weights(bad, "python -m x.train")
    good = tmp_path / "good.pt"
    save_weights({"w": [1, 2]}, good)
    assert load_weights(good, "cmd") == {"w": [1, 2]}


def test_env_var_sets_and_restores(monkeypatch):
    monkeypatch.delenv("ROBOUS_TEST_VAR", raising=False)
    with env_var("ROBOUS_TEST_VAR", "a"):
        assert os.environ["ROBOUS_TEST_VAR"] == "a"
    assert "ROBOUS_TEST_VAR" not in os.environ
    monkeypatch.setenv("ROBOUS_TEST_VAR", "before")
    with pytest.raises(RuntimeError), env_var("ROBOUS_TEST_VAR", "b"):
        assert os.environ["ROBOUS_TEST_VAR"] == "b"
        raise RuntimeError("the block fails")
    assert os.environ["ROBOUS_TEST_VAR"] == "before"
