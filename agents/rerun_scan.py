"""Rerun recording (.rrd) of a scan and its replay: a timeline of live frames, the
contour overlays, the point clouds, the true meshes and the probe poses.

Entity layout (:mod:`envs.render.rerun_log`, world frame of DESIGN.md, metres), plus:

- ``world/truth/<level>``: true meshes (static, green, translucent);
  ``world/completion/<level>``: completed clouds (static, blue) and, when given,
  ``world/completion_mesh/<level>``: their surfaces in the level colours;
- ``world/contours``: the overlay contours back in 3D; ``world/image_plane``: the live
  B-mode as a texture on its plane;
- ``bmode/contours/<level>``: 2D contour segments on the B-mode;
- ``navigation/<target>``: probe centre line and targets.

Timelines: ``frame`` (sequence) and ``time`` (seconds since the motion started).
``rerun FILE.rrd`` opens a recording; ``spawn=True`` also streams to a live viewer.
"""

from __future__ import annotations

import numpy as np

from envs.render.overlay import LEVEL_COLORS
from envs.render.rerun_log import BLUE, GREEN, RED, YELLOW, RerunFile, rr


class ScanRecording(RerunFile):
    """Write a scan and its replay to an .rrd file (and optionally a spawned viewer);
    constructed as :class:`envs.render.rerun_log.RerunFile` (``path``, ``spawn``,
    ``application_id``)."""

    # ------------------------------------------------------------------ static scene
    def log_scene(self, truth_meshes: dict | None = None, partial: dict | None = None,
                  completion: dict | None = None, completion_source: str = "network",
                  completion_meshes: dict | None = None) -> None:
        """Static content: true meshes, partial and completed clouds (world metres),
        and the completed surfaces (level -> trimesh) when given."""
        self.log_meshes("world/truth", truth_meshes or {}, alpha=110, color=GREEN,
                        static=True)
        if partial:
            pts = np.concatenate([np.asarray(p) for p in partial.values() if len(p)] or
                                 [np.zeros((0, 3))])
            self.log_points("world/partial", pts, RED, static=True)
        for lv, pts in (completion or {}).items():
            self.log_points(f"world/completion/{lv}", pts, BLUE, radius_m=0.0006, static=True)
        self.log_meshes("world/completion_mesh", completion_meshes or {}, static=True)
        self.rec.log("notes/completion_source", rr().TextDocument(
            f"completed shapes: {completion_source}"), static=True)

    # ------------------------------------------------------------------ per frame
    def log_frame(self, frame, probe) -> None:
        """One :class:`agents.replay.ReplayFrame` on the ``frame`` / ``time`` timelines."""
        r = rr()
        self.rec.set_time("frame", sequence=int(frame.index))
        self.rec.set_time("time", duration=float(frame.time_s))
        self.log_probe(frame.T_world_probe, probe)
        self.log_bmode(frame.image)
        self.log_image_plane(frame.image, frame.T_world_probe, probe)
        Ti = np.asarray(frame.T_world_image)
        strips3d, colors3d = [], []
        for lv, c in frame.contours.items():
            color = LEVEL_COLORS.get(lv, (255, 255, 255))
            if c.ndim == 3:
                self.rec.log(f"bmode/contours/{lv}", r.LineStrips2D(c, colors=color))
                w = c.reshape(-1, 2) @ Ti[:3, :2].T + Ti[:3, 3]
                strips3d.extend(w.reshape(-1, 2, 3))
                colors3d.extend([color] * len(c))
            else:
                self.rec.log(f"bmode/contours/{lv}", r.Points2D(c, colors=color, radii=1.0))
        if strips3d:
            self.rec.log("world/contours", r.LineStrips3D(strips3d, colors=colors3d))
        self.log_scalar("force", frame.force_n)

    def log_navigation(self, result, index: int) -> None:
        """A :class:`agents.navigation.NavigationResult` on the ``navigation`` timeline."""
        r = rr()
        self.rec.set_time("navigation", sequence=int(index))
        T = result.T_world_probe
        base = f"navigation/{index:02d}"
        axis = np.stack([T[:3, 3], T[:3, 3] + 0.09 * T[:3, 2]])
        self.rec.log(f"{base}/centre_line", r.LineStrips3D([axis], colors=YELLOW))
        pts, cols = [result.planned_m], [BLUE]
        if result.true_m is not None:
            pts.append(result.true_m)
            cols.append(GREEN)
        self.rec.log(f"{base}/targets", r.Points3D(np.stack(pts), colors=cols, radii=0.0015))
        err = "n/a" if result.true_error_m is None else f"{1e3 * result.true_error_m:.2f} mm"
        self.rec.log(f"{base}/report", r.TextDocument(
            f"{result.name}: true target {err} from the centre line, planned "
            f"{1e3 * result.planned_error_m:.2f} mm"))
