"""Render a force-controlled Zig-Zag scan of the iiwa with MuJoCo's offscreen renderer.

``MUJOCO_GL=egl python -m envs.render.robot_video --out zigzag.mp4 [--anatomy SEED]``

The robot sweeps the Zig-Zag protocol over the back (the synthetic patient of
:func:`envs.world.heightmap.synthetic_phantom`, or with ``--anatomy SEED`` the skin of
``Phantom.from_spine(sample_spine(SEED))`` with the operator's points from its
landmarks), then the recorded joint angles are replayed and drawn, with the planned
path in red and the probe's trail in green. ``.gif`` output works too.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

from envs.render.scene import Camera, RobotScene  # noqa: E402
from envs.world.anatomy import sample_spine  # noqa: E402
from envs.world.heightmap import synthetic_phantom  # noqa: E402
from envs.world.phantom import Phantom  # noqa: E402
from envs.world.protocols import operator_points, zigzag  # noqa: E402
from envs.world.robot import RobotSim, Sweep  # noqa: E402

#: The view of the whole arm over the back.
CAMERA = Camera(lookat=(-0.15, 0.0, 0.3), distance=1.25, azimuth=130.0, elevation=-30.0)
_RED, _GREEN = (0.9, 0.1, 0.1, 1.0), (0.1, 0.8, 0.2, 1.0)


def render_sweep(sim: RobotSim, sweep: Sweep, path_m: np.ndarray, width: int = 640,
                 height: int = 480, speedup: float = 4.0, fps: float = 20.0) -> list[np.ndarray]:
    """Replay ``sweep.qpos`` and return (height, width, 3) uint8 frames.

    Args:
        path_m: (M, 3) planned path points (world m) drawn as red dots.
        speedup: video time = sweep time / speedup.
        fps: video frame rate.
    """
    if sweep.n_frames == 0:
        raise ValueError("the sweep has no frames to render")
    if not (speedup > 0 and fps > 0):
        raise ValueError(f"speedup and fps must be positive, got {speedup}, {fps}")
    times = np.arange(0.0, sweep.times_s[-1], speedup / fps)
    idx = np.searchsorted(sweep.times_s, times).clip(0, sweep.n_frames - 1)
    tip = sim.model.body("probe_tip").id
    path = (path_m[:: max(1, len(path_m) // 150)] + [0, 0, 0.002], 0.004, _RED)
    frames = []
    with RobotScene(sim.model, width, height, CAMERA) as scene:
        for j, i in enumerate(idx):
            compression = sweep.forces[i] / sim.tissue_stiffness_n_m
            scene.pose(sweep.qpos[i], compression)
            trail = sweep.T_world_probe[idx[: j + 1: 3], :3, 3] + [0, 0, 0.003]
            frames.append(scene.render(
                sweep.qpos[i], compression_m=compression,
                spheres=[path, (trail, 0.005, _GREEN), (scene.data.xpos[tip], 0.004, _GREEN)]))
    return frames


def write_video(frames: list[np.ndarray], out: Path | str, fps: float = 20.0) -> Path:
    """Write frames to ``out`` (.mp4 via ffmpeg, or .gif) through a temporary file."""
    import imageio.v2 as imageio  # optional: imageio's ffmpeg writer (viz extra)

    out = Path(out)
    suffix = out.suffix.lower()
    if suffix not in (".mp4", ".gif"):
        raise ValueError(f"output must end in .mp4 or .gif, got {out.name!r}")
    out.parent.mkdir(parents=True, exist_ok=True)
    # The writers pick the container from the extension, so the temporary file keeps it
    # (io_utils.atomic_path appends ".tmp").
    fd, name = tempfile.mkstemp(dir=out.parent, prefix=f".{out.stem}.", suffix=suffix)
    os.close(fd)
    tmp = Path(name)
    try:
        if suffix == ".mp4":
            writer = imageio.get_writer(tmp, format="FFMPEG", fps=fps, codec="libx264",
                                        quality=7, macro_block_size=16)
        else:
            writer = imageio.get_writer(tmp, format="GIF", duration=1.0 / fps, loop=0)
        with writer:
            for f in frames:
                writer.append_data(f)
        os.chmod(tmp, 0o644)  # mkstemp makes it private
        os.replace(tmp, out)
    finally:
        if tmp.exists():
            tmp.unlink()
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True, type=Path, help="output .mp4 or .gif")
    p.add_argument("--anatomy", type=int, default=None, metavar="SEED",
                   help="scan the procedural patient of this seed (default: synthetic back)")
    p.add_argument("--speed", type=float, default=0.02, help="probe speed (m/s)")
    p.add_argument("--speedup", type=float, default=4.0, help="video time-lapse factor")
    p.add_argument("--size", type=int, nargs=2, default=(640, 480), metavar=("W", "H"))
    args = p.parse_args(argv)
    if args.anatomy is None:
        phantom = synthetic_phantom("patient")
        start, end = np.array([-0.04, 0.08, 0.0]), np.array([0.05, -0.07, 0.0])
    else:
        phantom = Phantom.from_spine(sample_spine(args.anatomy))
        start, end = operator_points(phantom.spine, "zigzag", rng=args.anatomy)
    sim = RobotSim(phantom, T_probe_image=np.eye(4))  # image poses are not drawn here
    traj = zigzag(start, end)
    sweep = sim.follow(traj, speed_m_s=args.speed)
    print(f"zigzag: {sweep.n_frames} frames, force {sweep.force_mean_n:.2f} N mean, "
          f"{sweep.force_max_n:.2f} N max, path error {1e3 * sweep.path_error_rms_m:.2f} mm "
          f"RMS, stopped: {sweep.stopped_reason}")
    seg = np.linspace(0, 1, 60)[:, None]
    pts = traj.points_m
    path = np.concatenate([pts[k] + seg * (pts[k + 1] - pts[k]) for k in range(len(pts) - 1)])
    path = sim.heightmap.project(path)
    frames = render_sweep(sim, sweep, path, width=args.size[0], height=args.size[1],
                          speedup=args.speedup)
    out = write_video(frames, args.out)
    print(f"wrote {out} ({len(frames)} frames)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
