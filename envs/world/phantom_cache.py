"""On-disk cache of built procedural phantoms (label volume, skin, spine meshes).

Building one procedural patient takes about a second (meshing five vertebrae and the
sacrum, then the soft tissue), as long as ten oracle steps of the env. Training on a
few hundred patients builds one at nearly every reset, so without this cache about
half of a worker's time goes into rebuilding backs it has built before.

A phantom is stored once per (seed, population, tissue kind, spacings) as a
zlib-compressed pickle (about 3 MB at 1 mm) under
``$ROBOUS_CACHE/data-v<N>/phantoms/<fingerprint>/``. The fingerprint is a SHA-256 of
the source of every module of ``envs.world`` and ``envs.core`` and of the versions of
the libraries the build calls, so an edit to the generator never reads an old
phantom, whether or not ``DATA_VERSION`` was bumped. Loading gives the very arrays
the build gives (tested: equal volumes and meshes, and an env episode equal to the
last bit).

Set ``ROBOUS_PHANTOM_CACHE=0`` to build every phantom in memory only.
"""

from __future__ import annotations

import hashlib
import os
import pickle
import shutil
import time
import zlib
from collections.abc import Callable
from functools import lru_cache
from pathlib import Path

from envs.core.io import atomic_path, cache_dir

#: Fingerprint folders not touched for this long are removed when a new one is made.
STALE_AFTER_S = 7 * 24 * 3600
_SOURCE_DIRS = ("envs/world", "envs/core")
_LIBRARIES = ("numpy", "scipy", "trimesh", "skimage", "numba", "manifold3d")


def enabled() -> bool:
    """False when ``ROBOUS_PHANTOM_CACHE`` is ``0`` / ``false`` / ``no`` / ``off``."""
    return os.environ.get("ROBOUS_PHANTOM_CACHE", "1").strip().lower() not in (
        "0", "false", "no", "off")


@lru_cache(maxsize=1)
def fingerprint() -> str:
    """SHA-256 (hex, 16 characters) of the generator's source and library versions."""
    return source_fingerprint(Path(__file__).resolve().parents[2], _SOURCE_DIRS, _LIBRARIES)


def source_fingerprint(root: Path, dirs: tuple[str, ...], libraries: tuple[str, ...]) -> str:
    """SHA-256 (hex, 16 characters) of every ``*.py`` file of ``dirs`` under ``root``
    (names and bytes) and of the installed versions of ``libraries``."""
    from importlib.metadata import PackageNotFoundError, version

    h = hashlib.sha256()
    for sub in dirs:
        for path in sorted((root / sub).glob("*.py")):
            h.update(path.relative_to(root).as_posix().encode())
            h.update(path.read_bytes())
    for lib in libraries:
        try:
            v = version("scikit-image" if lib == "skimage" else lib)
        except PackageNotFoundError:
            v = "-"
        h.update(f"{lib}={v}".encode())
    return h.hexdigest()[:16]


def _folder() -> Path:
    return cache_dir("phantoms") / fingerprint()


def path_for(parts: tuple) -> Path:
    """The cache file of the phantom described by ``parts`` (a tuple of plain values)."""
    name = hashlib.sha256(repr(parts).encode()).hexdigest()[:24]
    return _folder() / f"{name}.pkl.z"


def _prune_stale(folder: Path) -> None:
    """Remove sibling fingerprint folders nothing has written to for STALE_AFTER_S."""
    now = time.time()
    for other in folder.parent.iterdir():
        if other != folder and other.is_dir():
            try:
                if now - other.stat().st_mtime > STALE_AFTER_S:
                    shutil.rmtree(other, ignore_errors=True)
            except OSError:
                pass


def cached_phantom(parts: tuple, build: Callable[[], object]):
    """The phantom of ``parts``: read from the disk cache, else ``build()`` and stored.

    A file that cannot be read (truncated, from an incompatible pickle) is rebuilt and
    replaced; writes go through a temporary file and a rename, so concurrent workers
    never see half a file.
    """
    if not enabled():
        return build()
    path = path_for(parts)
    if path.exists():
        try:
            with open(path, "rb") as f:
                return pickle.loads(zlib.decompress(f.read()))
        except Exception:  # noqa: BLE001 - any unreadable file is rebuilt
            pass
    phantom = build()
    try:
        new_folder = not path.parent.exists()
        with atomic_path(path) as tmp:
            tmp.write_bytes(zlib.compress(pickle.dumps(phantom, protocol=5), 1))
        if new_folder:
            _prune_stale(path.parent)
    except OSError:
        pass  # a full or read-only disk only costs the rebuild next time
    return phantom
