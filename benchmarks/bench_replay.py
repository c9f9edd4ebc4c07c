"""Replay speed: live frames per second with the overlay, and the overlay's time per frame.

``python -m benchmarks.bench_replay [--out results/bench] [--repeats N]``

On the gel phantom (:class:`envs.world.patients.GelPhantom`), the robot repeats a 6 cm piece
of the Linear scan over L2-L4 at 20 mm/s, 20 frames/s; every frame is simulated
(256 x 256 B-mode) and the five lumbar meshes plus the sacrum are cut and drawn on it.
One thread (``torch.set_num_threads(1)``), CPU. Figures: the whole replay's frames per
second (robot + B-mode + overlay, median over runs), the time per frame of each
stage, and the overlay's time per frame for meshes and for completed point clouds
(section points). Also the median distance of the true bone echo from the drawn
contours, a check that the timed overlay is the right one.

With the 3D view (:class:`envs.render.spine_view.SpineView` at the demo's 488 x 360,
drawn for every frame: the five lumbar levels meshed from their surface clouds by
:func:`envs.render.cloud_mesh.mesh_cloud` as completed shapes are, 4000 observed
points, the live B-mode on the image plane; as the demo draws it, and again with the
true meshes translucent): the replay's frames per second with the view and the view's
time per frame. MuJoCo draws through whatever OpenGL ``MUJOCO_GL`` selects
(``egl`` here: software rasterising on a CPU-only machine).
"""

from __future__ import annotations

import os
import time

import numpy as np
import torch

from agents.demo import VIEW_PX
from agents.replay import ScanRecord, overlay_echo_distances_m, replay
from benchmarks._common import median_time, parse_args, write_report
from envs.render.cloud_mesh import mesh_cloud
from envs.render.overlay import Overlay
from envs.render.spine_view import SpineView
from envs.world.patients import GelPhantom
from envs.world.robot import Trajectory
from envs.world.ultrasound import CurvilinearProbe


def _with_spine_view(patient, record, overlay, probe, repeats: int, shapes: dict,
                     with_truth: bool) -> dict:
    """The replay with the 3D view drawn for every frame (median over ``repeats``);
    ``with_truth``: the true meshes drawn too, translucent."""
    truth = ({lv: m for lv, m in patient.spine.meshes.items() if lv in shapes}
             if with_truth else None)
    rng = np.random.default_rng(0)
    pts = np.concatenate(list(patient.truth_m.values()))
    partial = pts[rng.choice(len(pts), 4000, replace=False)]
    k = patient.robot.tissue_stiffness_n_m
    w, h = VIEW_PX
    with SpineView(patient.robot, probe, completed=shapes, truth=truth, partial_m=partial,
                   width=w, height=h) as sv:
        view_s = []

        def draw(f):
            t0 = time.perf_counter()
            sv.render(f.qpos, f.T_world_probe, f.image if f.in_contact else None,
                      compression_m=f.force_n / k)
            view_s.append(time.perf_counter() - t0)

        fps = []
        for _ in range(max(1, repeats)):
            fps.append(replay(patient.robot, patient.phantom, record, overlay, probe,
                              keep_frames=False, on_frame=draw).timings_s["frames_per_s"])
        faces = int(sum(sv.model.mesh_facenum))
    tag = "_with_truth" if with_truth else ""
    return {f"spine_view_faces{tag}": faces,
            f"replay_with_spine_view{tag}_frames_per_s": float(np.median(fps)),
            f"spine_view{tag}_ms_per_frame": 1e3 * float(np.median(view_s))}


def main() -> None:
    args = parse_args(__doc__.splitlines()[0])
    torch.set_num_threads(1)
    src = GelPhantom()
    patient = src.get(src.keys()[0])
    probe = CurvilinearProbe()
    lm = patient.spine.landmarks
    y0, y1 = lm["L2/spinous_tip"][1], lm["L4/spinous_tip"][1]
    traj = Trajectory(np.array([[0.0, y0, 0.0], [0.0, y1, 0.0]]), ("transverse",), "linear")
    record = ScanRecord(traj, shapes=dict(patient.spine.meshes), completion_source="truth",
                        speed_m_s=0.02, frame_rate_hz=20.0)
    overlay = Overlay(record.shapes, fan_mask=probe.fan_mask)
    runs = []

    def run():
        runs.append(replay(patient.robot, patient.phantom, record, overlay, probe))

    median_time(run, repeats=args.repeats, warmup=1)
    timed = runs[1:]
    best = sorted(timed, key=lambda r: r.timings_s["total"])[len(timed) // 2]
    tm = best.timings_s
    n = tm["n_frames"]
    frames = best.frames
    cloud_overlay = Overlay({k: v for k, v in patient.truth_m.items()}, fan_mask=probe.fan_mask)
    mesh_s = median_time(lambda: [overlay.draw(f.image, f.T_world_image) for f in frames],
                         repeats=args.repeats)
    cloud_s = median_time(lambda: [cloud_overlay.draw(f.image, f.T_world_image)
                                   for f in frames], repeats=args.repeats)
    d = overlay_echo_distances_m(frames, probe)
    shapes = {lv: mesh_cloud(p) for lv, p in patient.truth_m.items()}
    view = {"spine_view_size": list(VIEW_PX), "mujoco_gl": os.environ.get("MUJOCO_GL", "")}
    for with_truth in (False, True):
        view.update(_with_spine_view(patient, record, overlay, probe, args.repeats, shapes,
                                     with_truth))
    figures = {
        "phantom": "GelPhantom seed 0 (1 mm voxels), L2-L4 spinous tips, 20 mm/s",
        "image_shape": list(probe.image_shape),
        "frames": n,
        "replay_frames_per_s_threads1": float(np.median([r.timings_s["frames_per_s"]
                                                         for r in timed])),
        "robot_ms_per_frame": 1e3 * tm["robot"] / n,
        "bmode_ms_per_frame": 1e3 * tm["bmode"] / n,
        "overlay_ms_per_frame_in_replay": tm["overlay_ms_per_frame"],
        "overlay_ms_per_frame_meshes_6_levels": 1e3 * mesh_s / n,
        "overlay_ms_per_frame_clouds_5_levels": 1e3 * cloud_s / n,
        "overlay_echo_distance_mm_median": float(np.median(d) * 1e3),
        "overlay_echo_points": int(len(d)),
        **view,
    }
    path = write_report("replay", figures, args.out)
    print(path)
    for k, v in figures.items():
        print(f"{k}: {v}")


if __name__ == "__main__":
    main()
