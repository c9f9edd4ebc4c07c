"""Rerun recordings (.rrd): the stream that writes one atomically, the entities every
recording shares, and reading a file back with rerun's own reader.

:class:`RerunFile` owns a ``rerun.RecordingStream`` whose file sink writes to a
temporary name and is renamed into place at :meth:`RerunFile.close` (with
``spawn=True`` it also streams to a live viewer). The ``log_*`` helpers log the
entities of a scan in one layout (world frame of DESIGN.md, metres; the viewer's "up"
is +z): ``world/probe`` (Transform3D) with ``world/probe/fan`` the image plane's
outline, ``bmode/image``, ``force`` (N), ``world/truth/<level>`` meshes,
``world/partial`` and ``world/completion/<level>`` clouds. :func:`verify_rrd` loads a
file back with ``rerun rrd verify`` and ``rerun rrd print``;
:func:`read_rrd` reads its chunks back as Arrow batches.

rerun-sdk is optional (the ``viz`` extra): importing this module does not import it.
"""

from __future__ import annotations

import functools
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

from envs.render.overlay import LEVEL_COLORS
from envs.render.scene import fan_mesh, fan_outline_m


@functools.lru_cache(maxsize=8)
def _fan(probe):
    """:func:`envs.render.scene.fan_mesh` of ``probe`` (a frozen, hashable dataclass)."""
    return fan_mesh(probe)


GREEN, RED, BLUE, YELLOW = (40, 200, 60), (230, 40, 40), (40, 90, 240), (250, 230, 30)


def rr():
    """The ``rerun`` module; ImportError naming the extra if it is not installed."""
    try:
        import rerun  # optional: rerun-sdk (viz extra)
    except ImportError as exc:  # pragma: no cover - depends on the install
        raise ImportError("rerun recordings need rerun-sdk: pip install 'robous[viz]'") from exc
    return rerun


class RerunFile:
    """A recording stream to an ``.rrd`` file (and optionally a spawned viewer).

    Args:
        path: output ``.rrd`` (written to a temporary name, renamed at :meth:`close`);
            None with ``spawn`` only streams live.
        spawn: start the rerun viewer and stream to it as data comes.
        application_id: rerun application id.
    """

    def __init__(self, path: Path | str | None, spawn: bool = False,
                 application_id: str = "robous") -> None:
        r = rr()
        if path is None and not spawn:
            raise ValueError("give an .rrd path, spawn=True, or both")
        self.path = None if path is None else Path(path)
        if self.path is not None and self.path.suffix != ".rrd":
            raise ValueError(f"path must end in .rrd, got {self.path.name!r}")
        self.rec = r.RecordingStream(application_id)
        self._tmp = None
        self._fan_logged = False
        sinks = []
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._tmp = self.path.with_name(f".{self.path.name}.tmp")
            sinks.append(r.FileSink(str(self._tmp)))
        if spawn:
            self.rec.spawn(connect=False)
            sinks.append(r.GrpcSink())
        self.rec.set_sinks(*sinks)
        self.rec.log("world", r.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        self.closed = False

    def log_probe(self, T_world_probe: np.ndarray, probe) -> None:
        """The probe pose (4, 4) world m at the current time; the fan outline (fixed in
        the probe frame) once, static."""
        r = rr()
        T = np.asarray(T_world_probe, dtype=np.float64)
        self.rec.log("world/probe", r.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))
        if not self._fan_logged:
            self.rec.log("world/probe/fan", r.LineStrips3D(
                [fan_outline_m(np.eye(4), probe)], colors=YELLOW), static=True)
            self._fan_logged = True

    def log_bmode(self, image: np.ndarray) -> None:
        """The B-mode image (H, W) uint8 at the current time."""
        self.rec.log("bmode/image", rr().Image(np.asarray(image)))

    def log_image_plane(self, image: np.ndarray, T_world_probe: np.ndarray, probe,
                        entity: str = "world/image_plane") -> None:
        """The B-mode (H, W) uint8 as a texture on its image plane in 3D: the fan mesh of
        :func:`envs.render.scene.fan_mesh` at the probe pose ``T_world_probe`` (4, 4)."""
        img = np.asarray(image, dtype=np.uint8)
        if img.shape != tuple(probe.image_shape):
            raise ValueError(f"image must be {tuple(probe.image_shape)}, got {img.shape}")
        verts, faces, uv = _fan(probe)
        T = np.asarray(T_world_probe, dtype=np.float64)
        self.rec.log(entity, rr().Mesh3D(
            vertex_positions=(verts @ T[:3, :3].T + T[:3, 3]).astype(np.float32),
            triangle_indices=faces.astype(np.uint32), vertex_texcoords=uv.astype(np.float32),
            albedo_texture=np.repeat(img[..., None], 3, axis=2)))

    def log_scalar(self, entity: str, value: float) -> None:
        self.rec.log(entity, rr().Scalars(float(value)))

    def log_meshes(self, base: str, meshes: dict, alpha: int = 255,
                   color: tuple | None = None, static: bool = False) -> None:
        """``level -> trimesh.Trimesh`` (world m) under ``base/<level>``, in the level
        colours (or ``color``), ``alpha`` 0-255."""
        r = rr()
        for lv, mesh in meshes.items():
            rgb = color if color is not None else LEVEL_COLORS.get(lv, (255, 255, 255))
            self.rec.log(f"{base}/{lv}", r.Mesh3D(
                vertex_positions=np.asarray(mesh.vertices, dtype=np.float32),
                triangle_indices=np.asarray(mesh.faces, dtype=np.uint32),
                vertex_normals=np.asarray(mesh.vertex_normals, dtype=np.float32),
                albedo_factor=(*rgb, int(alpha))), static=static)

    def log_points(self, entity: str, points: np.ndarray, color, radius_m: float = 0.0008,
                   static: bool = False) -> None:
        """A cloud (N, 3) world m."""
        pts = np.asarray(points, dtype=np.float32).reshape(-1, 3)
        self.rec.log(entity, rr().Points3D(pts, colors=color, radii=radius_m), static=static)

    def __enter__(self) -> RerunFile:
        return self

    def __exit__(self, exc_type, *exc) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    def abort(self) -> None:
        """Stop recording and delete the unfinished file (nothing half-written stays)."""
        if self.closed:
            return
        self.rec.disconnect()
        if self._tmp is not None:
            self._tmp.unlink(missing_ok=True)
        self.closed = True

    def close(self) -> Path | None:
        """Flush, finish the file and rename it into place; returns the .rrd path."""
        if self.closed:
            return self.path
        self.rec.flush()
        self.rec.disconnect()
        if self._tmp is not None:
            self._tmp.replace(self.path)
            self.path.chmod(0o644)
        self.closed = True
        return self.path


def read_rrd(path: Path | str) -> dict[str, list]:
    """Load ``path`` back with rerun's own chunk reader: ``{entity path: [pyarrow
    RecordBatch, ...]}`` (one batch per chunk, in file order; timelines and components
    are columns, e.g. ``"frame"`` and ``"Scalars:scalars"``)."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"no .rrd file at {path}")
    from rerun.chunk import RrdReader  # optional: rerun-sdk (viz extra)

    out: dict[str, list] = {}
    for chunk in RrdReader(path).stream().to_chunks():
        out.setdefault(chunk.entity_path, []).append(chunk.to_record_batch())
    return out


def rerun_cli() -> str:
    """Path of the ``rerun`` command (beside this Python first)."""
    exe = Path(sys.executable).with_name("rerun")
    if exe.exists():
        return str(exe)
    found = shutil.which("rerun")
    if found is None:
        raise FileNotFoundError("the rerun command (rerun-sdk) is not installed")
    return found


def verify_rrd(path: Path | str) -> str:
    """Load ``path`` back with rerun's own reader (``rerun rrd verify``, then
    ``rerun rrd print``) and return the printed listing; RuntimeError if it fails."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"no .rrd file at {path}")
    cli = rerun_cli()
    for args in (["rrd", "verify", str(path)], ["rrd", "print", str(path)]):
        out = subprocess.run([cli, *args], capture_output=True, text=True, timeout=120)
        if out.returncode != 0:
            raise RuntimeError(f"rerun {' '.join(args[:2])} failed on {path}: "
                               f"{(out.stderr or out.stdout).strip()[:500]}")
    return out.stdout + out.stderr
