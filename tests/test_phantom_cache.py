"""The on-disk phantom cache: loads equal builds, survives bad files, can be off."""

from __future__ import annotations

import numpy as np
import pytest

from envs.sweep.env import LumbarSweepEnv
from envs.world import phantom_cache
from envs.world.patients import SyntheticPatients, clear_cache

SEED = 4


@pytest.fixture
def cache_root(tmp_path, monkeypatch):
    monkeypatch.setenv("ROBOUS_CACHE", str(tmp_path))
    monkeypatch.delenv("ROBOUS_PHANTOM_CACHE", raising=False)
    clear_cache()
    yield tmp_path
    clear_cache()


def _files(root):
    return sorted(root.rglob("*.pkl.z"))


def _same_phantom(a, b) -> None:
    assert np.array_equal(a.labels, b.labels)
    assert np.array_equal(a.origin_m, b.origin_m) and a.spacing_m == b.spacing_m
    assert np.array_equal(a.back_surface.vertices, b.back_surface.vertices)
    assert sorted(a.spine.meshes) == sorted(b.spine.meshes)
    for n, m in a.spine.meshes.items():
        assert np.array_equal(m.vertices, b.spine.meshes[n].vertices), n
        assert np.array_equal(m.faces, b.spine.meshes[n].faces), n
    for k, v in a.spine.landmarks.items():
        assert np.array_equal(v, b.spine.landmarks[k]), k


def test_a_loaded_phantom_equals_the_build_and_is_read_not_rebuilt(cache_root):
    src = SyntheticPatients([SEED], population="varied")
    built = src.get(src.keys()[0]).phantom
    (path,) = _files(cache_root)
    clear_cache()
    calls = []
    loaded = phantom_cache.cached_phantom(("synthetic", SEED, *src._cache_id()),
                                          lambda: calls.append(1))
    assert not calls, "the phantom was rebuilt although its file exists"
    _same_phantom(built, loaded)
    assert path == phantom_cache.path_for(("synthetic", SEED, *src._cache_id()))


def test_an_episode_from_a_cached_phantom_is_bit_identical(cache_root, monkeypatch):
    def episode():
        env = LumbarSweepEnv(patients=SyntheticPatients([SEED]), perception="oracle")
        obs, _ = env.reset(seed=0)
        out = [obs]
        for a in env.scripted_actions("linear")[:3]:
            obs, r, *_ = env.step(a)
            out.append({**obs, "reward": np.float64(r)})
        env.close()
        return out

    monkeypatch.setenv("ROBOUS_PHANTOM_CACHE", "0")
    fresh = episode()
    assert not _files(cache_root)
    monkeypatch.setenv("ROBOUS_PHANTOM_CACHE", "1")
    clear_cache()
    episode()  # builds and stores
    clear_cache()
    cached = episode()  # loads
    assert len(_files(cache_root)) == 1
    for a, b in zip(fresh, cached, strict=True):
        assert a.keys() == b.keys()
        for k in a:
            assert np.array_equal(a[k], b[k]), k


def test_an_unreadable_file_is_rebuilt_and_replaced(cache_root):
    parts = ("test", 1)
    path = phantom_cache.path_for(parts)
    path.parent.mkdir(parents=True)
    path.write_bytes(b"not a phantom")
    assert phantom_cache.cached_phantom(parts, lambda: {"rebuilt": 1}) == {"rebuilt": 1}
    assert phantom_cache.cached_phantom(parts, lambda: {"rebuilt": 2}) == {"rebuilt": 1}
    assert not list(path.parent.glob("*.tmp"))


def test_the_fingerprint_follows_the_source(tmp_path):
    (tmp_path / "pkg").mkdir()
    src = tmp_path / "pkg" / "a.py"
    src.write_text("x = 1\n")
    before = phantom_cache.source_fingerprint(tmp_path, ("pkg",), ("numpy",))
    assert before == phantom_cache.source_fingerprint(tmp_path, ("pkg",), ("numpy",))
    src.write_text("x = 2\n")
    assert phantom_cache.source_fingerprint(tmp_path, ("pkg",), ("numpy",)) != before


def test_stale_fingerprint_folders_are_pruned(cache_root):
    import os

    folder = phantom_cache.path_for(("x",)).parent
    stale = folder.parent / "0123456789abcdef"
    stale.mkdir(parents=True)
    (stale / "a.pkl.z").write_bytes(b"")
    t = os.path.getmtime(stale) - phantom_cache.STALE_AFTER_S - 10
    os.utime(stale, (t, t))
    phantom_cache.cached_phantom(("x",), lambda: 1)
    assert not stale.exists() and folder.exists()
