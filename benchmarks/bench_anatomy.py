"""Speed and memory of one spine + phantom: ``python -m benchmarks.bench_anatomy``.

Pinned to one thread (numba kernels are single-threaded; BLAS is pinned here). The
figures: median wall seconds of ``sample_spine`` and ``Phantom.from_spine`` (patient
and gel kinds) at 0.5 mm, the CPU seconds of the same calls, peak resident memory.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import resource  # noqa: E402
import time  # noqa: E402

from benchmarks._common import median_time, parse_args, write_report  # noqa: E402
from envs.world.anatomy import sample_spine  # noqa: E402
from envs.world.phantom import Phantom  # noqa: E402


def _cpu(fn) -> float:
    t = time.process_time()
    fn()
    return time.process_time() - t


def main() -> None:
    args = parse_args("Speed and memory of sample_spine + Phantom.from_spine (one core).")
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:  # pragma: no cover - torch is a dependency, but not needed here
        pass
    seeds = iter(range(1000))
    sample_spine(999, spacing_m=2e-3)  # compile / load the kernels once
    spine = sample_spine(0)
    Phantom.from_spine(spine, spacing_m=2e-3)
    t_spine = median_time(lambda: sample_spine(next(seeds)), repeats=args.repeats)
    t_patient = median_time(lambda: Phantom.from_spine(spine, kind="patient"),
                            repeats=args.repeats)
    t_gel = median_time(lambda: Phantom.from_spine(spine, kind="phantom"), repeats=args.repeats)
    cpu_spine = _cpu(lambda: sample_spine(1))
    cpu_patient = _cpu(lambda: Phantom.from_spine(spine, kind="patient"))
    ph = Phantom.from_spine(spine, kind="patient")
    figures = {
        "spine_s": t_spine,
        "patient_phantom_s": t_patient,
        "gel_phantom_s": t_gel,
        "spine_plus_patient_s": t_spine + t_patient,
        "spine_cpu_s": cpu_spine,
        "patient_phantom_cpu_s": cpu_patient,
        "spine_plus_patient_cpu_s": cpu_spine + cpu_patient,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "volume_shape": list(ph.shape),
        "volume_mb": ph.labels.nbytes / 1e6,
        "faces_per_level": {n: len(m.faces) for n, m in spine.meshes.items()},
        "spacing_mm": 0.5,
        "load_avg_1min": os.getloadavg()[0],
    }
    path = write_report("bench_anatomy", figures, args.out)
    for k, v in figures.items():
        print(f"{k}: {v:.3f}" if isinstance(v, float) else f"{k}: {v}")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
