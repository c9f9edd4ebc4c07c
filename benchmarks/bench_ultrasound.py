"""B-mode simulator speed: frames/s at 256x256 for batches of 1 and 32, one-frame latency.

``python -m benchmarks.bench_ultrasound [--out results/bench] [--repeats 5]``

The poses are a transverse sweep, 1 mm apart along the spine, over a sampled patient
(``sample_spine(0)``) or, with ``--synthetic``, over a layered volume with a bone
plate. Each figure is measured with one torch thread and with the default count, as
wall time (median) and, for batch 32, also per CPU-second of this process (the figure
that holds up when other work shares the cores).
"""

from __future__ import annotations

import sys
import time

import numpy as np
import torch

from benchmarks._common import median_time, parse_args, write_report
from envs.core import labels as lab
from envs.world.anatomy import sample_spine
from envs.world.phantom import Phantom
from envs.world.ultrasound import CurvilinearProbe, probe_pose_looking_down, simulate_bmode
from envs.world.us_gallery import skin_point


def synthetic_phantom():
    """Skin, fat, muscle over a 10 mm bone plate 45 mm deep (0.5 mm voxels)."""
    sp, top = 0.5e-3, 0.14
    nx, ny, nz = 480, 240, 300
    x = (np.arange(nx) - (nx - 1) / 2) * sp
    depth = top - sp * np.arange(nz)
    col = np.full(nz, lab.AIR, np.uint8)
    col[depth > 0] = lab.MUSCLE
    col[(depth > 0) & (depth <= 0.012)] = lab.FAT
    col[(depth > 0) & (depth <= 0.002)] = lab.SKIN
    sl = np.repeat(col[None], nx, 0)
    sl[np.ix_(np.abs(x) < 0.02, (depth >= 0.045) & (depth < 0.055))] = lab.L3
    vol = np.repeat(sl[:, None], ny, 1)
    return Phantom(vol, sp, np.array([x[0], -(ny - 1) / 2 * sp, 0.0])), top


def patient_phantom():
    spine = sample_spine(0)
    ph = Phantom.from_spine(spine, kind="patient")
    tip = spine.landmarks["L3/spinous_tip"]
    return ph, float(skin_point(ph, tip[0], tip[1])[2])


def main() -> None:
    synthetic = "--synthetic" in sys.argv
    if synthetic:
        sys.argv.remove("--synthetic")
    args = parse_args(__doc__.splitlines()[0])
    ph, skin_z = synthetic_phantom() if synthetic else patient_phantom()
    probe = CurvilinearProbe()
    poses = np.stack([probe_pose_looking_down([0.0, -0.016 + 1e-3 * k, skin_z])
                      for k in range(32)])
    simulate_bmode(ph, poses[:1], probe, device="cpu")  # texture and volume caches

    default_threads = torch.get_num_threads()
    figures: dict[str, object] = {"phantom": "synthetic plate" if synthetic else
                                  "sample_spine(0), patient", "image_shape": [256, 256],
                                  "n_lines": probe.n_lines, "n_samples": probe.n_samples}
    for threads in sorted({1, default_threads}):
        torch.set_num_threads(threads)
        t1 = median_time(lambda: simulate_bmode(ph, poses[:1], probe, device="cpu"),
                         repeats=max(3 * args.repeats, 5), warmup=2)
        t32 = median_time(lambda: simulate_bmode(ph, poses, probe, device="cpu"),
                          repeats=args.repeats, warmup=1)
        cpu = []
        for _ in range(args.repeats):
            c0 = time.process_time()
            simulate_bmode(ph, poses, probe, device="cpu")
            cpu.append(time.process_time() - c0)
        tag = f"threads{threads}"
        figures[f"frames_per_cpu_s_batch32_{tag}"] = 32.0 / float(np.median(cpu))
        figures[f"latency_ms_batch1_{tag}"] = 1e3 * t1
        figures[f"frames_per_s_batch1_{tag}"] = 1.0 / t1
        figures[f"frames_per_s_batch32_{tag}"] = 32.0 / t32
    torch.set_num_threads(default_threads)
    path = write_report("bench_ultrasound", figures, args.out)
    for k, v in figures.items():
        print(f"{k}: {v:.1f}" if isinstance(v, float) else f"{k}: {v}")
    print(path)


if __name__ == "__main__":
    main()
