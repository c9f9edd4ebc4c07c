"""How many ICP starts the completion's template fit needs: the network's completions of
the levels a scan ends with, from fits started at each candidate set of offsets.

``python -m benchmarks.bench_template_starts [--population varied] [--patients 20]
[--patient-seed0 2000] [--out results/bench]``

Linear and Linear+fan (the evaluation's env settings, learned chain, reset seed 0) scan
each patient; for every level the final estimate holds, the shipped completion network
completes the level's partial (posterior mean) with its template fitted from each
candidate set of start offsets along world y (``CompleterConfig.icp_starts_mm``; the
fit keeps the start of lowest trimmed residual), and each completion is scored against
the true surface (CD in the paper's units). Reported per candidate set: mean and median
CD over the fits, the mean with each CD capped at 1000 (a level completed in the wrong
place scores in the thousands), how many fits it leaves more than 1 unit better or worse
than the single centred start.
The default patients are training patients (seeds 2000 on): the shipped setting was
chosen on them, not on the validation or test patients.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")  # one core, before NumPy loads its BLAS

import argparse  # noqa: E402
import warnings  # noqa: E402
from dataclasses import replace  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

from agents.evaluate import POLICY_FILE, build_eval, policy_meta  # noqa: E402
from agents.rollout import run_episode  # noqa: E402
from benchmarks._common import DEFAULT_OUT, write_report  # noqa: E402
from completion.metrics import level_metrics  # noqa: E402
from envs.world.patients import SyntheticPatients  # noqa: E402
from envs.world.population import POPULATIONS  # noqa: E402

#: Candidate start sets (mm along world y); the first is the single centred start.
CANDIDATES = ((0.0,), (0.0, -4.0, 4.0), (0.0, -8.0, 8.0), (0.0, -4.0, 4.0, -8.0, 8.0))
CAP = 1000.0


def _name(starts: tuple[float, ...]) -> str:
    return "starts_" + "_".join(f"{v:+.0f}" for v in starts)


def level_cds(env, completer) -> list[list[float]]:
    """Per level of ``env``'s final estimate: the CD of the completion from each of
    :data:`CANDIDATES`."""
    est, truth = env.estimate, env.patient
    config, rows = completer.config, []
    try:
        for name, lv in est.levels.items():
            row = []
            for starts in CANDIDATES:
                completer.config = replace(config, icp_starts_mm=starts)
                done = completer.complete_many([lv.partial_m], [name])[0]
                row.append(level_metrics(done, truth.truth_m[name], lv.normalization,
                                         truth_tree=truth.truth_tree[name], emd=False)["cd"])
            rows.append(row)
    finally:
        completer.config = config
    return rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--population", default="varied", choices=sorted(POPULATIONS))
    p.add_argument("--patients", type=int, default=20)
    p.add_argument("--patient-seed0", type=int, default=2000,
                   help="seed of the first patient (default: the training patients)")
    p.add_argument("--out", default=DEFAULT_OUT, help="folder for the JSON report")
    args = p.parse_args(argv)
    if args.patients < 1:
        p.error(f"--patients must be >= 1, got {args.patients}")
    torch.set_num_threads(1)
    warnings.filterwarnings("ignore", message="partial has .* points")  # short partials
    source = SyntheticPatients(range(args.patient_seed0, args.patient_seed0 + args.patients),
                               population=args.population)
    env_kwargs = policy_meta(POLICY_FILE).get("env_kwargs", {})
    env, policies = build_eval(source, "learned", env_kwargs, ("linear",), None, True)
    cds = []
    for key in source.keys():
        for name in ("linear", "linear_fan"):
            run_episode(env, policies[name], patient=key, seed=0, start_protocol="linear")
            cds += level_cds(env, env.completer)
        print(key, len(cds), "fits", flush=True)
    cds = np.asarray(cds)
    base = cds[:, 0]
    figures: dict = {"population": args.population, "patient_seed0": args.patient_seed0,
                     "patients": args.patients, "fits": len(cds)}
    for j, starts in enumerate(CANDIDATES):
        c = cds[:, j]
        figures[_name(starts)] = {
            "starts_mm": list(starts), "mean_cd": float(c.mean()),
            "median_cd": float(np.median(c)), "mean_cd_capped": float(np.minimum(c, CAP).mean()),
            "better_by_1": int(np.sum(c < base - 1)), "worse_by_1": int(np.sum(c > base + 1)),
        }
        print(_name(starts), {k: round(v, 2) if isinstance(v, float) else v
                              for k, v in figures[_name(starts)].items()})
    env.close()
    print("wrote", write_report(f"template_starts_{args.population}", figures, args.out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
