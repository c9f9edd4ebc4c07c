"""Atomic file writes and the shipped-weights registry (weights/manifest.json).

Every learned stage saves its checkpoint with :func:`save_weights` and loads it with
:func:`load_weights`; a missing or unreadable file raises :class:`WeightsError` naming
the file and the command that rebuilds it.
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Callable
from contextlib import contextmanager
from datetime import datetime, timezone
from pathlib import Path, PurePath
from typing import Any

WEIGHTS_DIR = Path(__file__).resolve().parents[2] / "weights"
MANIFEST = WEIGHTS_DIR / "manifest.json"


#: Version of what the generators (anatomy, phantom, ultrasound) produce. Bump it when
#: their output changes, so cached training data of an older version is never reused.
# 2: TGC preset per phantom kind; 3: skin level above L1; 4: vertebra shape features
# (pedicle angles, inclined laminae, curved facets, ...); 5: their final shapes and the
# soft-tissue layers; 6: pedicles blended into the body with a 1 mm radius
DATA_VERSION = 7


def cache_root() -> Path:
    """``$ROBOUS_CACHE`` (default ``~/.cache/robous``): generated data, training runs."""
    return Path(os.environ.get("ROBOUS_CACHE") or Path.home() / ".cache" / "robous")


def cache_dir(sub: str) -> Path:
    """``$ROBOUS_CACHE/data-v<DATA_VERSION>/<sub>`` (default root ``~/.cache/robous``).

    Generated training data and resumable training state live here, outside the repo.
    """
    return cache_root() / f"data-v{DATA_VERSION}" / sub


def display_path(path: Path | str, repo: Path | None = None) -> str:
    """``path`` as a report shows it, naming no machine's folders: relative to ``repo``
    (default: the working directory) when inside it, ``$ROBOUS_CACHE/...`` inside the
    cache, ``~/...`` inside the home folder, else as given."""
    p = Path(path).expanduser().resolve()
    for base, shown in ((repo or Path.cwd(), None), (cache_root(), "$ROBOUS_CACHE"),
                        (Path.home(), "~")):
        try:
            rel = p.relative_to(Path(base).expanduser().resolve())
        except ValueError:
            continue
        return str(rel) if shown is None else f"{shown}/{rel}"
    return str(path)


class WeightsError(RuntimeError):
    """A shipped checkpoint is missing or corrupt."""


@contextmanager
def atomic_path(path: Path | str):
    """Yield a temporary path beside ``path``; rename it onto ``path`` on success.

    On an exception the temporary file is removed and ``path`` is left untouched.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix="." + path.name, suffix=".tmp")
    os.close(fd)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; give the final file normal permissions
    try:
        yield Path(tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def write_text_atomic(path: Path | str, text: str) -> None:
    """Write ``text`` through a temporary file and a rename."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def _json_default(value: Any) -> Any:
    """JSON for what ``json`` cannot write: a path as its text, anything else (numpy
    scalars) as a float."""
    return str(value) if isinstance(value, PurePath) else float(value)


def write_json_atomic(path: Path | str, data: Any) -> None:
    """Write ``data`` as indented JSON through a temporary file and a rename (paths as
    text, numpy scalars as floats)."""
    write_text_atomic(path, json.dumps(data, indent=2, default=_json_default) + "\n")


def write_npz_atomic(path: Path | str, **arrays: Any) -> None:
    """Write ``arrays`` as a compressed ``.npz`` through a temporary file and a rename."""
    import numpy as np

    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        np.savez_compressed(fh, **arrays)


def save_figure(fig: Any, path: Path | str, **savefig_kwargs: Any) -> None:
    """Save a matplotlib figure as PNG through a temporary file and a rename, then
    close it (``savefig_kwargs`` go to ``Figure.savefig``, e.g. ``dpi``)."""
    import matplotlib.pyplot as plt

    try:
        with atomic_path(path) as tmp:
            fig.savefig(tmp, format="png", **savefig_kwargs)
    finally:
        plt.close(fig)


def read_manifest() -> dict[str, Any]:
    """The weights manifest: name -> entry (file, command, seed, time, scores, ...)."""
    if not MANIFEST.exists():
        return {}
    return json.loads(MANIFEST.read_text())


def update_manifest(name: str, entry: dict[str, Any], created: str | None = None) -> None:
    """Set the manifest entry of ``name`` with a UTC ``created`` time stamp (now, or
    ``created`` when an existing entry only gains figures)."""
    manifest = read_manifest()
    stamp = created or datetime.now(timezone.utc).isoformat(timespec="seconds")
    manifest[name] = {**entry, "created": stamp}
    write_json_atomic(MANIFEST, dict(sorted(manifest.items())))


def save_weights(obj: Any, path: Path | str) -> None:
    """``torch.save`` through a temporary file and a rename."""
    import torch

    with atomic_path(path) as tmp:
        torch.save(obj, tmp)


def load_weights(path: Path | str, rebuild_command: str, map_location: str = "cpu") -> Any:
    """``torch.load`` a shipped checkpoint, or raise :class:`WeightsError`.

    The error names the file and the command that rebuilds it.
    """
    import torch

    path = Path(path)
    if not path.exists():
        raise WeightsError(f"weights file {path} is missing; rebuild it with: {rebuild_command}")
    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unpickling failure means a corrupt file
        raise _corrupt(path, exc, rebuild_command) from exc


def load_network(path: Path | str, build: Callable[[dict], Any], rebuild_command: str) -> tuple:
    """Load a shipped checkpoint and build its network with ``build(checkpoint)``.

    Returns ``(network, checkpoint)``. A missing or unreadable file, or one whose
    contents do not fit the network, raises :class:`WeightsError` naming the file and
    the command that rebuilds it.
    """
    ckpt = load_weights(path, rebuild_command)
    try:
        return build(ckpt), ckpt
    except Exception as exc:  # noqa: BLE001 - any mismatch means the file is unusable
        raise _corrupt(path, exc, rebuild_command) from exc


def module_from_checkpoint(cls: Callable[..., Any], ckpt: dict) -> Any:
    """``cls(**ckpt["config"])`` with ``ckpt["state_dict"]`` loaded (float32 weights)."""
    model = cls(**ckpt["config"])
    model.load_state_dict({k: v.float() if v.is_floating_point() else v
                           for k, v in ckpt["state_dict"].items()})
    return model


def _corrupt(path: Path | str, exc: BaseException, rebuild_command: str) -> WeightsError:
    first_line = (str(exc).strip().splitlines() or [""])[0][:200]
    return WeightsError(f"weights file {path} is corrupt or does not fit the network "
                        f"({type(exc).__name__}: {first_line}); rebuild it with: {rebuild_command}")
