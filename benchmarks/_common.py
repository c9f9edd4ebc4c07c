"""The benchmark runner convention.

Every benchmark is a module ``benchmarks/bench_<stage>.py`` runnable as
``python -m benchmarks.bench_<stage> [--out results/bench]``. It measures with
:func:`median_time` (median over several runs after a warm-up) and writes its figures
with :func:`write_report` to ``<out>/<name>.json``::

    {"name": ..., "figures": {"frames_per_s_batch32": 412.3, ...},
     "machine": {"cpu_count": 2, "platform": ..., "python": ..., "torch": ...,
                 "mujoco": ..., "numpy": ...}, "time": "2026-12-12T13:00:00Z"}
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import torch

from envs.core.io import WeightsError, write_json_atomic

DEFAULT_OUT = Path("results") / "bench"


def machine_info() -> dict[str, Any]:
    """CPU count, platform and library versions of this machine."""
    info: dict[str, Any] = {
        "cpu_count": os.cpu_count(),
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "python": platform.python_version(),
    }
    for mod in ("numpy", "torch", "mujoco", "gymnasium", "stable_baselines3"):
        try:
            info[mod] = __import__(mod).__version__
        except Exception:  # noqa: BLE001 - a missing library is just not reported
            info[mod] = None
    try:
        import torch

        info["torch_threads"] = torch.get_num_threads()
        info["cuda"] = torch.cuda.get_device_name(0) if torch.cuda.is_available() else None
    except Exception:  # noqa: BLE001
        pass
    return info


def pretrained_or_fresh(cls, **kw) -> tuple[Any, bool]:
    """``(cls.pretrained(**kw), False)`` where the shipped weights exist, else a fresh
    network seeded with ``torch.manual_seed(0)`` and True: the cost of a forward pass
    does not depend on the weights."""
    try:
        return cls.pretrained(**kw), False
    except WeightsError:
        torch.manual_seed(0)
        return (cls(**kw) if kw else cls().eval()), True


@contextmanager
def env_var(name: str, value: str) -> Iterator[None]:
    """The environment variable ``name`` set to ``value`` inside the block, restored (or
    removed again) after it."""
    before = os.environ.get(name)
    os.environ[name] = value
    try:
        yield
    finally:
        if before is None:
            os.environ.pop(name, None)
        else:
            os.environ[name] = before


def median_time(fn: Callable[[], Any], repeats: int = 5, warmup: int = 1) -> float:
    """Median wall time of ``fn()`` in seconds over ``repeats`` runs after ``warmup``."""
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def write_report(name: str, figures: dict[str, Any], out_dir: Path | str = DEFAULT_OUT) -> Path:
    """Write ``figures`` (name -> number or small dict) with machine info; return the path."""
    report = {
        "name": name,
        "figures": figures,
        "machine": machine_info(),
        "time": datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
    }
    path = Path(out_dir) / f"{name}.json"
    write_json_atomic(path, report)
    return path


def parse_args(description: str) -> argparse.Namespace:
    """The common CLI of every benchmark: ``--out DIR`` and ``--repeats N``."""
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--out", type=Path, default=DEFAULT_OUT, help="folder for the JSON report")
    p.add_argument("--repeats", type=int, default=5, help="timed runs (median reported)")
    return p.parse_args()
