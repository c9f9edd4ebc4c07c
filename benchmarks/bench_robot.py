"""Robot benchmark: wall time of force-controlled sweeps, and their quality figures.

``python -m benchmarks.bench_robot [--out results/bench] [--repeats 5] [--anatomy SEED]``

The headline figure is a 20 cm Linear sweep at 10 mm/s (20 s of motion, plus the
approach and force settling) with its 20 Hz tracked image poses, on one core. The
back is the synthetic patient of :func:`envs.world.heightmap.synthetic_phantom`, or with
``--anatomy SEED`` the skin of ``Phantom.from_spine(sample_spine(SEED))``.
"""

from __future__ import annotations

import os

from envs.world.anatomy import sample_spine
from envs.world.phantom import Phantom

os.environ.setdefault("OMP_NUM_THREADS", "1")  # one core, before NumPy loads its BLAS

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from agents.scripted import linear, zigzag  # noqa: E402
from benchmarks._common import DEFAULT_OUT, median_time, write_report  # noqa: E402
from envs.world.heightmap import synthetic_phantom  # noqa: E402
from envs.world.robot import RobotSim  # noqa: E402


def _phantom(anatomy_seed: int | None):
    if anatomy_seed is None:
        return synthetic_phantom("patient")
    return Phantom.from_spine(sample_spine(anatomy_seed))


def _small_op_us(n: int = 50000) -> float:
    a, M = np.zeros(3), np.zeros((3, 3))
    t0 = time.perf_counter()
    for _ in range(n):
        M @ a
    return 1e6 * (time.perf_counter() - t0) / n


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default=DEFAULT_OUT, help="folder for the JSON report")
    p.add_argument("--repeats", type=int, default=5, help="timed runs (median reported)")
    p.add_argument("--anatomy", type=int, default=None, metavar="SEED",
                   help="sweep over the procedural patient of this seed")
    args = p.parse_args(argv)
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:
        pass
    sim = RobotSim(_phantom(args.anatomy))
    y_mid = 0.0
    sweep20 = linear([0.0, y_mid + 0.10, 0.0], [0.0, y_mid - 0.10, 0.0])
    zz = zigzag([-0.04, 0.08, 0.0], [0.05, -0.07, 0.0])
    result = {}

    times = []

    def run_linear():
        t0 = time.perf_counter()
        result["linear"] = sim.follow(sweep20, speed_m_s=0.01, frame_rate_hz=20.0)
        times.append(time.perf_counter() - t0)

    wall = median_time(run_linear, repeats=args.repeats)
    sw = result["linear"]
    steps = sw.sim_time_s * sw.control_hz
    t0 = time.perf_counter()
    result["zz"] = sim.follow(zz)
    wall_zz = time.perf_counter() - t0
    zw = result["zz"]
    figures = {
        "linear_20cm_10mm_s_wall_s": wall,
        "linear_20cm_10mm_s_wall_s_best": min(times[1:]),
        "linear_20cm_sim_s": sw.sim_time_s,
        "linear_20cm_real_time_factor": sw.sim_time_s / wall,
        "us_per_control_step": 1e6 * wall / steps,
        "control_hz": sw.control_hz,
        "linear_frames": sw.n_frames,
        "linear_force_mean_n": sw.force_mean_n,
        "linear_force_max_n": sw.force_max_n,
        "linear_path_error_rms_mm": 1e3 * sw.path_error_rms_m,
        "linear_orientation_error_max_deg": float(np.rad2deg(sw.orientation_error_max_rad)),
        "linear_max_torque_ratio": sw.max_torque_ratio,
        "zigzag_wall_s": wall_zz,
        "zigzag_sim_s": zw.sim_time_s,
        "zigzag_force_mean_n": zw.force_mean_n,
        "zigzag_force_max_n": zw.force_max_n,
        "zigzag_path_error_rms_mm": 1e3 * zw.path_error_rms_m,
        "zigzag_orientation_error_max_deg": float(np.rad2deg(zw.orientation_error_max_rad)),
        "surface": ("synthetic patient" if args.anatomy is None
                    else f"anatomy seed {args.anatomy}"),
        # Cost of one tiny NumPy call now: the loop is made of them, so this says how
        # loaded the machine was (about 0.5 us on an idle core).
        "numpy_3x3_matvec_us": _small_op_us(),
    }
    path = write_report("robot", figures, args.out)
    for k, v in figures.items():
        print(f"{k:36s} {v:.4g}" if isinstance(v, float) else f"{k:36s} {v}")
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
