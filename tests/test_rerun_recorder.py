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


def _episode(env, record: list | None = None):
    obs, info = env.reset(seed=5)
    out = [(obs, 0.0, info)]
    for a in env.unwrapped.scripted_actions("linear")[:STEPS]:
        obs, r, term, trunc, info = env.step(a)
        out.append((obs, r, info))
        if record is not None:
            log = env.unwrapped.step_frames
            record.append({k: getattr(log, k).copy() for k in
                           ("images", "T_world_probe", "force_n", "time_s")})
        if term or trunc:
            break
    return out


def _column(batches, name):
    return [v for b in batches for v in b.column(name).to_pylist()]


@pytest.mark.slow
def test_recorded_episode_loads_back_and_matches_the_episode(tmp_path):
    plain = _episode(gym.make("RoboUS/LumbarSweepOracle-v1"))
    path = tmp_path / "episode.rrd"
    env = RerunRecorder(gym.make("RoboUS/LumbarSweepOracle-v1"), path)
    frames: list[dict] = []
    recorded = _episode(env, frames)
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
    np.testing.assert_allclose(force, np.concatenate([f["force_n"] for f in frames]),
                               rtol=1e-12)
    assert _column(data["/force"], "frame") == list(range(n))
    t_ns = np.array([v.value if hasattr(v, "value") else v
                     for v in data["/force"][0].column("time").cast("int64").to_pylist()])
    np.testing.assert_allclose(t_ns[:len(frames[0]["time_s"])] * 1e-9, frames[0]["time_s"],
                               atol=1e-9)
    trans = np.array([v[0] for v in _column(data["/world/probe"], "Transform3D:translation")])
    truth = np.concatenate([f["T_world_probe"][:, :3, 3] for f in frames])
    np.testing.assert_allclose(trans, truth, atol=1e-6)  # float32 in the file
    images = _column(data["/bmode/image"], "Image:buffer")
    assert len(images) == n
    first = np.frombuffer(bytes(images[0][0]), np.uint8).reshape(frames[0]["images"][0].shape)
    assert np.array_equal(first, frames[0]["images"][0])
    assert len(_column(data["/world/image_plane"], "Mesh3D:vertex_texcoords")) == n
    # per step: rewards, the partial cloud and the completed surfaces
    assert len(_column(data["/reward/total"], "step")) == len(recorded) - 1
    np.testing.assert_allclose([v[0] for v in _column(data["/reward/total"],
                                                      "Scalars:scalars")],
                               [r for _, r, _ in recorded[1:]])
    assert "/world/partial" in data
    done = [lv for lv in LUMBAR if np.isfinite(recorded[-1][2]["levels"][lv]["cd"])]
    assert done and all(f"/world/completion/{lv}" in data for lv in done)
    for lv in LUMBAR:  # the true meshes, translucent
        alpha = _column(data[f"/world/truth/{lv}"], "Mesh3D:albedo_factor")[0][0]
        assert alpha & 0xFF < 255


def test_recorder_rejects_other_envs_and_bad_paths(tmp_path):
    with pytest.raises(ValueError, match="LumbarSweepEnv"):
        RerunRecorder(gym.make("CartPole-v1"), tmp_path / "x.rrd")
    with pytest.raises(ValueError, match="must end in .rrd"):
        RerunRecorder(gym.make("RoboUS/LumbarSweepOracle-v1"), tmp_path / "x.txt")
