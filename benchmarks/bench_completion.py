"""Speed of shape completion: ``python -m benchmarks.bench_completion [--out DIR]``.

Figures: wall time to complete all five lumbar vertebrae in one batch (2048-point
partials in, 4096-point completions out, world metres, normalisation included) on one
CPU thread and with all threads; a k=8 posterior sampling of one vertebra; parameter
counts and checkpoint size. Uses the shipped weights when present (timing does not
depend on the weight values).
"""

from __future__ import annotations

import numpy as np
import torch

from benchmarks._common import median_time, parse_args, write_report
from completion.model import LEVELS, WEIGHTS_FILE, ShapeCompleter
from completion.partial import raycast_partials
from completion.synthetic import toy_spine
from envs.core.io import WeightsError


def main() -> None:
    args = parse_args(__doc__.splitlines()[0])
    try:
        model = ShapeCompleter.pretrained()
        weights = "shipped"
    except WeightsError:
        model = ShapeCompleter().eval()
        weights = "random init (no shipped weights)"
    spine = toy_spine(0)
    parts = raycast_partials(spine.meshes, LEVELS, np.random.default_rng(0))
    clouds = [parts[lv] for lv in LEVELS]
    figures = {"weights": weights, "n_in": model.config.n_in, "n_out": model.config.n_out,
               "params_inference": model.n_parameters(),
               "params_total": model.n_parameters(inference_only=False)}
    if WEIGHTS_FILE.exists():
        figures["checkpoint_mb"] = round(WEIGHTS_FILE.stat().st_size / 2**20, 2)
    threads = torch.get_num_threads()
    for n in sorted({1, threads}):
        torch.set_num_threads(n)
        t = median_time(lambda: model.complete_many(clouds, list(LEVELS)), args.repeats)
        figures[f"complete_5_levels_ms_{n}thread"] = round(1000 * t, 1)
        t = median_time(lambda: model.sample(clouds[2], 8, "L3"), args.repeats)
        figures[f"sample_k8_ms_{n}thread"] = round(1000 * t, 1)
    torch.set_num_threads(threads)
    figures["budget_ms"] = 100.0
    print(write_report("bench_completion", figures, args.out))
    for k, v in figures.items():
        print(f"{k}: {v}")


if __name__ == "__main__":
    main()
