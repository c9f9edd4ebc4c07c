"""The whole demo: scan (Linear), complete, replay with overlay, navigate to targets.

``python -m agents.demo --out DIR [--completion network|truth|untrained]
[--perception learned|oracle] [--spawn] [--patients SEED,SEED]``

On the default gel phantom (:class:`envs.world.patients.GelPhantom`) the robot sweeps the
paper's Linear protocol from the operator's two points; the frames are segmented,
compounded, turned into surface points, split into levels and each level is
completed. The robot then repeats the trajectory while the completed vertebrae are
drawn on the live B-mode (one colour per level) and shown in 3D
(:class:`envs.render.spine_view.SpineView`: the completed vertebrae as surfaces in the
level colours, the true ones translucent, the observed points red, the image plane
carrying the live B-mode); finally it brings the probe to ten clinical targets
whose positions come from the completed shapes (atlas landmarks) and reports how far
each true target is from the image centre line.

Written to ``DIR``: ``replay.mp4`` (B-mode with overlay beside the 3D view) and
``video_frame.png`` (one of its frames), ``overlay_*.png``, ``view3d.png``,
``qualitative.png`` (the paper's figure style),
``scan.rrd`` (rerun), ``navigation.json`` / ``navigation.md`` (the table) and
``summary.json`` (every figure measured).

``--completion network`` (default) uses ``ShapeCompleter.pretrained()``; when its
weights are missing the demo stops and says so. ``--completion truth`` puts the true
surfaces in place of the completion: a check of the pipeline's geometry only, labelled
as such in every output. ``--patients`` runs scan, completion and navigation on
held-out synthetic patients (soft tissue) instead and writes their table.
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from agents.navigation import (
    DEFAULT_TARGETS,
    atlas_from_spine,
    navigate,
    target_point,
    transfer_landmarks,
)
from agents.render3d import qualitative_figure
from agents.replay import ScanRecord, overlay_echo_distances_m, physical_probe_poses, replay
from agents.rerun_scan import ScanRecording
from agents.scripted import linear, operator_points
from completion.model import ShapeCompleter
from envs.core.io import WeightsError, atomic_path, write_json_atomic, write_text_atomic
from envs.core.labels import LUMBAR
from envs.pipeline import PipelineConfig, ScanPipeline
from envs.render.cloud_mesh import mesh_cloud
from envs.render.overlay import Overlay, echo_distances_m
from envs.render.rerun_log import verify_rrd
from envs.render.robot_video import write_video
from envs.render.spine_view import SpineView
from envs.world.anatomy import sample_spine
from envs.world.patients import GelPhantom, SyntheticPatients
from envs.world.ultrasound import CurvilinearProbe
from perception.levels import LevelClassifier
from perception.segmentation import BoneSegmenter

COMPLETIONS = ("network", "truth", "untrained")
PERCEPTIONS = ("learned", "oracle")
#: Atlas spines whose landmarks are carried onto the completed shapes, each landmark
#: from the one that fits the seen bone around it best (anatomy seeds; no patient
#: source draws them: held-out patients start at 300000).
ATLAS_SEEDS = (7, *range(1001, 1025))
PANEL_PX = 360
#: Size (width, height) of the 3D view beside the live frame.
VIEW_PX = (488, 360)  # beside the 360 px frame: 848 x 384 video (16 px blocks)


@dataclass
class Scan:
    """The first pass: frames, partial clouds and completed shapes (world metres)."""

    record: object  # agents.replay.ScanRecord
    n_frames: int
    n_surface_points: int
    seconds: dict


def _patient(seed: int | None, kind: str):
    src = GelPhantom(seed=0) if kind == "phantom" else SyntheticPatients([seed], kind="patient")
    return src.get(src.keys()[0])


def load_completer(which: str):
    """The completion network: shipped weights, or a fresh untrained one."""
    if which == "untrained":
        return ShapeCompleter().eval()
    return ShapeCompleter.pretrained()


def scan_and_complete(patient, completion: str = "network", perception: str = "learned",
                      speed_m_s: float = 0.02, frame_rate_hz: float = 20.0,
                      completer=None, seed: int = 0) -> Scan:
    """Sweep the Linear protocol over ``patient`` and complete every level seen.

    Args:
        patient: an :class:`envs.world.patients.Patient`.
        completion: ``"network"`` / ``"untrained"`` (run ``completer``), or ``"truth"``
            (the true surfaces stand in: a pipeline check, never a result).
        perception: ``"learned"`` (U-Net + PointNet) or ``"oracle"`` (true masks and
            levels).
        completer: a :class:`completion.completer.Completer`; loaded when None.
    """
    if completion not in COMPLETIONS:
        raise ValueError(f"completion must be one of {COMPLETIONS}, got {completion!r}")
    if perception not in PERCEPTIONS:
        raise ValueError(f"perception must be one of {PERCEPTIONS}, got {perception!r}")
    t0 = time.perf_counter()
    sim = patient.robot
    start, end = operator_points(patient.spine, "linear", rng=seed)
    lo, hi = sim.heightmap.bounds_xy
    # The operator keeps the points on the scanned surface (the phantom's top may end
    # short of the sacral crest).
    start[:2] = np.clip(start[:2], lo + 0.01, hi - 0.01)
    end[:2] = np.clip(end[:2], lo + 0.01, hi - 0.01)
    traj = linear(start, end)
    sweep = sim.follow(traj, speed_m_s=speed_m_s, frame_rate_hz=frame_rate_hz)
    t = {"robot": time.perf_counter() - t0}
    learned = perception == "learned"
    pipe = ScanPipeline(
        patient.phantom,
        PipelineConfig(slice_thickness_m=max(speed_m_s / frame_rate_hz, 5e-4),
                       uncertainty_samples=0, speckle_seed=int(seed)),
        segmenter=BoneSegmenter.pretrained(device="cpu") if learned else None,
        level_classifier=LevelClassifier.pretrained(device="cpu") if learned else None,
        completer=None if completion == "truth" else (
            completer if completer is not None else load_completer(completion)),
        oracle=patient.levels)
    est = pipe.scan(physical_probe_poses(sim, sweep), sweep.T_world_image)
    # The completion takes each level's crop (with its neighbours' context, as in
    # training); the record keeps each level's own points, the bone seen of it.
    crop_pts = {lv: est.points_m[c.indices] for lv, c in est.crops.items()}
    partial = {lv: est.points_m[est.labels == LUMBAR.index(lv) + 1] for lv in crop_pts}
    if completion == "truth":
        shapes = {lv: patient.truth_m[lv] for lv in partial if lv in patient.truth_m}
        source = "truth (pipeline check: the true surfaces, not a completion)"
    else:
        shapes = {lv: e.completion_m for lv, e in est.levels.items()}
        source = ("network (weights/completion.pt)" if completion == "network"
                  else "untrained network (random weights)")
    tm = pipe.timings
    t.update(bmode=tm["bmode"], completion=tm["completion"],
             perception=sum(tm[k] for k in ("segmentation", "compounding", "surface", "levels")))
    record = ScanRecord(trajectory=traj, shapes=shapes, partial=partial, crops=crop_pts,
                        completion_source=source, speed_m_s=speed_m_s,
                        frame_rate_hz=frame_rate_hz, sweep=sweep)
    return Scan(record, int(sweep.n_frames), int(len(est.points_m)), t)


def overlay_shapes(record, patient) -> dict:
    """The meshes drawn on the live frames: the true meshes when the record holds the
    truth, else closed surfaces through the completed clouds."""
    if record.completion_source.startswith("truth"):
        return {lv: patient.spine.meshes[lv] for lv in record.shapes}
    return {lv: mesh_cloud(p) for lv, p in record.shapes.items()}


def plan_targets(record, patient, targets) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """``(name, planned (3,), true (3,))`` per target: planned from the completed
    shapes corrected by the observed bone points (atlas landmarks,
    :func:`agents.navigation.transfer_landmarks`; the true landmarks for a truth record),
    true from the patient's spine."""
    truth_lm = patient.spine.landmarks
    if record.completion_source.startswith("truth"):
        planned_lm = truth_lm
    else:
        planned_lm = transfer_landmarks(record.shapes, _atlases(), observed=record.partial,
                                        observed_local=record.crops or None)
    out = []
    for spec in targets:
        try:
            out.append((spec, target_point(spec, planned_lm), target_point(spec, truth_lm)))
        except ValueError as exc:  # a level the scan did not complete
            print(f"  target {spec!r} skipped: {exc}")
    return out


@functools.lru_cache(maxsize=1)
def _atlases() -> list:
    """``(points, landmarks)`` of the atlas spines (1 mm meshes, about 0.6 s each)."""
    return [atlas_from_spine(sample_spine(s, spacing_m=1e-3)) for s in ATLAS_SEEDS]


def navigate_all(patient, planned, start_m: np.ndarray) -> list:
    """Move to every planned target in turn (each move starts where the last ended)."""
    results, here = [], np.asarray(start_m, dtype=np.float64)
    for name, p, truth in planned:
        r = navigate(patient.robot, p, here, true_target_m=truth, name=name)
        results.append(r)
        here = r.T_world_probe[:3, 3]
    return results


def navigation_table(results, title: str) -> str:
    """Markdown table of navigation results (mm)."""
    lines = [f"### {title}", "", "| target | planned error (mm) | true error (mm) | depth (mm) "
             "| force (N) |", "|---|---|---|---|---|"]
    for r in results:
        row = r.row()
        true = "n/a" if row["true_error_mm"] is None else f"{row['true_error_mm']:.2f}"
        lines.append(f"| {row['target']} | {row['planned_error_mm']:.2f} | {true} | "
                     f"{row['depth_mm']:.1f} | {row['force_n']:.2f} |")
    if results:
        pe = np.array([r.planned_error_m for r in results]) * 1e3
        te = np.array([r.true_error_m for r in results if r.true_error_m is not None]) * 1e3
        true = f"{np.median(te):.2f} / {te.max():.2f}" if len(te) else "n/a"
        lines.append(f"| **median / max** | {np.median(pe):.2f} / {pe.max():.2f} | {true} | | |")
    return "\n".join(lines) + "\n"


def _write_png(path: Path, img: np.ndarray) -> None:
    import imageio.v2 as imageio

    with atomic_path(path) as tmp:
        imageio.imwrite(tmp, img, format="png")


def _label(img: np.ndarray, text: str) -> np.ndarray:
    """Burn a short caption into the top-left corner (matplotlib's text rasteriser;
    slow, so captions are drawn once per figure, not per video frame)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    h, w = img.shape[:2]
    fig = plt.figure(figsize=(w / 100, h / 100), dpi=100)
    fig.figimage(img, 0, 0)
    fig.text(0.01, 0.99, text, color="white", fontsize=7, va="top", ha="left",
             bbox=dict(facecolor="black", alpha=0.5, pad=1, linewidth=0))
    fig.canvas.draw()
    out = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    plt.close(fig)
    return out


def _upscale(rgb: np.ndarray, size: int) -> np.ndarray:
    h, w = rgb.shape[:2]
    rows = np.minimum((np.arange(size) * h) // size, h - 1)
    cols = np.minimum((np.arange(size) * w) // size, w - 1)
    return rgb[rows][:, cols]


def run_demo(out: Path, completion: str = "network", perception: str = "learned",
             spawn: bool = False, render_every: int = 1, truth_3d: bool = False) -> dict:
    """The demo on the gel phantom; returns the summary written to ``summary.json``."""
    out.mkdir(parents=True, exist_ok=True)
    summary: dict = {"patient": "gel phantom (GelPhantom seed 0)", "protocol": "linear",
                     "perception": perception}
    print("building the gel phantom ...")
    patient = _patient(None, "phantom")
    print("scan (Linear) and completion ...")
    scan = scan_and_complete(patient, completion, perception)
    rec = scan.record
    summary.update(completion_source=rec.completion_source, scan_frames=scan.n_frames,
                   surface_points=scan.n_surface_points, levels_completed=list(rec.shapes),
                   scan_seconds=scan.seconds)
    print(f"  {scan.n_frames} frames, levels {list(rec.shapes)}; completion: "
          f"{rec.completion_source}")
    probe = CurvilinearProbe()
    print("replay with overlay ...")
    shapes = overlay_shapes(rec, patient)
    result = _replay_with_overlay(patient, rec, probe, summary, shapes)
    print("3D view and video ...")
    _write_views(out, patient, rec, result, probe, render_every, shapes, truth_3d)
    print("navigation to 10 targets ...")
    nav = _navigate_targets(out, patient, rec, result, summary)
    print("rerun recording ...")
    _write_rerun(out, patient, rec, result, probe, nav, spawn, shapes)
    summary["files"] = sorted(p.name for p in out.iterdir() if not p.name.startswith("."))
    write_json_atomic(out / "summary.json", summary)
    return summary


def _replay_with_overlay(patient, rec, probe, summary: dict, shapes: dict):
    """Replay the scan with ``shapes`` (level -> mesh) drawn on the live frames; the
    timings and the overlay's distances to the true bone echoes go into ``summary``."""
    overlay = Overlay(shapes, fan_mask=probe.fan_mask)
    result = replay(patient.robot, patient.phantom, rec, overlay, probe)
    tm = result.timings_s
    d_shape = overlay_echo_distances_m(result.frames, probe)
    # The fair geometric check: the true meshes' contours on the same live frames.
    truth_overlay = Overlay(dict(patient.spine.meshes))
    d_truth = np.concatenate([_echo(truth_overlay.contours(f.T_world_image), f, probe)
                              for f in result.frames if f.in_contact] or [np.zeros(0)])
    summary["replay"] = {k: tm[k] for k in ("robot", "bmode", "overlay", "total", "n_frames",
                                            "frames_per_s", "overlay_ms_per_frame")}
    summary["overlay_echo_distance_mm"] = {
        "true_meshes_median": _med_mm(d_truth), "true_meshes_p90": _pct_mm(d_truth, 90),
        "shown_shapes_median": _med_mm(d_shape), "shown_shapes_p90": _pct_mm(d_shape, 90),
        "echo_points": int(len(d_truth))}
    print(f"  {tm['n_frames']} frames at {tm['frames_per_s']:.1f} frames/s, overlay "
          f"{tm['overlay_ms_per_frame']:.1f} ms/frame; echo-to-contour median "
          f"{_med_mm(d_truth):.2f} mm (true meshes), {_med_mm(d_shape):.2f} mm (shown shapes)")
    return result


def _write_views(out: Path, patient, rec, result, probe, render_every: int,
                 shapes: dict, truth_3d: bool = False) -> None:
    """``replay.mp4`` (live frame beside the 3D view of :class:`envs.render.spine_view.
    SpineView`: the completed vertebrae as surfaces, with ``truth_3d`` the true ones
    translucent, the observed points, the image plane with the live B-mode), ``view3d.png``,
    ``overlay_*.png``, ``video_frame.png`` and ``qualitative.png``."""
    caption = f"completion: {rec.completion_source}"
    truth = None
    if truth_3d and not rec.completion_source.startswith("truth"):
        truth = {lv: m for lv, m in patient.spine.meshes.items() if lv in LUMBAR}
    partial = (np.concatenate([p for p in rec.partial.values() if len(p)])
               if rec.partial else None)
    stiffness = patient.robot.tissue_stiffness_n_m
    video, view = [], None
    with SpineView(patient.robot, probe, completed=shapes, truth=truth, partial_m=partial,
                   width=VIEW_PX[0], height=VIEW_PX[1]) as sv:
        def draw(f):
            return sv.render(f.qpos, f.T_world_probe, f.image if f.in_contact else None,
                             compression_m=f.force_n / stiffness)

        for f in result.frames:
            if view is None or f.index % max(1, render_every) == 0:
                view = draw(f)
            video.append(np.concatenate([_upscale(f.rgb, PANEL_PX), view], axis=1))
        bar = _label(np.zeros((24, video[0].shape[1], 3), np.uint8), caption)
        video = [np.concatenate([bar, v], axis=0) for v in video]
        write_video(video, out / "replay.mp4", fps=rec.frame_rate_hz)
        mid = result.frames[len(result.frames) // 2]
        _write_png(out / "view3d.png", draw(mid))
    for k, f in enumerate(result.frames[len(result.frames) // 5:: len(result.frames) // 5][:4]):
        _write_png(out / f"overlay_{k}.png", _label(_upscale(f.rgb, 512), caption))
    _write_png(out / "video_frame.png", video[len(video) // 2])
    qualitative_figure(out / "qualitative.png", rec.partial,
                       {} if rec.completion_source.startswith("truth") else rec.shapes,
                       patient.truth_m, title=caption)


def _navigate_targets(out: Path, patient, rec, result, summary: dict) -> list:
    """Move to the ten clinical targets from where the scan ended; writes
    ``navigation.md`` / ``navigation.json`` and puts the errors into ``summary``."""
    planned = plan_targets(rec, patient, DEFAULT_TARGETS)
    nav = navigate_all(patient, planned, result.sweep.T_world_probe[-1, :3, 3])
    table = navigation_table(nav, f"Navigation, gel phantom; completion: {rec.completion_source}")
    write_text_atomic(out / "navigation.md", table)
    write_json_atomic(out / "navigation.json", [r.row() for r in nav])
    te = np.array([r.true_error_m for r in nav]) * 1e3
    summary["navigation"] = {"targets": len(nav), "true_error_mm_median": float(np.median(te)),
                             "true_error_mm_max": float(te.max()),
                             "planned_error_mm_max": float(max(r.planned_error_m for r in nav)
                                                           * 1e3)}
    print(table)
    return nav


def _write_rerun(out: Path, patient, rec, result, probe, nav: list, spawn: bool,
                 shapes: dict) -> None:
    """``scan.rrd``: the scene, every replayed frame and the navigation, checked by
    loading it back."""
    truth_record = rec.completion_source.startswith("truth")
    with ScanRecording(out / "scan.rrd", spawn=spawn) as rr_rec:
        rr_rec.log_scene(patient.spine.meshes, rec.partial, {} if truth_record else rec.shapes,
                         rec.completion_source,
                         completion_meshes={} if truth_record else shapes)
        for f in result.frames:
            rr_rec.log_frame(f, probe)
        for i, r in enumerate(nav):
            rr_rec.log_navigation(r, i)
    rrd = rr_rec.path
    verify_rrd(rrd)


def run_patients(out: Path, seeds: list[int], completion: str, perception: str) -> dict:
    """Scan, complete and navigate on held-out synthetic patients; writes the table."""
    out.mkdir(parents=True, exist_ok=True)
    completer = None if completion == "truth" else load_completer(completion)
    rows, md = [], ""
    for s in seeds:
        print(f"patient seed {s} ...")
        patient = _patient(s, "patient")
        scan = scan_and_complete(patient, completion, perception, completer=completer, seed=s)
        planned = plan_targets(scan.record, patient, DEFAULT_TARGETS)
        nav = navigate_all(patient, planned, scan.record.sweep.T_world_probe[-1, :3, 3])
        md += navigation_table(nav, f"patient seed {s}; completion: "
                                    f"{scan.record.completion_source}") + "\n"
        rows += [{"patient": s, **r.row()} for r in nav]
    write_text_atomic(out / "navigation_patients.md", md)
    write_json_atomic(out / "navigation_patients.json", rows)
    te = np.array([r["true_error_mm"] for r in rows])
    summary = {"patients": seeds, "targets": len(rows),
               "true_error_mm_median": float(np.median(te)), "true_error_mm_max": float(te.max())}
    print(md)
    return summary


def _echo(contours, frame, probe) -> np.ndarray:
    return echo_distances_m(contours, frame.bone_depth_m, probe)


def _med_mm(d: np.ndarray) -> float:
    d = np.asarray(d, dtype=np.float64)
    return float(np.median(d) * 1e3) if len(d) else float("nan")


def _pct_mm(d: np.ndarray, q: float) -> float:
    d = np.asarray(d, dtype=np.float64)
    return float(np.percentile(d, q) * 1e3) if len(d) else float("nan")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--completion", choices=COMPLETIONS, default="network",
                   help="network (shipped weights), truth (pipeline check) or untrained")
    p.add_argument("--perception", choices=PERCEPTIONS, default="learned")
    p.add_argument("--spawn", action="store_true", help="open the rerun viewer live")
    p.add_argument("--patients", type=str, default=None, metavar="SEED,SEED",
                   help="held-out synthetic patients instead of the gel phantom")
    p.add_argument("--render-every", type=int, default=1, help="3D view every N frames")
    p.add_argument("--truth-3d", action="store_true",
                   help="also draw the true vertebrae, translucent, in the 3D view")
    p.add_argument("--threads", type=int, default=1,
                   help="torch CPU threads (one is fastest for single frames on few cores)")
    args = p.parse_args(argv)
    if args.threads < 1:
        p.error(f"--threads must be >= 1, got {args.threads}")
    torch.set_num_threads(args.threads)
    try:
        if args.patients:
            seeds = [int(s) for s in args.patients.split(",") if s.strip()]
            summary = run_patients(args.out, seeds, args.completion, args.perception)
        else:
            summary = run_demo(args.out, args.completion, args.perception, args.spawn,
                               args.render_every, args.truth_3d)
    except WeightsError as exc:
        print(f"error: a trained network is not available ({exc}).\n"
              "Train it with the command above; for the completion, `--completion truth` "
              "checks the pipeline with the true shapes in place of a completion, and "
              "`--perception oracle` replaces segmentation and levels by the truth.",
              file=sys.stderr)
        return 2
    print(json.dumps(summary, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
