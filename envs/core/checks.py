"""Argument checks shared by the settings dataclasses and the simulators: each raises
``ValueError`` naming the argument and the bad value."""

from __future__ import annotations

import numpy as np
import torch


def check_range(name: str, val, lo: float, hi: float) -> None:
    """``lo < val <= hi``, ``val`` a finite real number (not a bool)."""
    if not (isinstance(val, (int, float, np.integer, np.floating)) and not isinstance(val, bool)
            and np.isfinite(val) and lo < val <= hi):
        raise ValueError(f"{name} must be in ({lo}, {hi}], got {val!r}")


def check_int(name: str, val, lo: int) -> None:
    """``val`` an integer (not a bool) >= ``lo``."""
    if isinstance(val, bool) or not isinstance(val, (int, np.integer)) or val < lo:
        raise ValueError(f"{name} must be an integer >= {lo}, got {val!r}")


def check_non_negative(name: str, val) -> None:
    """``val`` a finite number >= 0."""
    if not (np.isfinite(val) and val >= 0):
        raise ValueError(f"{name} must be a finite number >= 0, got {val}")


def check_device(device) -> None:
    """A torch device name this torch build can run on (CUDA only where it is available)."""
    try:
        dev = torch.device(device)
    except (TypeError, RuntimeError) as exc:
        raise ValueError(f"device must be a torch device name such as 'cpu' or 'cuda', got "
                         f"{device!r}") from exc
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device={device!r}, but CUDA is not available in this torch build "
                         f"(torch {torch.__version__}); use device='cpu'")
    if dev.type not in ("cpu", "cuda"):
        raise ValueError(f"device must be 'cpu' or 'cuda', got {device!r}")
