"""Shared machinery of the perception training scripts: cache folder, cached arrays,
resumable training state, and the manifest entry."""

from __future__ import annotations

import shlex
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from envs.core.io import (
    DATA_VERSION,
    read_manifest,
    save_weights,
    update_manifest,
    write_npz_atomic,
)
from envs.world.ultrasound import SIMULATOR_VERSION


def cached_arrays(path: Path, make: Callable[[], dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Load the arrays of ``path`` (.npz), or make and store them atomically first."""
    if path.exists():
        try:
            with np.load(path) as f:
                return {k: f[k] for k in f.files}
        except Exception:  # noqa: BLE001 - a broken cache entry is just remade
            path.unlink()
    arrays = make()
    write_npz_atomic(path, **arrays)
    return arrays


def command_line(module: str, argv: list[str] | None = None) -> str:
    """The command that was run, as ``python -m <module> <args>`` (``argv``, the
    arguments ``main`` was given, or the process's own)."""
    args = sys.argv[1:] if argv is None else argv
    return " ".join(["python", "-m", module, *map(shlex.quote, args)])


def world_tag() -> str:
    """The generators' version as a manifest key: ``data<DATA_VERSION>_sim<SIMULATOR_VERSION>``."""
    return f"data{DATA_VERSION}_sim{SIMULATOR_VERSION}"


def record_rescore(weights_name: str, file_name: str, scores: dict[str, Any], command: str
                   ) -> None:
    """Add held-out ``scores`` of already trained weights, measured on the current world,
    to their manifest entry under ``rescored[world_tag()]`` (with the ``command``).

    Raises:
        ValueError: when the manifest has no entry for ``file_name``.
    """
    entry = read_manifest().get(weights_name)
    if entry is None or entry.get("file") != file_name:
        raise ValueError(f"the manifest has no entry for {file_name}; train it first")
    entry["rescored"] = {**entry.get("rescored", {}),
                         world_tag(): {"command": command, "scores": scores}}
    update_manifest(weights_name, entry, created=entry.pop("created", None))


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


def init_provenance(init: str, weights_file: Path, weights_name: str) -> dict[str, Any] | None:
    """What a fine-tune started from: the command, steps and held-out scores of the
    manifest entry ``weights_name`` when ``init`` is its shipped file ``weights_file``;
    None when training from scratch or from other weights."""
    if not init or Path(init).resolve() != Path(weights_file).resolve():
        return None
    prev = read_manifest().get(weights_name, {})
    return {k: prev.get(k) for k in ("command", "steps_done", "held_out")}


def seed_run(seed: int, threads: int = 0) -> np.random.Generator:
    """Seed torch, set its CPU threads (0: leave the default) and return the run's NumPy
    generator."""
    if threads:
        torch.set_num_threads(threads)
    torch.manual_seed(seed)
    return np.random.default_rng(seed)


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


def run_steps(model: torch.nn.Module, opt: torch.optim.Optimizer, batch_loss: Callable[[], Any],
              *, steps: int, lr: float, max_minutes: float, ckpt_every: int, state_path: Path,
              rng: np.random.Generator, key: dict, desc: str) -> tuple[int, list[float], float]:
    """The resumable training loop shared by the perception trainers.

    Resumes from ``state_path`` (when its ``key`` matches), sets a cosine learning rate
    from ``lr`` to 0 over ``steps``, calls ``batch_loss()`` for each step's loss tensor,
    checkpoints every ``ckpt_every`` steps and at the end, and stops early after
    ``max_minutes`` of wall time. Returns (steps done, this run's losses, total
    training seconds including earlier runs).
    """
    step, extra = load_state(state_path, model, opt, rng, key)
    train_time = float(extra.get("train_time_s", 0.0))
    t_start = time.perf_counter()
    losses: list[float] = []
    bar = tqdm(total=steps, initial=step, desc=desc, unit="step", mininterval=2.0)
    model.train()
    while step < steps:
        if (time.perf_counter() - t_start) / 60 > max_minutes:
            break
        loss = batch_loss()
        for g in opt.param_groups:
            g["lr"] = lr * 0.5 * (1 + np.cos(np.pi * min(step, steps) / steps))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        step += 1
        losses.append(float(loss.detach()))
        bar.update(1)
        bar.set_postfix(loss=f"{np.mean(losses[-20:]):.3f}")
        if step % ckpt_every == 0 or step == steps:
            save_state(state_path, model, opt, step, rng, key,
                       {"train_time_s": train_time + time.perf_counter() - t_start})
    bar.close()
    return step, losses, train_time + time.perf_counter() - t_start
