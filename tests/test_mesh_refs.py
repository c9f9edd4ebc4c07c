"""Meshes freed by reference counting (envs.core.mesh_refs): a dropped patient's
meshes go at once, not at the next full garbage collection."""

import copy
import gc
import pickle
import weakref
from contextlib import contextmanager

import numpy as np
import pytest
import trimesh

from envs.core.mesh_refs import weak_helpers
from envs.world.anatomy import sample_spine
from envs.world.patients import build_patient
from envs.world.phantom import Phantom


@contextmanager
def no_cyclic_gc():
    was = gc.isenabled()
    gc.collect()
    gc.disable()
    try:
        yield
    finally:
        if was:
            gc.enable()


def _hits(mesh):
    loc, _, _ = mesh.ray.intersects_location(np.array([[0.0, 0.0, 5.0]]),
                                              np.array([[0.0, 0.0, -1.0]]))
    return np.sort(loc[:, 2])


def test_a_plain_trimesh_is_a_cycle_and_weak_helpers_breaks_it():
    with no_cyclic_gc():
        plain = trimesh.creation.icosphere()
        _hits(plain)
        ref = weakref.ref(plain)
        del plain
        assert ref() is not None  # trimesh's helpers hold it: only the collector frees it
        fixed = weak_helpers(trimesh.creation.icosphere())
        _hits(fixed)
        fixed.nearest.on_surface(np.full((1, 3), 0.1))
        ref2 = weakref.ref(fixed)
        del fixed
        assert ref2() is None


def test_the_helpers_still_work_and_see_edits():
    mesh = weak_helpers(trimesh.creation.icosphere())
    assert weak_helpers(mesh) is mesh  # idempotent
    np.testing.assert_allclose(_hits(mesh), [-1.0, 1.0], atol=1e-6)
    mesh.vertices = mesh.vertices + [0.0, 0.0, 1.0]  # the ray cache must notice
    np.testing.assert_allclose(_hits(mesh), [0.0, 2.0], atol=1e-6)
    closest, dist, _ = mesh.nearest.on_surface(np.array([[0.0, 0.0, 3.0]]))
    assert dist[0] == pytest.approx(1.0, abs=2e-2)
    assert len(mesh.visual.face_colors) == len(mesh.faces)
    assert mesh.permutate.transform().vertices.shape == mesh.vertices.shape
    again = pickle.loads(pickle.dumps(mesh))  # the phantom cache pickles meshes
    np.testing.assert_allclose(_hits(again), [0.0, 2.0], atol=1e-6)
    assert again.ray.mesh is again  # a plain trimesh again
    np.testing.assert_allclose(_hits(copy.deepcopy(mesh)), [0.0, 2.0], atol=1e-6)


def test_a_helper_used_after_its_mesh_is_gone_says_so():
    ray = weak_helpers(trimesh.creation.icosphere()).ray
    with pytest.raises(ReferenceError):
        ray.intersects_location(np.zeros((1, 3)), np.array([[0.0, 0.0, 1.0]]))


def test_bad_input_is_named():
    with pytest.raises(ValueError, match="trimesh.Trimesh"):
        weak_helpers("not a mesh")


def test_a_dropped_patient_frees_its_meshes_without_the_collector():
    spine = sample_spine(3, spacing_m=2e-3)
    phantom = Phantom.from_spine(spine, spacing_m=2e-3)
    patient = build_patient(phantom, "synthetic-3")
    _hits(phantom.back_surface)  # an Embree scene (native memory) that must go too
    with no_cyclic_gc():
        refs = [weakref.ref(m) for m in [phantom.back_surface, *spine.meshes.values()]]
        ref_patient = weakref.ref(patient)
        del spine, phantom, patient
        assert ref_patient() is None
        assert [r() is None for r in refs] == [True] * len(refs)
