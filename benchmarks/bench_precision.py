"""The learned env in float32 against bfloat16 perception networks, interleaved in one run.

``python -m benchmarks.bench_precision [--out results/bench] [--repeats 5]``

Each of ``--repeats`` rounds runs two timed Zig-Zag episodes of the learned env
(:func:`benchmarks.bench_env.bench_mode`, one core, the benchmark patient) with
``ROBOUS_PRECISION=f32`` and then two with ``bf16`` (the U-Net and the level PointNet in
bfloat16, :mod:`envs.core.inference`; the completion network stays float32), so both
see the same machine load. Reported per precision: the median steps/s over rounds and
the median of each stage's mean ms; ``speedup``: the ratio of the medians. On a CPU
without native bfloat16 both runs are float32 (``native_bf16`` false) and the report
says so. What bfloat16 does to the scan's scores is not timed here: docs/results.md.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")  # one core, before NumPy loads its BLAS

import statistics  # noqa: E402

import torch  # noqa: E402

from benchmarks._common import env_var, parse_args, write_report  # noqa: E402
from benchmarks.bench_env import bench_mode  # noqa: E402
from envs.core.inference import PRECISION_ENV, PRECISIONS, native_bf16  # noqa: E402
from envs.world.patients import SyntheticPatients  # noqa: E402


def main() -> int:
    args = parse_args(__doc__.splitlines()[0])
    if args.repeats < 1:
        raise SystemExit(f"--repeats must be >= 1, got {args.repeats}")
    torch.set_num_threads(1)
    source = SyntheticPatients([0], spacing_m=1e-3, mesh_spacing_m=1e-3)
    runs: dict[str, list[dict]] = {p: [] for p in PRECISIONS}
    for rnd in range(args.repeats):
        for precision in PRECISIONS:
            with env_var(PRECISION_ENV, precision):
                runs[precision].append(bench_mode("learned", source, 2))
            print(rnd, precision, f"{runs[precision][-1]['steps_per_s']:.2f} steps/s",
                  flush=True)
    figures: dict = {"native_bf16": native_bf16(), "rounds": args.repeats}
    for precision, rs in runs.items():
        figures[precision] = {
            "steps_per_s": statistics.median(r["steps_per_s"] for r in rs),
            "steps_per_s_runs": [r["steps_per_s"] for r in rs],
            "stage_ms_median": {s: statistics.median(r["stage_ms_mean"][s] for r in rs)
                                for s in rs[0]["stage_ms_mean"]},
        }
    figures["speedup"] = figures["bf16"]["steps_per_s"] / figures["f32"]["steps_per_s"]
    print(f"f32 {figures['f32']['steps_per_s']:.2f}, bf16 {figures['bf16']['steps_per_s']:.2f}"
          f" steps/s: {figures['speedup']:.2f}x")
    print("wrote", write_report("precision", figures, args.out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
