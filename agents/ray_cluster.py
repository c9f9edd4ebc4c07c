"""Connecting to a Ray cluster: the one place that imports Ray for the others.

``--ray ADDRESS`` of ``agents.evaluate`` and ``train.py`` goes through :func:`connect`:

- ``"local"``: start a Ray instance on this machine (all its cores, or ``num_cpus``);
- ``"auto"``: join the cluster this machine is part of (``ray start --head`` on the head
  node, ``ray start --address HEAD:6379`` on the others; every node needs this project
  installed in the same Python environment);
- ``"HOST:PORT"`` or ``"ray://HOST:10001"``: join that cluster's head.

A process that already called ``ray.init`` (a test, a notebook) keeps its connection.
Ray is the optional extra ``ray`` (``pip install -e '.[ray]'``); nothing else in the
project imports it.
"""

from __future__ import annotations

from types import ModuleType


def require_ray() -> ModuleType:
    """The ``ray`` module, or an ImportError saying how to install it."""
    try:
        import ray
    except ImportError as exc:  # pragma: no cover - the extra is installed in CI
        raise ImportError("--ray needs Ray: pip install -e '.[ray]' (the optional extra "
                          "'ray' of this project)") from exc
    return ray


def connect(address: str, num_cpus: int | None = None) -> ModuleType:
    """Connect to (or start, with ``"local"``) the Ray cluster at ``address``; returns the
    ``ray`` module.

    Raises:
        ValueError: for an empty address.
        ConnectionError: from Ray when no cluster answers at ``address``.
    """
    ray = require_ray()
    if ray.is_initialized():
        return ray
    if not isinstance(address, str) or not address.strip():
        raise ValueError(f"the Ray address must be 'local', 'auto' or HOST:PORT, got "
                         f"{address!r}")
    kwargs = {"include_dashboard": False, "log_to_driver": False}
    if address == "local":
        ray.init(num_cpus=num_cpus, **kwargs)
    else:
        ray.init(address=address, **kwargs)
    return ray
