"""Line-signal stages of the B-mode simulator: the elevation-averaged gain, echo
formation with the decimated pulse, and the side-lobe pedestal.

Each runs as a compiled (numba) loop on the CPU and as the torch reference elsewhere
(and where numba is missing); ``tests/test_bmode_physics.py`` holds them equal. Lines
are rows of (R, S) arrays: R = frames x scan lines, S samples along each line (the
displayed samples, uniform in time of flight). Gains and amplitudes are linear.
"""

from __future__ import annotations

import numpy as np
import torch

try:  # the compiled loops; the torch references run where numba is missing
    import numba
    from numba import njit

    from envs.core.numba_threads import run_rows
except ImportError:  # pragma: no cover - numba is a dependency
    numba = None


def _use_compiled(t: torch.Tensor, compiled: bool | None) -> bool:
    return (numba is not None and t.device.type == "cpu") if compiled is None else compiled


def elevation_gain(g0: torch.Tensor, fb: torch.Tensor, row: torch.Tensor, k: torch.Tensor,
                   w: torch.Tensor, w0: float, muscle_step: float,
                   compiled: bool | None = None) -> torch.Tensor:
    """(R, S) round-trip gain averaged over the elevation beam.

    ``g0`` (R, S) is the image-plane ray's gain, ``fb`` (R,) int64 its first bone
    sample (S where none), ``w0`` its weight. Side ray hits ``(row, k, w)`` (H,): the
    line, the first displayed sample at or below the ray's bone, the ray's weight.
    A side ray's gain is the image-plane one above the plane's bone and, below it, the
    gain just above it carried on through muscle (:func:`side_gain`); from the side
    ray's own bone down it is blocked. The result is ``w0 g0 + (1 - w0 - blocked
    weight) x side gain``.
    """
    R, S = g0.shape
    blocked = torch.zeros((R, S + 1), dtype=torch.float32, device=g0.device)
    blocked.index_put_((row, k), w, accumulate=True)
    if _use_compiled(g0, compiled):
        out = np.empty((R, S), np.float32)
        run_rows(_gain_kernel, R, np.ascontiguousarray(g0.numpy(), np.float32),
                 np.ascontiguousarray(fb.numpy(), np.int64), blocked.numpy(), np.float32(w0),
                 np.float32(muscle_step), out)
        return torch.from_numpy(out)
    samples = torch.arange(S, device=g0.device)
    gu = side_gain(g0, fb, samples[None].expand(R, S), muscle_step)
    open_w = (1.0 - w0) - blocked[:, :S].cumsum(1)
    return torch.addcmul(g0 * w0, open_w, gu)


def side_gain(g0: torch.Tensor, fb: torch.Tensor, j: torch.Tensor,
              muscle_step: float, rows: torch.Tensor | None = None) -> torch.Tensor:
    """Gain of a side ray at displayed samples ``j`` of its line: the image-plane gain
    ``g0`` (R, S) above that line's first bone ``fb`` (R,), below it ``g0`` at the
    sample above the bone carried on by ``exp(muscle_step)`` per sample (nepers: TGC
    less muscle's loss). ``j`` is (R, n) for every line, or (H,) with ``rows`` (H,)."""
    if rows is None:
        rows = torch.arange(len(g0), device=g0.device)[:, None].expand_as(j)
    kpre = (fb[rows] - 1).clamp(min=0)
    below = j >= fb[rows]
    carried = g0[rows, kpre] * torch.exp(muscle_step * (j - kpre).to(torch.float32))
    return torch.where(below, carried, g0[rows, j.clamp(max=g0.shape[1] - 1)])


def form_echoes(row: torch.Tensor, t: torch.Tensor, amp: torch.Tensor, n_rows: int,
                n_samples: int, lut: torch.Tensor, half: int,
                compiled: bool | None = None) -> torch.Tensor:
    """(n_rows, n_samples) lines of point echoes (H,): each echo ``amp`` at fractional
    sample ``t`` of line ``row``, as the decimated pulse ``lut`` (bins, 2 half + 2):
    row ``floor(frac(t) * bins)``, taps from ``floor(t) - half``."""
    bins = lut.shape[0]
    if _use_compiled(amp, compiled):
        out = np.zeros((n_rows, n_samples), np.float32)
        _form_kernel(np.ascontiguousarray(row.numpy(), np.int64),
                     np.ascontiguousarray(t.numpy(), np.float32),
                     np.ascontiguousarray(amp.numpy(), np.float32),
                     np.ascontiguousarray(lut.numpy(), np.float32), half, out)
        return torch.from_numpy(out)
    out = torch.zeros(n_rows * n_samples, dtype=torch.float32, device=amp.device)
    base = torch.floor(t)
    s = base.to(torch.int64)[:, None] + torch.arange(-half, half + 2, device=amp.device)
    f = ((t - base) * bins).to(torch.int64).clamp_(max=bins - 1)
    w = lut.index_select(0, f)
    ok = (s >= 0) & (s < n_samples)
    w.mul_(amp[:, None]).mul_(ok)
    out.index_add_(0, (s.clamp_(0, n_samples - 1) + row[:, None] * n_samples).view(-1),
                   w.view(-1))
    return out.view(n_rows, n_samples)


def side_lobes(echo: torch.Tensor, half: int, level: float,
               compiled: bool | None = None) -> torch.Tensor:
    """(B, L, S) side-lobe pedestal of echo lines ``echo``: a box of ``2 half + 1``
    lines (unit sum, cut at the fan's edges) times ``level``."""
    B, L, S = echo.shape
    scale = level / (2 * half + 1)
    if _use_compiled(echo, compiled):
        out = np.empty((B, L, S), np.float32)
        run_rows(_box_kernel, B, np.ascontiguousarray(echo.numpy(), np.float32), half,
                 np.float32(scale), out)
        return torch.from_numpy(out)
    c = torch.nn.functional.pad(echo, (0, 0, half + 1, half)).cumsum_(1)
    return (c[:, 2 * half + 1:] - c[:, :-2 * half - 1]).mul_(scale)


if numba is not None:
    @njit(nogil=True, cache=True)
    def _gain_kernel(g0, fb, blocked, w0, m, out, start, stop):  # pragma: no cover
        S = g0.shape[1]
        one = np.float32(1.0)
        for i in range(start, stop):
            f = fb[i]
            kpre = max(f - 1, 0)
            pre = g0[i, kpre]
            acc = np.float32(0.0)
            for k in range(S):
                acc += blocked[i, k]
                if k >= f:
                    gu = pre * np.exp(m * np.float32(k - kpre))
                else:
                    gu = g0[i, k]
                out[i, k] = w0 * g0[i, k] + (one - w0 - acc) * gu

    @njit(nogil=True, cache=True)
    def _form_kernel(row, t, amp, lut, half, out):  # pragma: no cover
        bins = lut.shape[0]
        taps = lut.shape[1]
        S = out.shape[1]
        for h in range(len(t)):
            base = np.floor(t[h])
            f = min(np.int64((t[h] - base) * bins), bins - 1)
            s0 = np.int64(base) - half
            for j in range(taps):
                s = s0 + j
                if 0 <= s < S:
                    out[row[h], s] += amp[h] * lut[f, j]

    @njit(nogil=True, cache=True)
    def _box_kernel(echo, half, scale, out, start, stop):  # pragma: no cover
        L, S = echo.shape[1], echo.shape[2]
        acc = np.zeros(S, np.float32)
        for b in range(start, stop):
            acc[:] = 0.0
            for ln in range(min(half, L - 1) + 1):
                acc += echo[b, ln]
            for ln in range(L):
                out[b, ln] = acc * scale
                if ln + half + 1 < L:
                    acc += echo[b, ln + half + 1]
                if ln - half >= 0:
                    acc -= echo[b, ln - half]
