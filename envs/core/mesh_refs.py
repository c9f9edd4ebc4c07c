"""Trimesh meshes that reference counting can free: their helpers refer to them weakly.

A ``trimesh.Trimesh`` builds helpers that point back at it: its ray intersector
(``mesh.ray``, whose cache also holds a bound method of the mesh), ``mesh.permutate``,
``mesh.nearest`` and ``mesh.visual``. Every mesh is therefore a reference cycle, freed
only by Python's cyclic garbage collector, and a full collection runs seldom once a
process holds a few hundred thousand objects. A patient holds about eight meshes (the
vertebrae, the skin) and, once ray-cast, their Embree scenes in native memory, so under
patient churn (a training worker cycling through hundreds of patients) every dropped
patient's meshes stayed resident until the next full collection: measured +50 MB per
episode of one env over 300 patients, 1.1 to 3.5 GB in 150 episodes, falling back only
at the collector's rare full passes (and flat with a ``gc.collect()`` after each
episode, which costs about 170 ms there).

:func:`weak_helpers` rewires those back references to weak ones, so a mesh goes as soon
as its last outside reference does. The helpers keep working while the mesh lives; a
helper used after its mesh has gone raises ``ReferenceError``. A wired mesh pickles as a
plain one (its copy's helpers hold the copy strongly again).
"""

from __future__ import annotations

import weakref

import trimesh

#: Helper attributes of a ``trimesh.Trimesh`` that may refer back to the mesh.
HELPERS = ("ray", "permutate", "nearest", "_visual")


def _same(obj):
    """Unpickling helper: the object itself (see :meth:`_MeshRef.__reduce__`)."""
    return obj


def _alive(ref):
    """The referent of the weak reference ``ref``; ReferenceError once it is gone."""
    obj = ref()
    if obj is None:
        raise ReferenceError("the mesh of this trimesh helper has been freed")
    return obj


class _MeshRef:
    """A weak stand-in for a mesh: attribute reads and writes go to the mesh while it
    lives (ReferenceError after). Pickled, it is the mesh itself, so an unpickled copy's
    helpers point at that copy (as a plain trimesh's do; ``weakref.proxy`` would pickle
    as a second, broken copy)."""

    __slots__ = ("_ref", "__weakref__")

    def __init__(self, mesh) -> None:
        object.__setattr__(self, "_ref", weakref.ref(mesh))

    def _mesh(self):
        return _alive(self._ref)

    @property
    def __class__(self):  # trimesh names classes by obj.__class__ (util.type_named)
        return type(self._mesh())

    def __hash__(self) -> int:  # a trimesh's hash is its data's (the caches' key)
        return hash(self._mesh())

    def __getattr__(self, name):
        return getattr(self._mesh(), name)

    def __setattr__(self, name, value) -> None:
        setattr(self._mesh(), name, value)

    def __reduce__(self):
        return _same, (self._mesh(),)


class _WeakMethod:
    """A callable standing in for the bound method ``method`` of an object it holds
    weakly (raises ReferenceError once the object is gone)."""

    __slots__ = ("_ref",)

    def __init__(self, method) -> None:
        self._ref = weakref.WeakMethod(method)

    def __call__(self, *args, **kwargs):
        return _alive(self._ref)(*args, **kwargs)

    def __reduce__(self):
        return _same, (_alive(self._ref),)


def weak_helpers(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """``mesh`` with every back reference of its helpers (:data:`HELPERS`, and the
    caches they hold) to it made weak; returns ``mesh`` (changed in place). Idempotent.

    Raises:
        ValueError: ``mesh`` is not a ``trimesh.Trimesh``.
    """
    if not isinstance(mesh, trimesh.Trimesh):
        raise ValueError(f"mesh must be a trimesh.Trimesh, got {type(mesh).__name__}")
    ref = _MeshRef(mesh)
    for name in HELPERS:
        helper = vars(mesh).get(name)
        if helper is None:
            continue
        for attr, value in list(vars(helper).items()):
            if value is mesh:
                setattr(helper, attr, ref)
            elif getattr(getattr(value, "_id_function", None), "__self__", None) is mesh:
                value._id_function = _WeakMethod(value._id_function)
    return mesh


def weak_helpers_all(meshes) -> None:
    """:func:`weak_helpers` on each mesh of an iterable (None entries skipped)."""
    for m in meshes:
        if m is not None:
            weak_helpers(m)
