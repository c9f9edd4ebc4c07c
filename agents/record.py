"""Rerun recording (.rrd) of a scan and its replay: a timeline of live frames, the
contour overlays, the point clouds, the true meshes and the probe poses.

Entity layout (world frame of DESIGN.md, metres; the viewer's "up" is +z):

- ``world/truth/<level>``: true meshes (static, green); ``world/partial``,
  ``world/completion/<level>``: clouds (static; red, blue);
- ``world/probe``: probe pose per frame (Transform3D) with ``world/probe/fan`` the
  image plane's outline, ``world/contours``: the overlay contours back in 3D;
- ``bmode/image``: the live B-mode, ``bmode/contours/<level>``: 2D contour segments;
- ``force``: measured axial force (N); ``navigation/<target>``: probe and targets.

Timelines: ``frame`` (sequence) and ``time`` (seconds since the motion started).
``rerun FILE.rrd`` opens a recording; ``spawn=True`` also streams to a live viewer.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

from agents.render3d import fan_outline_m
from envs.render.overlay import LEVEL_COLORS

_GREEN, _RED, _BLUE = (40, 200, 60), (230, 40, 40), (40, 90, 240)


def _rr():
    import rerun as rr  # optional: rerun-sdk (viz extra)

    return rr


class ScanRecording:
    """Write a scan to an .rrd file (and optionally to a spawned viewer).

    Args:
        path: output ``.rrd`` (written at :meth:`close` to a temporary name, then
            renamed); None with ``spawn`` only streams live.
        spawn: start the rerun viewer and stream to it as frames come.
        application_id: rerun application id.
    """

    def __init__(self, path: Path | str | None, spawn: bool = False,
                 application_id: str = "robous") -> None:
        rr = _rr()
        if path is None and not spawn:
            raise ValueError("give an .rrd path, spawn=True, or both")
        self.path = None if path is None else Path(path)
        if self.path is not None and self.path.suffix != ".rrd":
            raise ValueError(f"path must end in .rrd, got {self.path.name!r}")
        self.rec = rr.RecordingStream(application_id)
        self._tmp = None
        self._fan_logged = False
        sinks = []
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._tmp = self.path.with_name(f".{self.path.name}.tmp")
            sinks.append(rr.FileSink(str(self._tmp)))
        if spawn:
            self.rec.spawn(connect=False)
            sinks.append(rr.GrpcSink())
        self.rec.set_sinks(*sinks)
        self.rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)

    # ------------------------------------------------------------------ static scene
    def log_scene(self, truth_meshes: dict | None = None, partial: dict | None = None,
                  completion: dict | None = None, completion_source: str = "network") -> None:
        """Static content: true meshes, partial and completed clouds (world metres)."""
        rr = _rr()
        for lv, mesh in (truth_meshes or {}).items():
            self.rec.log(f"world/truth/{lv}", rr.Mesh3D(
                vertex_positions=np.asarray(mesh.vertices, dtype=np.float32),
                triangle_indices=np.asarray(mesh.faces, dtype=np.uint32),
                albedo_factor=(*_GREEN, 110)), static=True)
        if partial:
            pts = np.concatenate([np.asarray(p) for p in partial.values() if len(p)] or
                                 [np.zeros((0, 3))])
            self.rec.log("world/partial", rr.Points3D(pts, colors=_RED, radii=0.0008),
                         static=True)
        for lv, pts in (completion or {}).items():
            self.rec.log(f"world/completion/{lv}", rr.Points3D(
                np.asarray(pts), colors=_BLUE, radii=0.0006), static=True)
        self.rec.log("notes/completion_source", rr.TextDocument(
            f"completed shapes: {completion_source}"), static=True)

    # ------------------------------------------------------------------ per frame
    def log_frame(self, frame, probe) -> None:
        """One :class:`agents.replay.ReplayFrame` on the ``frame`` / ``time`` timelines."""
        rr = _rr()
        self.rec.set_time("frame", sequence=int(frame.index))
        self.rec.set_time("time", duration=float(frame.time_s))
        T = np.asarray(frame.T_world_probe)
        self.rec.log("world/probe", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))
        if not self._fan_logged:  # fixed in the probe frame: once, static
            self.rec.log("world/probe/fan", rr.LineStrips3D(
                [fan_outline_m(np.eye(4), probe)], colors=(250, 230, 30)), static=True)
            self._fan_logged = True
        self.rec.log("bmode/image", rr.Image(frame.image))
        Ti = np.asarray(frame.T_world_image)
        strips3d, colors3d = [], []
        for lv, c in frame.contours.items():
            color = LEVEL_COLORS.get(lv, (255, 255, 255))
            if c.ndim == 3:
                self.rec.log(f"bmode/contours/{lv}", rr.LineStrips2D(c, colors=color))
                w = c.reshape(-1, 2) @ Ti[:3, :2].T + Ti[:3, 3]
                strips3d.extend(w.reshape(-1, 2, 3))
                colors3d.extend([color] * len(c))
            else:
                self.rec.log(f"bmode/contours/{lv}", rr.Points2D(c, colors=color, radii=1.0))
        if strips3d:
            self.rec.log("world/contours", rr.LineStrips3D(strips3d, colors=colors3d))
        self.rec.log("force", rr.Scalars(float(frame.force_n)))

    def log_navigation(self, result, index: int) -> None:
        """A :class:`agents.navigation.NavigationResult` on the ``navigation`` timeline."""
        rr = _rr()
        self.rec.set_time("navigation", sequence=int(index))
        T = result.T_world_probe
        base = f"navigation/{index:02d}"
        axis = np.stack([T[:3, 3], T[:3, 3] + 0.09 * T[:3, 2]])
        self.rec.log(f"{base}/centre_line", rr.LineStrips3D([axis], colors=(250, 230, 30)))
        pts, cols = [result.planned_m], [_BLUE]
        if result.true_m is not None:
            pts.append(result.true_m)
            cols.append(_GREEN)
        self.rec.log(f"{base}/targets", rr.Points3D(np.stack(pts), colors=cols, radii=0.0015))
        err = "n/a" if result.true_error_m is None else f"{1e3 * result.true_error_m:.2f} mm"
        self.rec.log(f"{base}/report", rr.TextDocument(
            f"{result.name}: true target {err} from the centre line, planned "
            f"{1e3 * result.planned_error_m:.2f} mm"))

    def close(self) -> Path | None:
        """Flush, finish the file and rename it into place; returns the .rrd path."""
        self.rec.flush()
        self.rec.disconnect()
        if self._tmp is not None:
            self._tmp.replace(self.path)
            self.path.chmod(0o644)
        return self.path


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
