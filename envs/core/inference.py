"""Fast CPU inference of the project's networks: a torch module compiled with OpenVINO.

Eager PyTorch leaves much of a CPU's speed unused on these small networks. OpenVINO
(``openvino.convert_model`` of the live module's ``torch.export`` program, compiled for
the CPU in float32) runs the same computation 1.5-2.2x faster per call on one core
(``python -m benchmarks.bench_inference``: the U-Net, the level PointNet and the
completion network), with outputs equal to float32 rounding (largest difference 6e-6 of
a PointNet probability, 1e-8 m of a completed point), so that scans give the same
shapes and scores to printing precision (docs/results.md, 2026-12-24).

:class:`CompiledNet` wraps one module: ``net(*arrays) -> list of arrays``. The backend:

- ``"openvino"``: converted on first call (about a second; a network of the same
  structure and weights converted before in this process reuses that conversion) and
  compiled in float32 for as many threads as torch uses at the call (once per thread
  count); converted again when any parameter or buffer of the module changed in place
  since (a training step, ``load_state_dict``), so that it never runs stale weights.
- ``"torch"``: the module itself, without gradients (CUDA modules always take it).
- ``"auto"`` (the default): OpenVINO for a CPU module where the package imports,
  else torch. The environment variable ``ROBOUS_INFERENCE`` (``auto``, ``openvino``
  or ``torch``) sets the default, e.g. ``ROBOUS_INFERENCE=torch`` for an eager A/B.

Precision: float32 by default. ``precision="bf16"`` (or ``ROBOUS_PRECISION=bf16`` for
the networks that do not fix their own: the U-Net and the level PointNet) computes in
bfloat16 where the CPU does so natively (AVX512_BF16 or AMX), else stays float32. On one
core of this project's benchmark CPU it runs the U-Net's 16 frames 1.5x faster and the
PointNet 1.2x, with the bone probability within 0.02 and the PointNet's class
probability within 0.05; but through the learned chain per-patient Chamfer distances
move by up to 7 mm (a level's points drawn or labelled differently), so it is a speed
knob for training, not the evaluation's setting (docs/results.md, 2026-12-25). The
completion network always runs float32 (bfloat16 moves its points by up to 3.9 mm).

Calls from several threads are serialised (one OpenVINO request per net); a pickled
net leaves its compiled model behind and compiles again where it is loaded. A process
forked after OpenVINO started runs torch (see ``_FORKED_AFTER_START``). OpenVINO's
usage telemetry is opted out (``OPENVINO_TELEMETRY_OPTOUT=1`` unless set otherwise).
"""

from __future__ import annotations

import copy
import hashlib
import os
import threading
from collections import OrderedDict
from collections.abc import Callable, Sequence

import numpy as np
import torch
from torch import nn

# OpenVINO's converter reports usage over the network unless opted out; nothing here may
# reach the network, and its sender threads do not survive a fork (a vector env's worker
# converting a network would wait on them for ever).
os.environ.setdefault("OPENVINO_TELEMETRY_OPTOUT", "1")

#: The backends of :class:`CompiledNet`.
BACKENDS = ("auto", "openvino", "torch")
#: Environment variable that sets the default backend.
BACKEND_ENV = "ROBOUS_INFERENCE"
#: Arithmetic precisions of the OpenVINO backend.
PRECISIONS = ("f32", "bf16")
#: Environment variable that sets the precision of every network that does not fix its
#: own (the U-Net and the level PointNet; the completion network stays float32).
PRECISION_ENV = "ROBOUS_PRECISION"

_CORE = None
_NATIVE_BF16: bool | None = None
#: Conversions kept per process (least recently used dropped first), keyed by
#: :meth:`CompiledNet._conversion_key`.
CONVERTED_KEPT = 16
_CONVERTED: OrderedDict = OrderedDict()
#: Set in a child forked after OpenVINO started here: its runtime (thread pools, the
#: plugin) does not survive a fork (compiling there can wait for ever), so such a child
#: runs the torch backend. Children started by spawn or forkserver (the project's own
#: vector envs) start OpenVINO afresh.
_FORKED_AFTER_START = False


def _after_fork_in_child() -> None:
    global _FORKED_AFTER_START
    if _CORE is not None:
        _FORKED_AFTER_START = True


os.register_at_fork(after_in_child=_after_fork_in_child)


def default_backend() -> str:
    """The backend named by ``ROBOUS_INFERENCE`` (``"auto"`` when unset)."""
    value = os.environ.get(BACKEND_ENV, "auto").strip().lower() or "auto"
    if value not in BACKENDS:
        raise ValueError(f"{BACKEND_ENV} must be one of {BACKENDS}, got {value!r}")
    return value


def precision_default() -> str | None:
    """The precision named by ``ROBOUS_PRECISION`` (None when unset)."""
    value = os.environ.get(PRECISION_ENV, "").strip().lower()
    if not value:
        return None
    if value not in PRECISIONS:
        raise ValueError(f"{PRECISION_ENV} must be one of {PRECISIONS}, got {value!r}")
    return value


def native_bf16() -> bool:
    """Whether this CPU computes bfloat16 natively (AVX512_BF16 or AMX), as OpenVINO
    reports it; elsewhere bf16 would be emulated, slower than float32."""
    global _NATIVE_BF16
    if _NATIVE_BF16 is None:
        _NATIVE_BF16 = openvino_available() and "BF16" in _core().get_property(
            "CPU", "OPTIMIZATION_CAPABILITIES")
    return _NATIVE_BF16


def openvino_available() -> bool:
    """Whether the ``openvino`` package imports here."""
    try:
        import openvino  # noqa: F401
    except ImportError:
        return False
    return True


def _core():
    global _CORE
    if _CORE is None:
        import openvino as ov

        _CORE = ov.Core()
    return _CORE


def _weights_version(module: nn.Module) -> tuple:
    """Changes whenever a parameter or buffer of ``module`` is replaced or written in
    place (torch counts in-place writes per tensor)."""
    return tuple((id(t), t._version) for t in (*module.parameters(), *module.buffers()))


class CompiledNet:
    """A torch module run for inference through OpenVINO or torch (see module doc).

    Args:
        module: the network, in eval mode (its forward takes tensors, returns a tensor
            or a tuple of tensors).
        example: example inputs (CPU tensors) of the right ranks and dtypes; a dynamic
            axis needs an example size >= 2 (``torch.export`` fixes axes of size 1).
        dynamic: per input, the axes whose size may change between calls.
        backend: ``"auto"``, ``"openvino"`` or ``"torch"``; None: :func:`default_backend`.
        torch_forward: what the torch backend calls instead of ``module`` (e.g. a copy
            in channels-last layout); None: ``module``.
        precision: arithmetic of the OpenVINO backend: ``"f32"``, or ``"bf16"``
            (bfloat16 inputs and weights of the convolutions and matrix products, float32
            accumulation: about 3 significant digits) where the CPU computes it natively
            (:func:`native_bf16`), else float32. None: ``ROBOUS_PRECISION``'s, else
            ``"f32"``. :attr:`precision` is the one in effect.
    """

    def __init__(self, module: nn.Module, example: Sequence[torch.Tensor],
                 dynamic: Sequence[Sequence[int]], backend: str | None = None,
                 torch_forward: Callable | None = None,
                 precision: str | None = None) -> None:
        backend = default_backend() if backend is None else backend
        if precision is not None and precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
        if len(dynamic) != len(example):
            raise ValueError(f"need the dynamic axes of each of the {len(example)} inputs, "
                             f"got {len(dynamic)}")
        on_cpu = all(p.device.type == "cpu" for p in (*module.parameters(), *module.buffers()))
        if backend == "openvino" and not (on_cpu and openvino_available()):
            raise ValueError("backend 'openvino' needs the openvino package and a CPU module"
                             f" (openvino importable: {openvino_available()}, CPU: {on_cpu})")
        if backend == "auto":
            backend = "openvino" if on_cpu and openvino_available() else "torch"
        self.backend = backend
        self._precision = precision
        self.module = module
        self._torch_forward = module if torch_forward is None else torch_forward
        self._example = tuple(t.detach().cpu() for t in example)
        self._dynamic = tuple(tuple(int(a) for a in axes) for axes in dynamic)
        self._model = None  # the converted model (OpenVINO), of weights _model_for
        self._model_for: tuple | None = None
        # (torch threads, precision) -> infer request compiled for them
        self._requests: dict[tuple[int, str], object] = {}
        self._lock = threading.Lock()

    def __call__(self, *inputs: np.ndarray) -> list[np.ndarray]:
        """Outputs (NumPy arrays) of the network on ``inputs`` (arrays or tensors of the
        example's dtypes)."""
        if len(inputs) != len(self._example):
            raise ValueError(f"the network takes {len(self._example)} inputs, got "
                             f"{len(inputs)}")
        if self.backend == "torch" or _FORKED_AFTER_START:
            return self._run_torch(inputs)
        arrays = [np.ascontiguousarray(x.detach().cpu().numpy() if torch.is_tensor(x) else x,
                                       dtype=ex.numpy().dtype)
                  for x, ex in zip(inputs, self._example, strict=True)]
        with self._lock:
            request = self._request()
            request.infer(arrays, share_inputs=True)
            return [np.array(request.get_output_tensor(i).data)
                    for i in range(len(request.model_outputs))]

    @property
    def precision(self) -> str:
        """The arithmetic in effect: ``"f32"`` for the torch backend and where bf16 is not
        native, else the one asked for (or ``ROBOUS_PRECISION``'s)."""
        wanted = self._precision or precision_default() or "f32"
        if self.backend == "torch" or wanted == "f32" or not native_bf16():
            return "f32"
        return wanted

    def _run_torch(self, inputs) -> list[np.ndarray]:
        device = next(self.module.parameters()).device
        with torch.inference_mode():
            tensors = [(x if torch.is_tensor(x) else torch.from_numpy(np.asarray(x)))
                       .to(device, dtype=ex.dtype) for x, ex in zip(inputs, self._example,
                                                                    strict=True)]
            out = self._torch_forward(*tensors)
            outs = out if isinstance(out, (tuple, list)) else (out,)
            return [o.float().cpu().numpy() for o in outs]

    def _request(self):
        """The infer request of the model compiled for torch's present thread count and
        :attr:`precision` (one per pair used); the module is converted, and all compiled,
        again when its weights changed."""
        version = _weights_version(self.module)
        if self._model is None or self._model_for != version:
            self._model, self._model_for, self._requests = self._convert(), version, {}
        key = (max(1, torch.get_num_threads()), self.precision)
        if key not in self._requests:
            # No CPU pinning: OpenVINO's default pins each process's inference threads to
            # the first cores of its mask, so two single-threaded processes (a vector env's
            # workers, pytest-xdist, parallel evaluations) share one core. Two processes
            # running the U-Net took 108 ms per call each pinned, 54 ms unpinned (alone 54).
            self._requests[key] = _core().compile_model(self._model, "CPU", {
                "INFERENCE_NUM_THREADS": key[0], "INFERENCE_PRECISION_HINT": key[1],
                "PERFORMANCE_HINT": "LATENCY", "NUM_STREAMS": 1,
                "ENABLE_CPU_PINNING": False}).create_infer_request()
        return self._requests[key]

    def _convert(self):
        """The module as an OpenVINO model, from its ``torch.export`` program; the same
        module structure with the same weights (e.g. a network loaded again, or seeded
        alike) reuses this process's earlier conversion (:data:`CONVERTED_KEPT`)."""
        import openvino as ov

        key = self._conversion_key()
        if key in _CONVERTED:
            _CONVERTED.move_to_end(key)
            return _CONVERTED[key][0]
        # The converted model holds the exported weights' memory: convert a frozen copy
        # (kept with it), so that it never follows the module's tensors changed in place.
        frozen = copy.deepcopy(self.module)
        dims = tuple({a: torch.export.Dim.DYNAMIC for a in axes} for axes in self._dynamic)
        with torch.no_grad():
            program = torch.export.export(frozen, self._example, dynamic_shapes=dims)
        model = ov.convert_model(program)
        _CONVERTED[key] = (model, frozen, program)
        while len(_CONVERTED) > CONVERTED_KEPT:
            _CONVERTED.popitem(last=False)
        return model

    def _conversion_key(self) -> tuple:
        """What a conversion depends on: the module's class and structure, the example
        inputs' shapes and dtypes, the dynamic axes, and a digest of every weight."""
        digest = hashlib.blake2b(digest_size=16)
        for t in (*self.module.parameters(), *self.module.buffers()):
            digest.update(str((tuple(t.shape), t.dtype)).encode())
            digest.update(t.detach().cpu().contiguous().numpy().tobytes())
        cls = type(self.module)
        return (cls.__module__, cls.__qualname__, str(self.module),
                tuple((tuple(e.shape), str(e.dtype)) for e in self._example), self._dynamic,
                digest.hexdigest())

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state.update(_model=None, _model_for=None, _requests={}, _lock=None)
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._lock = threading.Lock()
