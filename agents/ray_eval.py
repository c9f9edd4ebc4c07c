"""Evaluation episodes as Ray tasks: the rows of :func:`agents.evaluate.evaluate`, spread
over a cluster (``python -m agents.evaluate --ray auto``).

Each (patient, policy) episode is one task of one CPU. A worker process builds the env
and the policies once per evaluation (``build()``, cached in the process; Ray reuses
its worker processes across tasks), so the networks load once per worker, not once
per task, and a worker keeps the patients it built. A task that fails (an exception,
or its worker lost) is retried once by Ray; one that fails again is reported by
patient and policy (:class:`EvaluationError`), never dropped. The rows come back in the
local run's order (patient, then policy); with the same seeds they equal the local
run's bit for bit (``tests/test_ray.py``).
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable, Sequence
from typing import Any

import cloudpickle
import torch

from agents.ray_cluster import require_ray
from agents.rollout import named_episode

#: ``build()`` results of this worker process, by the build's hash (one evaluation).
_BUILT: dict[str, tuple[Any, dict[str, Any]]] = {}


class EvaluationError(RuntimeError):
    """Episodes that failed twice on the cluster: ``failures`` lists (patient, policy,
    error)."""

    def __init__(self, failures: list[tuple[str, str, str]]) -> None:
        self.failures = failures
        lines = "\n".join(f"  {p} / {n}: {e}" for p, n, e in failures)
        super().__init__(f"{len(failures)} evaluation episode(s) failed after a retry:\n"
                         f"{lines}")


def _episode(key: str, build: Callable, patient: str, name: str, seed: int,
             start_protocol: str) -> dict[str, Any]:
    """One episode in a worker: the row of :func:`agents.rollout.run_episode`."""
    if key not in _BUILT:
        torch.set_num_threads(1)
        _BUILT.clear()  # a worker serves one evaluation at a time
        _BUILT[key] = build()
    env, policies = _BUILT[key]
    return named_episode(env, policies[name], name, patient=patient, seed=seed,
                         start_protocol=start_protocol)


def evaluate_on_ray(build: Callable[[], tuple[Any, dict[str, Any]]], patients: Sequence[str],
                    names: Sequence[str], seed: int = 0, start_protocol: str = "linear",
                    progress: bool = True, retries: int = 1) -> list[dict[str, Any]]:
    """Rows of every (patient, policy) episode, run as Ray tasks on the connected cluster.

    Args:
        build: picklable, no arguments: returns ``(env, {policy name: policy})`` as the
            local evaluation builds them (a :func:`functools.partial` of a module-level
            function).
        patients, names: patient keys of the env's source, policy names of ``build``'s
            dict.
        seed, start_protocol: as :func:`agents.rollout.run_episode`.
        retries: Ray retries of a failed task.

    Raises:
        EvaluationError: naming every episode that failed ``retries + 1`` times (after
            all the others have finished).
    """
    ray = require_ray()
    if not ray.is_initialized():
        raise RuntimeError("not connected to a Ray cluster: call agents.ray_cluster.connect")
    key = hashlib.sha1(cloudpickle.dumps(build)).hexdigest()
    task = ray.remote(_episode).options(num_cpus=1, max_retries=retries,
                                        retry_exceptions=True)
    build_ref = ray.put(build)
    jobs = {task.remote(key, build_ref, p, n, seed, start_protocol): (i, j, p, n)
            for i, p in enumerate(patients) for j, n in enumerate(names)}
    rows, failures, pending = {}, [], list(jobs)
    while pending:
        done, pending = ray.wait(pending, num_returns=1)
        i, j, patient, name = jobs[done[0]]
        try:
            row = ray.get(done[0])
        except ray.exceptions.RayError as exc:
            failures.append((patient, name, f"{type(exc).__name__}: {str(exc)[-300:]}"))
            continue
        rows[i, j] = row
        if progress:
            print(f"[{len(rows)}/{len(jobs)}] {patient} {name:10s} CD {row['cd']:8.2f}  "
                  f"F1 {row['f1']:.3f}  path {row['path_m']:.3f} m  ({row['wall_s']:.1f} s)",
                  flush=True)
    if failures:
        raise EvaluationError(sorted(failures))
    return [rows[k] for k in sorted(rows)]
