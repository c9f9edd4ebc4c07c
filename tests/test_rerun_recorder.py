"""RerunRecorder: an env episode recorded to .rrd and loaded back with rerun's own
readers; recording changes nothing the episode computes."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import envs  # noqa: F401  (registers the ids)
from envs.core.labels import LUMBAR
from envs.render.rerun_log import read_rrd, verify_rrd
from envs.sweep.rerun_recorder import RerunRecorder

pytest.importorskip("rerun")
STEPS = 3


def _episode(env, record: list | None = None, seed: int = 5):
    """Linear until the episode ends (the TimeLimit of STEPS truncates it)."""
    obs, info = env.reset(seed=seed)
    out = [(obs, 0.0, info)]
    for a in env.unwrapped.scripted_actions("linear"):
        before = dict(env.unwrapped.estimate.levels)
        obs, r, term, trunc, info = env.step(a)
        out.append((obs, r, info))
        if record is not None:
            log = env.unwrapped.step_frames
            record.append({**{k: getattr(log, k).copy() for k in
                              ("images", "T_world_probe", "force_n", "time_s")},
                           "new_levels": [lv for lv, e in env.unwrapped.estimate.levels.items()
                                          if before.get(lv) is not e]})
        if term or trunc:
            break
    return out


def _make():
    return gym.make("RoboUS/LumbarSweepOracle-v1", max_episode_steps=STEPS)


def _column(batches, name):
    """``name``'s values over the batches that have it (a Clear has other columns)."""
    return [v for b in batches if name in b.schema.names for v in b.column(name).to_pylist()]


@pytest.mark.slow
def test_recorded_episode_loads_back_and_matches_the_episode(tmp_path):
    plain = _episode(_make())
    path = tmp_path / "episode.rrd"
    env = RerunRecorder(_make(), path)
    frames: list[dict] = []
    recorded = _episode(env, frames)
    second: list[dict] = []
    _episode(env, second, seed=6)  # a second episode in the same recording
    env.close()
    assert path.is_file() and not list(tmp_path.glob(".*.tmp"))
    # the recording changes nothing the episode computes
    assert len(plain) == len(recorded)
    for (o1, r1, _), (o2, r2, _) in zip(plain, recorded, strict=True):
        assert r1 == r2 and all(np.array_equal(o1[k], o2[k]) for k in o1)

    verify_rrd(path)  # rerun's own CLI reads it
    data = read_rrd(path)
    n = sum(len(f["time_s"]) for f in frames)
    assert n > 20
    force = np.array([v[0] for v in _column(data["/force"], "Scalars:scalars")])
    assert recorded[-1][2]["final"]["steps"] == STEPS  # the episode ran to its end
    np.testing.assert_allclose(force[:n], np.concatenate([f["force_n"] for f in frames]),
                               rtol=1e-12)
    n2 = sum(len(f["time_s"]) for f in second)
    assert _column(data["/force"], "frame") == list(range(n + n2))
    # each frame on the step that acquired it
    assert _column(data["/force"], "step")[:n] == [
        k + 1 for k, f in enumerate(frames) for _ in range(len(f["time_s"]))]
    # the second episode's time goes on after the first's
    # (over every chunk of the column, in frame order: how rerun batches and orders the
    # rows is its own affair)
    chunks = [b for b in data["/force"] if "time" in b.schema.names]
    order = np.argsort([v for b in chunks for v in b.column("frame").to_pylist()])
    t_all = np.array([v for b in chunks
                      for v in b.column("time").cast("int64").to_pylist()])[order] * 1e-9
    # (non-decreasing: a step's last frame and the next step's first, or an episode's
    # last and the next one's first, can share an instant)
    assert np.all(np.diff(t_all) >= 0) and t_all[-1] > t_all[n - 1] > t_all[0]
    # every new estimate of a level is drawn at the step that made it, the last included
    for k, f in enumerate(frames):
        for lv in f["new_levels"]:
            assert k + 1 in _column(data[f"/world/completion_mesh/{lv}"], "step"), (lv, k)
    assert frames[-1]["new_levels"]  # the truncated last step completed levels again
    np.testing.assert_allclose(t_all[:len(frames[0]["time_s"])], frames[0]["time_s"],
                               atol=1e-9)
    trans = np.array([v[0] for v in _column(data["/world/probe"], "Transform3D:translation")])
    truth = np.concatenate([f["T_world_probe"][:, :3, 3] for f in frames])
    np.testing.assert_allclose(trans[:n], truth, atol=1e-6)  # float32 in the file
    images = _column(data["/bmode/image"], "Image:buffer")
    assert len(images) == n + n2
    first = np.frombuffer(bytes(images[0][0]), np.uint8).reshape(frames[0]["images"][0].shape)
    assert np.array_equal(first, frames[0]["images"][0])
    assert len(_column(data["/world/image_plane"], "Mesh3D:vertex_texcoords")) == n + n2
    # per step: rewards, the partial cloud and the completed surfaces
    assert _column(data["/reward/total"], "step")[:STEPS] == list(range(1, STEPS + 1))
    np.testing.assert_allclose([v[0] for v in _column(data["/reward/total"],
                                                      "Scalars:scalars")][:STEPS],
                               [r for _, r, _ in recorded[1:]])
    assert "/world/partial" in data
    done = [lv for lv in LUMBAR if np.isfinite(recorded[-1][2]["levels"][lv]["cd"])]
    assert done and all(f"/world/completion_mesh/{lv}" in data for lv in done)
    # the second episode starts by clearing the first patient's shapes, at its step 1
    clears = [b for b in data["/world/partial"] if "Clear:is_recursive" in b.schema.names]
    assert [v for b in clears for v in b.column("step").to_pylist()] == [1, STEPS + 1]
    for lv in LUMBAR:  # the true meshes, translucent
        alpha = _column(data[f"/world/truth/{lv}"], "Mesh3D:albedo_factor")[0][0]
        assert alpha & 0xFF < 255


def test_recorder_rejects_other_envs_and_bad_paths(tmp_path):
    with pytest.raises(ValueError, match="LumbarSweepEnv"):
        RerunRecorder(gym.make("CartPole-v1"), tmp_path / "x.rrd")
    with pytest.raises(ValueError, match="must end in .rrd"):
        RerunRecorder(gym.make("RoboUS/LumbarSweepOracle-v1"), tmp_path / "x.txt")
