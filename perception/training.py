"""Shared machinery of the perception training scripts: cache folder, cached arrays,
resumable training state, and the manifest entry."""

from __future__ import annotations

import shlex
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from envs.io_utils import atomic_path, save_weights


def cached_arrays(path: Path, make: Callable[[], dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Load the arrays of ``path`` (.npz), or make and store them atomically first."""
    if path.exists():
        try:
            with np.load(path) as f:
                return {k: f[k] for k in f.files}
        except Exception:  # noqa: BLE001 - a broken cache entry is just remade
            path.unlink()
    arrays = make()
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez_compressed(fh, **arrays)
    return arrays


def command_line(module: str) -> str:
    """The command that was run, as ``python -m <module> <args>``."""
    return " ".join(["python", "-m", module, *map(shlex.quote, sys.argv[1:])])


def save_state(path: Path, model: torch.nn.Module, opt: torch.optim.Optimizer, step: int,
               rng: np.random.Generator, key: dict[str, Any], extra: dict[str, Any]) -> None:
    """Atomically write what resuming needs: weights, optimiser, step, RNG states."""
    save_weights({"model": model.state_dict(), "opt": opt.state_dict(), "step": step,
                  "np_rng": rng.bit_generator.state, "torch_rng": torch.get_rng_state(),
                  "key": key, "extra": extra}, path)


def load_state(path: Path, model: torch.nn.Module, opt: torch.optim.Optimizer,
               rng: np.random.Generator, key: dict[str, Any]) -> tuple[int, dict[str, Any]]:
    """Resume from ``path`` when it exists and was made with the same ``key`` settings.

    Returns (step, extra); (0, {}) when starting afresh.
    """
    if not path.exists():
        return 0, {}
    state = torch.load(path, map_location="cpu", weights_only=False)
    if state.get("key") != key:
        print(f"ignoring {path}: made with other settings", file=sys.stderr)
        return 0, {}
    model.load_state_dict(state["model"])
    opt.load_state_dict(state["opt"])
    rng.bit_generator.state = state["np_rng"]
    torch.set_rng_state(state["torch_rng"])
    return int(state["step"]), dict(state["extra"])




def parse_dataclass_args(cls: type, argv: list[str] | None, description: str) -> Any:
    """Parse ``--field-name VALUE`` flags for every field of the dataclass ``cls``
    (booleans become ``--flag`` switches) and return an instance."""
    import argparse
    from dataclasses import fields

    p = argparse.ArgumentParser(description=description)
    for f in fields(cls):
        flag = "--" + f.name.replace("_", "-")
        default = f.default
        if isinstance(default, bool):
            p.add_argument(flag, action="store_true")
        else:
            p.add_argument(flag, type=type(default), default=default)
    return cls(**vars(p.parse_args(argv)))
