"""Run several envs' steps at once, with their network calls merged into one batch each.

:class:`StageBatcher` steps a list of :class:`envs.sweep.env.LumbarSweepEnv`, each in a
thread of its own. Each env's networks are replaced by proxies of one shared network each
(:meth:`StageBatcher.attach`): a proxy call parks its thread until every env still
stepping is parked in a proxy call too (or done); then the calls of one kind (the U-Net,
the PointNet, the completer) are merged into one batched forward pass and each thread
gets its own rows back. Everything else (robot, B-mode ray march, compounding, surface,
metrics) runs in the envs' own threads, one at a time: the threads take turns like
coroutines, so they never contend for the GIL and every run forms the same batches.
Parallelism across CPU cores comes from processes (:class:`envs.sweep.vector.ProcessVectorEnv`);
a batch pays off where a batched forward pass is cheaper than its parts (a GPU).

What an env computes does not depend on the batch it lands in, up to float32 rounding
of the batched kernels: each call keeps its own inputs, the completer's posterior draws
come from each env's own generator (``generators=`` of
:meth:`completion.model.ShapeCompleter.complete_with_uncertainty`), and the PointNet
batches only clouds of equal size.
"""

from __future__ import annotations

import threading
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

_RUN, _WAIT, _DONE = "run", "wait", "done"


@dataclass
class _Call:
    """One proxy call waiting for its batch: ``kind`` groups calls that merge."""

    kind: tuple
    args: tuple
    result: Any = None
    error: BaseException | None = None
    done: bool = False


class StageBatcher:
    """Steps envs in threads and merges their network calls (see the module doc).

    Args:
        completer: the shared completion network (a :class:`completion.completer.Completer`)
            or None.
        segmenter: the shared bone segmenter (``predict(images) -> masks``) or None.
        level_classifier: the shared level classifier (``predict(points) -> labels``) or
            None.
    """

    def __init__(self, completer=None, segmenter=None, level_classifier=None) -> None:
        self.completer, self.segmenter = completer, segmenter
        self.level_classifier = level_classifier
        self._cond = threading.Condition()
        self._pending: list[_Call] = []
        self._state: list[str] = []  # per env thread: _RUN, _WAIT (in a call) or _DONE
        self._turn: int | None = None  # the env thread that may run
        self._local = threading.local()
        self._direct = False  # True while a single job runs in the caller's thread
        #: Batched calls run so far, by kind: how many merged each number of calls
        #: (a count per batch size, so that it stays small over a long training).
        self.batches: dict[str, Counter[int]] = {}
        #: Wall time (s) spent in batched calls so far.
        self.serve_s = 0.0

    # ------------------------------------------------------------------ proxies
    def attach(self, env) -> None:
        """Give ``env`` (its unwrapped :class:`LumbarSweepEnv`) proxies of the shared
        networks; takes effect from its next reset."""
        base = env.unwrapped
        if self.completer is not None:
            base.completer = self.completer_proxy()
        for name in ("segmenter", "level_classifier"):
            if getattr(self, name) is not None:
                setattr(base, name, _PredictProxy(self, name))

    def completer_proxy(self) -> _CompleterProxy:
        """A :class:`completion.completer.Completer` whose calls join this batcher's
        batches (call it from the jobs of :meth:`run`)."""
        return _CompleterProxy(self)

    def submit(self, kind: tuple, *args):
        """Called from an env's thread: wait for the batch ``kind`` lands in, return its
        rows (or raise its error)."""
        call = _Call(kind, args)
        if self._direct:  # one job, run in the caller's thread: no batch to wait for
            t0 = time.perf_counter()
            self._serve([call])
            self.serve_s += time.perf_counter() - t0
            if call.error is not None:
                raise call.error
            return call.result
        me = self._local.index
        with self._cond:
            self._pending.append(call)
            self._state[me] = _WAIT
            self._pass_turn(me)
            self._cond.wait_for(lambda: call.done and self._turn == me)
        if call.error is not None:
            raise call.error
        return call.result

    # ------------------------------------------------------------------ running
    def _pass_turn(self, me: int) -> None:
        """Hand the turn to the next env thread that can run (None: none can; the
        batcher's thread serves the calls). Called with the lock held."""
        n = len(self._state)
        nxt = [(me + d) % n for d in range(1, n + 1) if self._state[(me + d) % n] == _RUN]
        self._turn = nxt[0] if nxt else None
        self._cond.notify_all()

    def run(self, jobs: Sequence[Callable[[], Any]]) -> list[Any]:
        """Run ``jobs`` (one per env, each a step or a reset), each in a thread, and serve
        their batched calls from this thread; their results in order. The threads take
        turns (one runs at a time, as coroutines would: no contention for the GIL, and
        the same order, hence the same batches, on every run). The first job's error,
        if any, is raised after all have ended."""
        if len(jobs) == 1:  # nothing to batch with: no threads
            self._direct = True
            try:
                return [jobs[0]()]
            finally:
                self._direct = False
        results: list[Any] = [None] * len(jobs)
        errors: list[BaseException | None] = [None] * len(jobs)

        def work(i: int) -> None:
            self._local.index = i
            with self._cond:
                self._cond.wait_for(lambda: self._turn == i)
            try:
                results[i] = jobs[i]()
            except BaseException as exc:  # noqa: BLE001 - re-raised in the caller's thread
                errors[i] = exc
            finally:
                with self._cond:
                    self._state[i] = _DONE
                    self._pass_turn(i)

        with self._cond:
            self._state = [_RUN] * len(jobs)
            self._turn = 0 if jobs else None
        threads = [threading.Thread(target=work, args=(i,), daemon=True)
                   for i in range(len(jobs))]
        for t in threads:
            t.start()
        while True:
            with self._cond:
                self._cond.wait_for(lambda: self._turn is None)
                if all(st == _DONE for st in self._state):
                    break
                calls, self._pending = self._pending, []
            t0 = time.perf_counter()
            self._serve(calls)
            self.serve_s += time.perf_counter() - t0
            with self._cond:
                self._state = [_RUN if st == _WAIT else st for st in self._state]
                self._turn = self._state.index(_RUN)
                self._cond.notify_all()
        for t in threads:
            t.join()
        for err in errors:
            if err is not None:
                raise err
        return results

    def _serve(self, calls: list[_Call]) -> None:
        """One batched network call per kind among ``calls``."""
        groups: dict[tuple, list[_Call]] = {}
        for c in calls:
            groups.setdefault(c.kind, []).append(c)
        for kind, group in groups.items():
            try:
                outs = _BATCHED[kind[0]](self, kind, group)
            except BaseException as exc:  # noqa: BLE001 - handed to every caller
                for c in group:
                    c.error = exc
            else:
                for c, out in zip(group, outs, strict=True):
                    c.result = out
            self.batches.setdefault(kind[0], Counter())[len(group)] += 1
        with self._cond:
            for c in calls:
                c.done = True


# ---------------------------------------------------------------------- batched calls
def _split(rows: list, counts: list[int]) -> list[list]:
    out, start = [], 0
    for n in counts:
        out.append(rows[start:start + n])
        start += n
    return out


def _complete_many(b: StageBatcher, kind: tuple, group: list[_Call]) -> list:
    clouds = [c for g in group for c in g.args[0]]
    names = [n for g in group for n in g.args[1]]
    outs = b.completer.complete_many(clouds, names)
    return _split(list(outs), [len(g.args[0]) for g in group])


def _complete_with_uncertainty(b: StageBatcher, kind: tuple, group: list[_Call]) -> list:
    clouds = [c for g in group for c in g.args[0]]
    names = [n for g in group for n in g.args[1]]
    gens = [x for g in group for x in (g.args[3] if g.args[3] is not None
                                       else [None] * len(g.args[0]))]
    if any(x is None for x in gens):
        gens = None  # some caller drew from torch's global generator: so do all
    means, spreads = b.completer.complete_with_uncertainty(clouds, names, kind[1], gens)
    counts = [len(g.args[0]) for g in group]
    return list(zip(_split(list(means), counts), _split(list(spreads), counts), strict=True))


def _predict(b: StageBatcher, kind: tuple, group: list[_Call]) -> list:
    net = getattr(b, kind[1])
    arrays = [np.asarray(g.args[0]) for g in group]
    if kind[1] == "segmenter":  # frames stack along the first axis
        single = [a.ndim == 2 for a in arrays]
        stacked = np.concatenate([a[None] if s else a for a, s in zip(arrays, single,
                                                                        strict=True)])
        out = np.asarray(net.predict(stacked))
        rows = _split(list(out), [1 if s else len(a) for a, s in zip(arrays, single,
                                                                       strict=True)])
        return [r[0] if s else np.stack(r) if r else out[:0]
                for r, s in zip(rows, single, strict=True)]
    many = getattr(net, "predict_many", None)  # the PointNet: equal-size clouds together
    return list(many(arrays)) if many is not None else [net.predict(a) for a in arrays]


_BATCHED = {"complete_many": _complete_many,
            "complete_with_uncertainty": _complete_with_uncertainty,
            "predict": _predict}


class _CompleterProxy:
    """A :class:`completion.completer.Completer` whose calls join the batcher's batches."""

    def __init__(self, batcher: StageBatcher) -> None:
        self._b = batcher
        self.n_in = int(batcher.completer.n_in)

    def complete_many(self, clouds, levels):
        return self._b.submit(("complete_many",), list(clouds), list(levels))

    def complete_with_uncertainty(self, clouds, levels, k, generators=None):
        means, spreads = self._b.submit(("complete_with_uncertainty", int(k)), list(clouds),
                                        list(levels), k, generators)
        return means, spreads


class _PredictProxy:
    """``predict()`` of a shared network, joining the batcher's batches."""

    def __init__(self, batcher: StageBatcher, name: str) -> None:
        self._b, self._name = batcher, name

    def predict(self, x):
        return self._b.submit(("predict", self._name), x)
